"""The fast rollout against the reference, timed side by side (``pvmdnn-benchmark``).

The program lives in :mod:`pvmdnn.commands.benchmark`; this file runs it from a checkout.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

from pvmdnn.commands.benchmark import *  # noqa: E402, F403
from pvmdnn.commands.benchmark import main, run  # noqa: E402, F401

if __name__ == "__main__":
    run()
