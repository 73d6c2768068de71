"""``python -m mapcal.cli``: the same as the ``mapcal`` command."""

import sys

from mapcal.cli import main

sys.exit(main())
