"""``python -m hil.cli ...``: the ``hil`` command (the launcher starts its nodes this way)."""

import sys

from hil.cli import main

sys.exit(main())
