import sys

from microsim.command import prepare_process

prepare_process()  # before torch starts its threads

from imitation.cli import main  # noqa: E402

sys.exit(main())
