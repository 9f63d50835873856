import sys

from ads.cli import main

sys.exit(main())
