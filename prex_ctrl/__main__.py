"""``python -m prex_ctrl``: the same as the ``prex`` command."""

import sys

from prex_ctrl.cli.main import main

sys.exit(main())
