import sys

from levstereo_core.cli import main

sys.exit(main())
