"""The layout's one hard rule (docs/architecture.md): a driver loads without the emulators.

The real CAN and serial drivers must not pull in the simulator, its plant (scipy) or the
board and drive emulators; ``emulate: true`` imports the drive emulator only when it starts.
"""

import json
import subprocess
import sys


def test_drivers_import_no_emulator_no_simulator_no_scipy():
    code = ("import sys, json, vcmd.hal.can402, vcmd.hal.serial_adc; "
            "print(json.dumps(sorted(m for m in sys.modules "
            "if m.split('.')[0] == 'scipy' or m.startswith(('vcmd.hal.emulators', 'vcmd.hal.sim')))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout)
    for name in ("vcmd.hal.emulators", "scipy", "vcmd.hal.sim"):
        assert name not in loaded, f"importing the drivers loaded {name}"
    assert loaded == []
