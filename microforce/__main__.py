"""`python -m microforce COMMAND ...`: the same as the `microforce` command."""

import sys

from microforce.bus.cli import main

sys.exit(main())
