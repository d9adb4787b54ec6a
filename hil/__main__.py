"""``python -m hil ...``: the same as the ``hil`` command (works before a shell has rehashed)."""

import sys

from hil.cli import main

sys.exit(main())
