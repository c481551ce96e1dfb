import sys

from microforce.visualize.cli import main

sys.exit(main())
