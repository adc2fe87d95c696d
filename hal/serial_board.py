"""Kept for old command lines: ``python -m vcmd.hal.serial_board`` is ``python -m vcmd.hal.emulators.serial_board``."""
from vcmd.hal.emulators.serial_board import main

if __name__ == "__main__":
    raise SystemExit(main())
