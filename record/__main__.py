"""`python -m record`: the recorder (same as `microforce record`)."""

import sys

from record.cli import main

sys.exit(main())
