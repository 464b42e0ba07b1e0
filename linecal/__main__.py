import sys

from linecal.cli import main

sys.exit(main())
