"""Are the results the same bit for bit whatever CPU the kernels are compiled for? benchmarks.state_hashes per target.

    python -m benchmarks.cpu_targets [--out DIR] [--quick] [--targets host,generic,haswell,skylake-avx512] [--reuse]

Runs `python -m benchmarks.state_hashes` once per target in a fresh process: the host's own CPU, and
NUMBA_CPU_NAME set to each named LLVM target with NUMBA_CPU_FEATURES its instruction sets
(FEATURES: numba otherwise keeps the host's, AVX-512 included, under any name but generic):
generic x86-64 (SSE2 only), haswell (AVX2 and FMA, no AVX-512), skylake-avx512 (AVX-512 F, CD,
BW, DQ and VL only), each with a compile cache and a warm-up cache of its own, so no target runs
code compiled for another. Two run at a time (one thread each). Then every target's
hashes are compared with the host's by name (state_hashes.compare): every State array, every
accumulator column and every metric of its runs. A target that cannot run here (an instruction
set the host lacks) fails and is reported as such. Writes DIR/cpu_targets.json and .txt; exits 1
if any target's hashes differ from the host's. --reuse compares the files an earlier run left in DIR
instead of running the targets again.
"""
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, log
from benchmarks.state_hashes import compare
from microsim.output.table import render

ROOT = Path(__file__).resolve().parent.parent
TARGETS = ("host", "generic", "haswell", "skylake-avx512")
_AVX2 = "+64bit,+sse,+sse2,+sse3,+ssse3,+sse4.1,+sse4.2,+popcnt,+cmov,+cx16,+avx,+avx2,+fma,+bmi,+bmi2,+f16c,+lzcnt,+movbe"
FEATURES = {  # NUMBA_CPU_FEATURES of each named target ("": the name's own, which is right for generic)
    "generic": "",
    "haswell": _AVX2 + ",-avx512f",
    "skylake-avx512": _AVX2 + ",+avx512f,+avx512cd,+avx512bw,+avx512dq,+avx512vl,-avx512vbmi,-avx512vbmi2,-avx512ifma,"
                      "-avx512vnni,-avx512bf16,-avx512bitalg,-avx512vpopcntdq,-avx512vp2intersect,-avx512fp16",
}
PARALLEL = 2  # [-] targets run at once, one thread each


def run_target(target, out, quick):
    """(target, wall seconds, return code, stderr's tail) of state_hashes compiled for `target`."""
    d = out / target
    d.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(d / "jit"), "MICROSIM_CACHE": str(d / "cache"),
           "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    env.pop("NUMBA_CPU_NAME", None)
    env.pop("NUMBA_CPU_FEATURES", None)
    if target != "host":
        env["NUMBA_CPU_NAME"] = target
        if FEATURES.get(target):
            env["NUMBA_CPU_FEATURES"] = FEATURES[target]
    cmd = [sys.executable, "-m", "benchmarks.state_hashes", "--out", str(d)] + (["--quick"] if quick else [])
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    return target, time.perf_counter() - t0, p.returncode, p.stderr[-400:]


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], threads=False)
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated (default {','.join(TARGETS)})")
    ap.add_argument("--reuse", action="store_true", help="compare the state_hashes files already in DIR/<target>/")
    args = ap.parse_args(argv)
    targets = [t for t in args.targets.split(",") if t]
    if "host" not in targets:
        targets.insert(0, "host")
    out = Path(args.out)
    t_start = time.perf_counter()
    log(f"state_hashes under {len(targets)} CPU targets, {PARALLEL} at a time")
    if args.reuse:
        runs = [(t, float("nan"), 0, "") for t in targets]
    else:
        with ThreadPoolExecutor(PARALLEL) as pool:
            runs = list(pool.map(lambda t: run_target(t, out, args.quick), targets))
    hashes = {}
    for target, _, rc, err in runs:
        path = out / target / "state_hashes.json"
        if rc == 0 and path.is_file():
            d = json.loads(path.read_text())
            hashes[target] = {k: v for k, v in d.items() if isinstance(v, dict) and k not in ("machine", "settings")}
        else:
            log(f"{target}: failed (exit {rc}): {err.strip().splitlines()[-1] if err.strip() else ''}")
    rows, result = [], {}
    for target, wall, rc, _ in runs:
        if target not in hashes:
            result[target] = {"ran": False, "wall_s": wall, "exit": rc}
            rows.append([target, "no", f"{wall:.0f}", "-", "-"])
            continue
        n = sum(len(v) for v in hashes[target].values())
        diff, _ = compare(hashes["host"], hashes[target]) if "host" in hashes else ([("host", "*")], [])
        result[target] = {"ran": True, "wall_s": wall, "hashes": n, "differences": [list(x) for x in diff]}
        rows.append([target, "yes", f"{wall:.0f}", str(n), str(len(diff))])
    identical = all(r.get("ran") and not r["differences"] for r in result.values())
    table = render(["target", "ran", "wall [s]", "hashes", "differ from the host's"], rows,
                   title="benchmarks.state_hashes compiled for each CPU target (NUMBA_CPU_NAME), one process each")
    verdict = ("identical: every hash of every target equals the host's" if identical
               else "NOT identical: see the differences in cpu_targets.json")
    data = {"benchmark": "cpu_targets", "quick": bool(args.quick), "machine": machine_info([1]),
            "targets": result, "identical": identical}
    finish(out, "cpu_targets", data, [table], t_start, notes=[verdict])
    return 0 if identical else 1


if __name__ == "__main__":
    raise SystemExit(main())
