"""A/B of the step's speed: two checkouts (or one under two environments), in alternating rounds, on one thread.

    python -m benchmarks.ab --a ../before --b . [--cases ring1k,ring100k,i210] [--rounds 3] [--repeats 5]
    python -m benchmarks.ab --a . --b . --env-b NUMBA_SLP_VECTORIZE=1

This machine's speed drifts between runs minutes apart (docs/performance-log.md), so two versions
are compared within a round: each round runs A's cases, then B's, each version in a fresh
process (benchmarks/ab_worker.py) with PYTHONPATH at its checkout and its environment. Every
invocation starts each version from empty numba and warm-up caches of its own (NUMBA_CACHE_DIR
under --out), so no version runs machine code compiled for the other or under another
environment; the first round pays the compile, untimed. Each case is simulated once to warm,
then --repeats times; the rate is the evaluation loop's Mvups (`simulate(cfg, threads=1)`).
Prints each round's best of each version and their ratio, and writes DIR/ab.json and DIR/ab.txt.
"""
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.cli import parser
from benchmarks.machine import git_revision, machine_info
from benchmarks.report import finish, log
from benchmarks.workloads import RING_SPACING, RING_WARMUP_S
from microsim.output.table import render

RING_1K_HORIZON_S = 600.0    # [s] timed after the warm-up: 1,500 steps of 1,000 vehicles
RING_100K_HORIZON_S = 10.0   # [s] 25 steps of 100,000 vehicles
CASES = {  # name: (preset, overrides); the rings in their wave regime, after RING_WARMUP_S
    "ring1k": ("ring", {"ring.vehicles": 1000, "ring.length": 1000 * RING_SPACING, "sim.warmup": RING_WARMUP_S,
                        "sim.horizon": RING_1K_HORIZON_S}),
    "ring100k": ("ring", {"ring.vehicles": 100_000, "ring.length": 100_000 * RING_SPACING,
                          "sim.warmup": RING_WARMUP_S, "sim.horizon": RING_100K_HORIZON_S}),
    "ring1k_lean": ("ring", {"ring.vehicles": 1000, "ring.length": 1000 * RING_SPACING, "sim.warmup": RING_WARMUP_S,
                             "sim.horizon": RING_1K_HORIZON_S, "sim.metrics": "lean"}),
    "i210": ("i210", {}),
    "i210_lean": ("i210", {"sim.metrics": "lean"}),
    "i210_nolc": ("i210", {"lane_change.enabled": False}),
    "i210_expert": ("i210", {"av.controller": "expert"}),
}
DEFAULT_CASES = ("ring1k", "ring100k", "i210")
QUICK_CASES = ("ring1k",)
WORKER = Path(__file__).resolve().parent / "ab_worker.py"
OWN_ENV = ("PYTHONPATH", "NUMBA_CACHE_DIR", "MICROSIM_CACHE", "MICROSIM_JIT_CACHE")  # set here for each version


def _env_pairs(ap, items, flag):
    env = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"{flag}={item!r}: expected NAME=VALUE")
        if key in OWN_ENV:
            ap.error(f"{flag}={item!r}: benchmarks.ab sets {key} for each version; any name but {', '.join(OWN_ENV)}")
        env[key] = value
    return env


def run_version(root, env, cases, repeats, cache):
    """One version's rates, from a fresh process at its checkout: {case: [Mvups, ...]}."""
    cache.mkdir(parents=True, exist_ok=True)
    spec, out = cache / "spec.json", cache / "rates.json"
    spec.write_text(json.dumps({"repeats": repeats, "cases": {c: CASES[c] for c in cases}}))
    out.unlink(missing_ok=True)
    full = {**os.environ, **env, "PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(cache / "numba"),
            "MICROSIM_CACHE": str(cache / "warm")}
    full.pop("MICROSIM_JIT_CACHE", None)  # under NUMBA_CACHE_DIR, unused
    done = subprocess.run([sys.executable, str(WORKER), str(root), str(spec), str(out)], cwd=root, env=full)
    if done.returncode != 0 or not out.is_file():
        raise SystemExit(f"benchmarks.ab: the run at {root} failed (exit {done.returncode}; its messages above)")
    return json.loads(out.read_text())


