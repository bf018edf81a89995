import sys

from imitation.cli import main  # its main sets the process up before anything starts threads

sys.exit(main())
