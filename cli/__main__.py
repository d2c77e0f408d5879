"""``python -m elps.cli COMMAND ...``."""

import sys

from elps.cli import main

sys.exit(main())
