"""``python -m benchctl.cli``: the same as the ``benchctl`` console script."""

import sys

from benchctl.cli import main

sys.exit(main())