def summary(runs, cases, tags=("A", "B")):
    """Rows of the table: per case, each round's best of A and B, their ratio, the ratios' median,
    and the median of every run of each version."""
    rows = []
    for case in cases:
        best = {t: [max(x["mvups"]) for x in runs if x["case"] == case and x["version"] == t] for t in tags}
        every = {t: [m for x in runs if x["case"] == case and x["version"] == t for m in x["mvups"]] for t in tags}
        ratio = [b / a for a, b in zip(best[tags[0]], best[tags[1]])]
        rows.append({"case": case, "best_a": best[tags[0]], "best_b": best[tags[1]], "ratio_by_round": ratio,
                     "ratio_median": statistics.median(ratio), "median_a": statistics.median(every[tags[0]]),
                     "median_b": statistics.median(every[tags[1]])})
    return rows


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], quick_help="one round, one repeat, ring1k unless --cases (a smoke test)",
                repeats_help="timed runs per case and round (default 5, quick 1)", threads=False)
    ap.add_argument("--a", type=Path, default=Path("."), help="checkout A's root (default .)")
    ap.add_argument("--b", type=Path, default=Path("."), help="checkout B's root (default .)")
    ap.add_argument("--env-a", nargs="*", default=[], metavar="NAME=VALUE", help="environment for A's runs")
    ap.add_argument("--env-b", nargs="*", default=[], metavar="NAME=VALUE", help="environment for B's runs")
    ap.add_argument("--cases", default=None,
                    help=f"comma-separated, of {', '.join(CASES)} (default {','.join(DEFAULT_CASES)}; quick "
                         f"{','.join(QUICK_CASES)})")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds (default 3, quick 1)")
    args = ap.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    if repeats < 1:
        ap.error(f"--repeats={repeats}: must be at least 1")
    rounds = args.rounds if args.rounds is not None else (1 if args.quick else 3)
    if rounds < 1:
        ap.error(f"--rounds={rounds}: must be at least 1")
    if args.cases is None:
        cases = list(QUICK_CASES if args.quick else DEFAULT_CASES)
    else:
        cases = args.cases.split(",")
        if not all(c in CASES for c in cases) or len(set(cases)) != len(cases):
            ap.error(f"--cases={args.cases!r}: distinct names, each one of {', '.join(CASES)}")
    versions = []
    for tag, root, env in (("A", args.a, _env_pairs(ap, args.env_a, "--env-a")),
                           ("B", args.b, _env_pairs(ap, args.env_b, "--env-b"))):
        root = root.resolve()
        if not (root / "microsim" / "__init__.py").is_file():
            ap.error(f"--{tag.lower()}={str(root)!r}: not a checkout of this project (no microsim/ there)")
        versions.append((tag, root, env))
    caches = Path(args.out).resolve() / "ab_jit"
    shutil.rmtree(caches, ignore_errors=True)  # every invocation compiles afresh
    t0 = time.perf_counter()
    runs = []  # {"round", "version", "case", "mvups"}
    for r in range(1, rounds + 1):
        for tag, root, env in versions:
            extra = "".join(f" {k}={v}" for k, v in env.items())
            log(f"round {r}/{rounds}: {tag} ({root}{extra})")
            for case, mv in run_version(root, env, cases, repeats, caches / tag).items():
                runs.append({"round": r, "version": tag, "case": case, "mvups": mv})
                log(f"  {case:12s} best {max(mv):6.2f}  median {statistics.median(mv):6.2f} Mvups")
    rows = summary(runs, cases)
    by_round = lambda xs, d: " / ".join(f"{x:.{d}f}" for x in xs)
    table = render(["case", "A best, by round", "B best, by round", "B/A, by round", "B/A median", "A median",
                    "B median"],
                   [[x["case"], by_round(x["best_a"], 1), by_round(x["best_b"], 1), by_round(x["ratio_by_round"], 3),
                     f"{x['ratio_median']:.3f}", f"{x['median_a']:.1f}", f"{x['median_b']:.1f}"] for x in rows],
                   title=f"Mvups on 1 thread, {rounds} round(s) x {repeats} run(s) a version and case")
    data = {"benchmark": "ab", "quick": args.quick, "cases": cases, "rounds": rounds, "repeats": repeats,
            "machine": machine_info([1]), "summary": rows, "runs": runs,
            "versions": {tag: {"root": str(root), "env": env, "git": git_revision(root)}
                         for tag, root, env in versions}}
    finish(args.out, "ab", data, [table], t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
