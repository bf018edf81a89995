"""Is a change to the step bit-identical? Hash every State array and the metrics of a fixed set of runs.

    python -m benchmarks.state_hashes --out DIR [--quick]                     # before the change
    python -m benchmarks.state_hashes --out DIR2 --against DIR/state_hashes.json  # after it

The runs cover the step's paths: a noisy ring, one with Follower Stopper AVs, `i210` with the
all-human baseline, the expert and a learned policy (the committed results/ policy), `i210` under
`road.limit_model=desired` with the approach rule, a one-lane highway with Poisson inflow, and two
roads of segments (Flow's merge with its on-ramp, the lane drop). Each is simulated on 1 thread
from scratch (no warm-up cache); DIR/state_hashes.json gets the hashes, by name: each State array,
each accumulator column of State.acc (`acc.<NAME>`, microsim.accumulators.NAMES) and each metric
(`metrics.<key>`), besides the whole `acc` array and `metrics` dict. With --against, the names both
files hold are compared; a name (or run) only this code has is reported as new, not as a
difference, so adding an array, an accumulator column or a metric leaves the others checkable; a
name only the other file has is a difference. A file from before the per-name hashes holds only
the whole `acc` and `metrics`: this code's are then matched against it with the columns appended
since (a prefix of the columns) or the metrics added since (up to MAX_NEW_METRICS keys) left out,
and those are reported as new. Exits 1 if anything differs, and names the runs and names that do.
--quick shortens every run (for the tests). Run it from each checkout's root, with PYTHONPATH
pointing at that checkout when one shares the other's virtualenv.
"""
import hashlib
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.cli import parser
from microsim import accumulators as ACC
from microsim import scenarios
from microsim.io import write_json
from microsim.simulate import simulate

POLICY = Path(__file__).resolve().parent.parent / "results" / "train" / "imitated_history_s0" / "policy.npz"
CASES = {  # name: (preset, overrides)
    "ring": ("ring", {}),
    "ring_fs": ("ring", {"av.controller": "fs", "av.penetration": 0.0455, "av.u": 4.0}),
    "i210_idm": ("i210", {"sim.horizon": 300.0}),
    "i210_expert": ("i210", {"av.controller": "expert", "sim.horizon": 300.0}),
    "i210_policy": ("i210", {"av.controller": "policy", "av.policy": str(POLICY), "sim.horizon": 300.0}),
    "i210_desired_approach": ("i210", {"road.limit_model": "desired", "road.approach": True,
                                       "av.controller": "expert", "sim.horizon": 300.0, "sim.warmup": 1200.0}),
    "h1_poisson_fs": ("highway-1lane", {"inflow.headways": "poisson", "av.controller": "fs",
                                        "av.penetration": 0.2, "sim.warmup": 600.0, "sim.horizon": 300.0}),
    "merge_expert": ("merge", {"av.controller": "expert", "sim.horizon": 300.0}),
    "lane_drop_fs": ("lane-drop", {"av.controller": "fs", "inflow.headways": "poisson", "sim.horizon": 300.0}),
}
QUICK = {"sim.warmup": 40.0, "sim.horizon": 20.0}  # [s] every run, with --quick
GROUPS = ("acc", "metrics")  # hashed whole and by name: "acc.<column>", "metrics.<key>"
MAX_NEW_METRICS = 3  # [-] metrics an old file's whole metrics hash may lack and still be matched


def _digest(a):
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def _json_digest(value):
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_hashes(state, metrics):
    """{name: hash} of one run: each State array, each accumulator column and each metric, and the
    whole acc array and metrics dict."""
    out = {f: _digest(getattr(state, f)) for f in state._fields}
    for c, name in enumerate(ACC.NAMES):
        out[f"acc.{name}"] = _digest(state.acc[..., c])
    out["metrics"] = _json_digest(metrics)
    for k, v in metrics.items():
        out[f"metrics.{k}"] = _json_digest(v)
    return out


