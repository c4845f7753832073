"""``python -m vizloc.cli``: the same as the ``vizloc`` command."""

import sys

from vizloc.cli.main import main

sys.exit(main())
