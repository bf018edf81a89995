import sys

from microsim.cli.main import main  # its main sets the process up before anything starts threads

sys.exit(main())
