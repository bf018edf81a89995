"""What a read-modify-write stream moves per second on this machine, by working-set size and thread count.

    python -m benchmarks.bandwidth [--out DIR] [--quick] [--repeats N] [--threads 1 2]

Each thread updates its own array in place (x = 0.999 x + 1: every byte read and written once a
pass) in a compiled prange loop, and the rate counts the bytes read and written. Sizes that fit
in a core's caches give the caches' rate, larger ones the memory's. Set beside a step's bytes
read and written per vehicle-update times its rate, it tells whether more threads on a batch
can be held back by the memory. Writes DIR/bandwidth.json and .txt.
"""
import time

import numba as nb
import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import machine_info, thread_counts
from benchmarks.report import finish, log
from benchmarks.timing import best_call_time
from microsim.simulate import set_threads
from microsim.output.table import render

SIZES_MIB = (1, 6, 12, 24, 48, 200)  # [MiB] each thread's array
QUICK_SIZES_MIB = (1, 4)             # [MiB]
BYTES_PER_CALL = 2e9                 # [B] read and written by one timed call, whatever the size (quick: /20)
MIB = 2**20                          # [B]


@nb.njit(parallel=True, cache=True)
def update(rows, passes):
    """Every thread's row updated in place `passes` times."""
    for t in nb.prange(rows.shape[0]):
        x = rows[t]
        for _ in range(passes):
            for k in range(x.shape[0]):
                x[k] = x[k] * 0.999 + 1.0


def rate(size_mib, threads, repeats, bytes_per_call=BYTES_PER_CALL):
    """Bytes read and written per second (best of `repeats`) by `threads` rows of size_mib MiB each."""
    set_threads(threads)
    n = int(size_mib * MIB) // 8
    rows = np.ones((threads, n))
    moved = 2 * 8 * n * threads  # [B] a pass: every element read and written
    passes = max(1, int(bytes_per_call / moved))
    return moved * passes / best_call_time(lambda k: update(rows, k * passes), 1, repeats)


def main(argv=None):
    ap = parser(__doc__.splitlines()[0])
    args = ap.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    if repeats < 1:
        ap.error(f"--repeats={repeats}: must be at least 1")
    if min(args.threads) < 1:
        ap.error(f"--threads={min(args.threads)}: must be at least 1")
    threads = thread_counts(args.threads)
    if threads != list(args.threads):
        log(f"threads: {threads} (at most NUMBA_NUM_THREADS = {nb.config.NUMBA_NUM_THREADS}, each once)")
    sizes = QUICK_SIZES_MIB if args.quick else SIZES_MIB
    t0 = time.perf_counter()
    rows, table = [], []
    for mib in sizes:
        got = []
        for t in threads:
            r = rate(mib, t, repeats, BYTES_PER_CALL / (20 if args.quick else 1))
            rows.append({"mib_per_thread": mib, "threads": t, "bytes_per_s": r})
            log(f"{mib:4d} MiB a thread, {t} thread(s): {r / 1e9:6.1f} GB/s")
            got.append(r)
        table.append([mib] + [f"{r / 1e9:.1f}" for r in got] + ([f"{got[-1] / got[0]:.2f}"] if len(got) > 1 else []))
    header = ["MiB a thread"] + [f"GB/s t={t}" for t in threads] + (
        [f"t={threads[-1]} / t={threads[0]}"] if len(threads) > 1 else [])
    text = render(header, table, title="Read-modify-write stream, each thread its own array (bytes read + written)")
    data = {"benchmark": "bandwidth", "quick": args.quick, "machine": machine_info(threads), "rows": rows}
    finish(args.out, "bandwidth", data, [text], t0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
