import sys

from abcrl.cli import main

sys.exit(main())
