"""``python -m diffdem``: the command line (:mod:`diffdem.cli`)."""

import sys

from diffdem.cli import main

if __name__ == "__main__":  # (not when a doctest collector imports the module)
    sys.exit(main())
