"""Train P-VMDNN (``pvmdnn-fit``): ``python scripts/fit.py --config configs/demo.yaml``.

The program lives in :mod:`pvmdnn.commands.fit`; this file runs it from a checkout.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

from pvmdnn.commands.fit import *  # noqa: E402, F403
from pvmdnn.commands.fit import main, run  # noqa: E402, F401

if __name__ == "__main__":
    run()
