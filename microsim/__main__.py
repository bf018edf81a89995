import sys

from microsim.cli import main  # its main sets the process up before anything starts threads

sys.exit(main())
