import sys

from visualize.cli import main

sys.exit(main())
