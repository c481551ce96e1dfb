import sys

from microforce.estimate.cli import main

sys.exit(main())