def hashes(quick=False, live=None):
    """{run: {name: hash}}; `live`, a dict, receives each run's (State, metrics) for matching an old file."""
    out = {}
    for name, (preset, ov) in CASES.items():
        res = simulate(scenarios.get(preset, {**ov, **(QUICK if quick else {})}), threads=1, use_cache=False)
        out[name] = run_hashes(res.state, res.metrics[0])
        if live is not None:
            live[name] = (res.state, res.metrics[0])
    return out


def _lacks(group, old_hash, state, metrics):
    """The names of `group` that an old file's whole hash lacks, if this run's equals it once they are
    left out; None if no such names are found."""
    if group == "acc":
        acc = state.acc
        for k in range(acc.shape[-1], 0, -1):  # columns are only ever appended
            if _digest(acc[..., :k]) == old_hash:
                return list(ACC.NAMES[k:])
        return None
    keys = sorted(metrics)
    for r in range(MAX_NEW_METRICS + 1):
        for drop in itertools.combinations(keys, r):
            if _json_digest({k: v for k, v in metrics.items() if k not in drop}) == old_hash:
                return list(drop)
    return None


def compare(a, b, live=None):
    """(differences, new): [(run, name)] whose hashes differ between an older output `a` of `hashes` and
    a newer `b`, or that only `a` holds; and [(run, name)] that only `b` holds (name "*": a whole run).
    Where `a` holds a group (acc, metrics) only whole and `b` by name, the whole hashes decide, matched
    through `live` (hashes' live runs of `b`) when they differ; without it they are a difference."""
    diff, new = [], []
    for run in sorted(set(a) | set(b)):
        if run not in b:
            diff.append((run, "*"))
            continue
        if run not in a:
            new.append((run, "*"))
            continue
        ha, hb = a[run], b[run]
        done = set()
        for g in GROUPS:
            named_a = {k for k in ha if k.startswith(g + ".")}
            named_b = {k for k in hb if k.startswith(g + ".")}
            if named_a and named_b:
                done.add(g)  # compared name by name: the whole hash changes whenever a name is added
            elif named_b and g in ha and g in hb:
                done |= {g} | named_b
                if ha[g] == hb[g]:
                    continue
                lacks = _lacks(g, ha[g], *live[run]) if live is not None and run in live else None
                if lacks is None:
                    diff.append((run, g))
                else:
                    new += [(run, f"{g}.{n}") for n in lacks]
        for k in sorted((set(ha) | set(hb)) - done):
            if k not in hb or (k in ha and ha[k] != hb[k]):
                diff.append((run, k))
            elif k not in ha:
                new.append((run, k))
    return diff, new


def differences(a, b, live=None):
    """[(run, name)] whose hashes differ between two outputs of `hashes` (or that only `a` holds)."""
    return compare(a, b, live)[0]


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], quick_help="short runs (for the tests)", repeats_help=None, threads=False)
    ap.add_argument("--against", type=Path, help="state_hashes.json from another checkout, to compare with")
    args = ap.parse_args(argv)
    if args.against is not None and not args.against.is_file():
        ap.error(f"--against={str(args.against)!r} is not a file")
    live = {}
    got = hashes(args.quick, live)
    path = Path(args.out) / "state_hashes.json"
    write_json(path, got)
    print(f"wrote {path}")
    if args.against is None:
        return 0
    diff, new = compare(json.loads(args.against.read_text()), got, live)
    for run, name in diff:
        print(f"differs: {run} (a run only the other file has)" if name == "*" else f"differs: {run}.{name}")
    for run, name in new:
        print(f"new: {run} (a run the other file lacks)" if name == "*" else f"new: {run}.{name}")
    n_new = f"; {len(new)} new, not in the other file" if new else ""
    print(f"bit-identical{n_new}" if not diff else f"{len(diff)} hashes differ{n_new}")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
