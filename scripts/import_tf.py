"""Import the authors' TensorFlow network (``pvmdnn-import-tf``): ``python scripts/import_tf.py PREFIX ...``.

The program lives in :mod:`pvmdnn.commands.import_tf`; this file runs it from a checkout.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

from pvmdnn.commands.import_tf import *  # noqa: E402, F403
from pvmdnn.commands.import_tf import main, run  # noqa: E402, F401

if __name__ == "__main__":
    run()
