import sys

from undeepvo.cli import main

sys.exit(main())
