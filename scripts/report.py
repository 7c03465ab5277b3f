"""The paper's experiments on a trained run, as a report (``pvmdnn-report``).

The program lives in :mod:`pvmdnn.commands.report`; this file runs it from a checkout.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

from pvmdnn.commands.report import *  # noqa: E402, F403
from pvmdnn.commands.report import main, run  # noqa: E402, F401

if __name__ == "__main__":
    run()
