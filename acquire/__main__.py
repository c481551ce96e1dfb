import sys

from microforce.acquire.cli import main

sys.exit(main())
