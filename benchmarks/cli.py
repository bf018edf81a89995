"""The command-line flags the benchmark scripts share."""
import argparse
from pathlib import Path

from benchmarks.report import DEFAULT_OUT

QUICK_HELP = "tiny version that runs in a few seconds (smoke test)"
REPEATS_HELP = "timed runs per measurement (default 3, quick 1)"


def parser(description, quick_help=QUICK_HELP, repeats_help=REPEATS_HELP, threads=True):
    """--out and --quick; --repeats unless repeats_help is None; --threads (default 1 2) if threads."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    ap.add_argument("--quick", action="store_true", help=quick_help)
    if repeats_help is not None:
        ap.add_argument("--repeats", type=int, default=None, help=repeats_help)
    if threads:
        ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    return ap
