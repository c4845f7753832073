"""``python -m vizloc.cli``: the same as the ``vizloc`` command."""

import sys

from vizloc.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
