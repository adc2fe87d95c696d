"""``vcmctl``: the client of a running ``vcmd serve``. The daemon is not built yet."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("vcmctl: the vcmd daemon (vcmd serve) is not built yet; use 'vcmd run CONFIG' for a job",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
