"""The machine's memory bandwidth for a read-modify-write stream, on 1 and 2 threads, by working-set size.

    python -m benchmarks.bandwidth [--out DIR] [--quick] [--repeats N] [--threads 1 2]

Each thread updates its own array (x = 0.999 x + 1, every byte read and written once a pass) of
a given size, in a compiled prange loop; the rate counts the bytes read and written. It bounds
what a batch on several threads can gain once the step's arrays outgrow the caches: compare a
step's bytes per vehicle-update (benchmarks.scaling: bytes per slot) times its rate with it.
Writes DIR/bandwidth.json and .txt.
"""
import time

import numba as nb
import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, log
from microsim.simulate import set_threads
from microsim.table import render

SIZES_MB = (1, 6, 12, 24, 48, 200)  # [MiB] per thread
QUICK_SIZES_MB = (1, 4)
BYTES_PER_PASS = 2e9  # [B] read and written per timed call, whatever the size (about 0.05 s)


@nb.njit(parallel=True, cache=True)
def _update(rows, passes):
    """Every thread's row updated in place `passes` times."""
    for t in nb.prange(rows.shape[0]):
        x = rows[t]
        for _ in range(passes):
            for k in range(x.shape[0]):
                x[k] = x[k] * 0.999 + 1.0


def rate(size_mb, threads, repeats, bytes_per_call=BYTES_PER_PASS):
    """Best read + write bytes per second of `threads` rows of size_mb MiB each."""
    set_threads(threads)
    n = int(size_mb * 2**20) // 8
    rows = np.ones((threads, n))
    passes = max(1, int(bytes_per_call / (2 * 8 * n * threads)))
    _update(rows, 1)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _update(rows, passes)
        best = min(best, time.perf_counter() - t0)
    return 2 * 8 * n * threads * passes / best


def main(argv=None):
    ap = parser(__doc__.splitlines()[0])
    args = ap.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    if repeats < 1:
        ap.error(f"--repeats={repeats}: must be at least 1")
    bad = [t for t in args.threads if t < 1 or t > nb.config.NUMBA_NUM_THREADS]
    if bad:
        ap.error(f"--threads={bad[0]}: must be between 1 and {nb.config.NUMBA_NUM_THREADS} (this machine's cores)")
    sizes = QUICK_SIZES_MB if args.quick else SIZES_MB
    t0 = time.perf_counter()
    rows, table = [], []
    for mb in sizes:
        cells = [mb]
        for t in args.threads:
            r = rate(mb, t, repeats, BYTES_PER_PASS / (20 if args.quick else 1))
            rows.append({"mb_per_thread": mb, "threads": t, "bytes_per_s": r})
            log(f"{mb:4d} MiB a thread, {t} thread(s): {r / 1e9:6.1f} GB/s")
            cells.append(f"{r / 1e9:.1f}")
        if len(args.threads) > 1:
            cells.append(f"{rows[-1]['bytes_per_s'] / rows[-len(args.threads)]['bytes_per_s']:.2f}")
        table.append(cells)
    header = ["MiB a thread"] + [f"GB/s t={t}" for t in args.threads]
    if len(args.threads) > 1:
        header.append(f"t={args.threads[-1]}/t={args.threads[0]}")
    text = render(header, table, title="Read-modify-write stream, each thread its own array (read + write bytes)")
    data = {"benchmark": "bandwidth", "quick": args.quick, "machine": machine_info(args.threads), "rows": rows}
    finish(args.out, "bandwidth", data, [text], t0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
