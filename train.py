#!/usr/bin/env python3
"""Train from a checkout: the same command as the installed `boxd-train` (boxd_mjx/tools/train.py)."""
import sys

from boxd_mjx.tools.train import main

if __name__ == "__main__":
    sys.exit(main())
