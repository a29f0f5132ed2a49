import sys

from cvfd.cli import main

sys.exit(main())
