"""``python -m target``: run one stage (see :mod:`target.app`)."""

import sys

from target.app import main

# Guarded: the recorder's child process is spawned and imports this module as
# ``__mp_main__``; it must not start a second target.
if __name__ == "__main__":
    sys.exit(main())
