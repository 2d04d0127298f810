"""``python -m deploy.cli``: the same as ``l2c``."""

import sys

from deploy.cli import main

sys.exit(main())
