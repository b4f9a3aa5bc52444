"""``python -m firmware_py``: the `tt1d` command."""

import sys

from firmware_py.app.cli import main

sys.exit(main())
