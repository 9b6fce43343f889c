"""Entry point of ``python -m taichi_garment.garments`` (see :mod:`.cli`)."""

import sys

from taichi_garment.garments.cli import main

if __name__ == "__main__":
    sys.exit(main())
