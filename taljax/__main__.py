import sys

from taljax.cli import main

sys.exit(main())
