"""ERS scores of a trained run (``pvmdnn-test``): ``python scripts/test.py --config RUN/config.yaml``.

The program lives in :mod:`pvmdnn.commands.test`; this file runs it from a checkout.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

from pvmdnn.commands.test import *  # noqa: E402, F403
from pvmdnn.commands.test import main, run  # noqa: E402, F401

if __name__ == "__main__":
    run()
