import sys

from microsim.cli import main

sys.exit(main())
