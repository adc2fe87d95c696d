"""Kept for old command lines: ``python -m vcmd.hal.can402_drive`` is ``python -m vcmd.hal.emulators.can402_drive``."""
from vcmd.hal.emulators.can402_drive import main

if __name__ == "__main__":
    raise SystemExit(main())
