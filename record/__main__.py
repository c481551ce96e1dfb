"""`python -m microforce.record`: the recorder (same as `microforce record`)."""

import sys

from microforce.record.cli import main

sys.exit(main())
