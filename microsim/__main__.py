import sys

from microsim.command import prepare_process

prepare_process()

from microsim.cli import main  # noqa: E402

sys.exit(main())
