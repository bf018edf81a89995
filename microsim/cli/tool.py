"""What every command-line tool shares: the argument parser and the error wrapper.

Bad input gets one line on stderr naming the key, the value and what is allowed, and exit
status 2, whether argparse or a config class finds it (docs/architecture.md, the CLI contract).
"""
import argparse
import os
import sys

from microsim.errors import UserError


def prepare_process():
    """Process settings of a command-line tool, before torch or numba start their threads: idle
    OpenMP workers otherwise spin, which starves the other process on a 2-core machine."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class Parser(argparse.ArgumentParser):
    """argparse with the project's error line and exit status 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def parser(prog, description):
    """(parser, its subcommands) for a tool with subcommands."""
    ap = Parser(prog=prog, description=description)
    return ap, ap.add_subparsers(dest="cmd", required=True, parser_class=Parser)


def run(ap, argv):
    """Parse argv, run the chosen subcommand; a UserError (microsim/errors.py) is one line and status 2."""
    from microsim import jit_cache
    args = ap.parse_args(argv)
    jit_cache.prune_old()
    try:
        args.fn(args)
    except UserError as e:
        sys.stderr.write(f"{ap.prog}: error: {e}\n")
        return 2
    return 0
