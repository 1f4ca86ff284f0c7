"""`python -m bilateral.cli`: the same entry point as the `bilateral` script."""

import sys

from . import main

sys.exit(main())
