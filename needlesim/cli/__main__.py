"""python -m needlesim.cli: the command line (as python -m needlesim)."""

import sys

from . import main

sys.exit(main())
