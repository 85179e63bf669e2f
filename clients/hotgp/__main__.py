"""``python -m hotgp`` = the ``hotgp`` command."""

import sys

from hotgp.cli import main

sys.exit(main())
