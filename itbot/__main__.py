import sys

from itbot.cli import main

sys.exit(main())
