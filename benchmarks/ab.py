"""A/B of the step's speed: two checkouts (or one under two environments), in alternating rounds, on one thread.

    python -m benchmarks.ab --a ../before --b . [--cases ring1k,ring100k,i210] [--rounds 3] [--repeats 5]
    python -m benchmarks.ab --a . --b . --env-b NUMBA_SLP_VECTORIZE=1

This VM's speed drifts by up to 25 % within minutes, so two versions are compared within a
round, not across sessions: each round runs A's cases, then B's, each version in a fresh
process with PYTHONPATH at its checkout and a numba cache folder of its own (under --out), so
neither reuses the other's machine code. Each case is simulated once to compile and warm, then
`--repeats` times; the rate is the evaluation loop's Mvups (`simulate(cfg, threads=1)`:
vehicle-updates over the loop's wall seconds, the warm-up from the warm-up cache). Prints best
and median per round and version, and writes DIR/ab.json and DIR/ab.txt.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, log
from benchmarks.workloads import RING_SPACING
from microsim.table import render

CASES = {  # name: (preset, overrides); rings in their wave regime (warmed 300 s), as in benchmarks.sim_speed
    "ring1k": ("ring", {"ring.vehicles": 1000, "ring.length": 1000 * RING_SPACING, "sim.warmup": 300.0,
                        "sim.horizon": 600.0}),
    "ring100k": ("ring", {"ring.vehicles": 100_000, "ring.length": 100_000 * RING_SPACING, "sim.warmup": 300.0,
                          "sim.horizon": 10.0}),
    "i210": ("i210", {}),
    "i210_nolc": ("i210", {"lane_change.enabled": False}),
    "i210_expert": ("i210", {"av.controller": "expert"}),
}
DEFAULT_CASES = ("ring1k", "ring100k", "i210")


def rates(name, repeats):
    """Mvups of `repeats` timed runs of case `name`, after one run that compiles and warms."""
    from microsim import scenarios
    from microsim.simulate import simulate
    preset, ov = CASES[name]
    cfg = scenarios.get(preset, {**ov, "sim.record_every": 0.0})
    simulate(cfg, threads=1, use_cache=True)
    out = []
    for _ in range(repeats):
        r = simulate(cfg, threads=1, use_cache=True)
        out.append(r.metrics[0]["vehicle_updates"] / r.wall_s / 1e6)
    return out


def _env_pairs(ap, items, flag):
    env = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"{flag}={item!r}: expected NAME=VALUE")
        env[key] = value
    return env


def _run_version(root, env, cases, repeats, cache):
    """One version's rates, from a fresh process at its checkout: {case: [Mvups, ...]}."""
    full = {**os.environ, **env, "PYTHONPATH": str(root), "MICROSIM_JIT_CACHE": str(cache),
            "MICROSIM_CACHE": str(cache / "warm")}
    # this file, run as a script, so that a checkout older than it can be measured: it imports
    # only microsim (and benchmarks.cli and .workloads) from the checkout on PYTHONPATH
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", ",".join(cases), "--repeats", str(repeats)]
    done = subprocess.run(cmd, cwd=root, env=full, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"benchmarks.ab: the run at {root} failed:\n{done.stderr.strip()}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], quick_help="one round, one repeat, ring1k only (for the tests)",
                repeats_help="timed runs per case and round (default 5, quick 1)", threads=False)
    ap.add_argument("--a", type=Path, default=Path("."), help="checkout A's root (default .)")
    ap.add_argument("--b", type=Path, default=Path("."), help="checkout B's root (default .)")
    ap.add_argument("--env-a", nargs="*", default=[], metavar="NAME=VALUE", help="environment for A's runs")
    ap.add_argument("--env-b", nargs="*", default=[], metavar="NAME=VALUE", help="environment for B's runs")
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES), help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds (default 3, quick 1)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    if repeats < 1:
        ap.error(f"--repeats={repeats}: must be at least 1")
    if args.worker is not None:
        print(json.dumps({c: rates(c, repeats) for c in args.worker.split(",")}))
        return 0
    cases = ["ring1k"] if args.quick else [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad or not cases:
        ap.error(f"--cases={args.cases!r}: each must be one of {', '.join(CASES)}")
    rounds = args.rounds if args.rounds is not None else (1 if args.quick else 3)
    if rounds < 1:
        ap.error(f"--rounds={rounds}: must be at least 1")
    versions = []
    for tag, root, env in (("A", args.a, _env_pairs(ap, args.env_a, "--env-a")),
                           ("B", args.b, _env_pairs(ap, args.env_b, "--env-b"))):
        root = root.resolve()
        if not (root / "microsim" / "__init__.py").is_file():
            ap.error(f"--{tag.lower()}={str(root)!r}: not a checkout of this project (no microsim/ there)")
        versions.append((tag, root, env))
    t0 = time.perf_counter()
    runs = []  # {"round", "version", "case", "mvups"}
    for r in range(1, rounds + 1):
        for tag, root, env in versions:
            log(f"round {r}/{rounds}: {tag} ({root}{' ' + ' '.join(f'{k}={v}' for k, v in env.items()) if env else ''})")
            got = _run_version(root, env, cases, repeats, Path(args.out).resolve() / "ab_jit" / tag)
            for case, mv in got.items():
                runs.append({"round": r, "version": tag, "case": case, "mvups": mv})
                log(f"  {case:12s} best {max(mv):6.2f}  median {statistics.median(mv):6.2f} Mvups")
    rows = []
    for case in cases:
        best = {tag: [max(x["mvups"]) for x in runs if x["case"] == case and x["version"] == tag] for tag, _, _ in versions}
        med = {tag: [statistics.median(x["mvups"]) for x in runs if x["case"] == case and x["version"] == tag]
               for tag, _, _ in versions}
        rows.append([case, " / ".join(f"{v:.1f}" for v in best["A"]), " / ".join(f"{v:.1f}" for v in best["B"]),
                     f"{statistics.median(med['A']):.1f}", f"{statistics.median(med['B']):.1f}",
                     f"{max(best['B']) / max(best['A']):.3f}"])
    table = render(["case", "A best, by round", "B best, by round", "A median", "B median", "B/A best"], rows,
                   title=f"Mvups on 1 thread, {rounds} round(s) x {repeats} run(s) a version")
    data = {"machine": machine_info([1]), "a": str(versions[0][1]), "b": str(versions[1][1]),
            "env_a": versions[0][2], "env_b": versions[1][2], "rounds": rounds, "repeats": repeats, "runs": runs}
    finish(args.out, "ab", data, [table], t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
