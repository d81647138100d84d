"""``python -m target``: run one stage (see :mod:`target.app`)."""

import sys

from target.app import main

sys.exit(main())
