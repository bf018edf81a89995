"""Is a change to the step bit-identical? Hash every State array and the metrics of a fixed set of runs.

    python -m benchmarks.state_hashes --out DIR [--quick]                     # before the change
    python -m benchmarks.state_hashes --out DIR2 --against DIR/state_hashes.json  # after it

The runs cover the step's paths: a noisy ring, one with Follower Stopper AVs, `i210` with the
all-human baseline, the expert and a learned policy (the committed results/ policy), `i210` under
`road.limit_model=desired` with the approach rule, and a one-lane highway with Poisson inflow.
Each is simulated on 1 thread from scratch (no warm-up cache); DIR/state_hashes.json gets the
hashes. With --against, exits 1 if any hash differs, and names the runs and arrays that do.
--quick shortens every run (for the tests). Run it from each checkout's root, with PYTHONPATH
pointing at that checkout when one shares the other's virtualenv.
"""
import hashlib
import json
import sys
from pathlib import Path

from benchmarks.cli import parser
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
}
QUICK = {"sim.warmup": 40.0, "sim.horizon": 20.0}  # [s] every run, with --quick


def _digest(a):
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


def hashes(quick=False):
    """{run: {State field or "metrics": hash}}."""
    out = {}
    for name, (preset, ov) in CASES.items():
        res = simulate(scenarios.get(preset, {**ov, **(QUICK if quick else {})}), threads=1, use_cache=False)
        st = res.state
        out[name] = {f: _digest(getattr(st, f)) for f in st._fields}
        out[name]["metrics"] = hashlib.sha256(json.dumps(res.metrics[0], sort_keys=True, default=str)
                                              .encode()).hexdigest()[:16]
    return out


def differences(a, b):
    """[(run, field)] whose hashes differ between two outputs of `hashes` (a run or field in one only counts)."""
    return [(run, f) for run in sorted(set(a) | set(b))
            for f in sorted(set(a.get(run, {})) | set(b.get(run, {}))) if a.get(run, {}).get(f) != b.get(run, {}).get(f)]


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], quick_help="short runs (for the tests)", repeats_help=None, threads=False)
    ap.add_argument("--against", type=Path, help="state_hashes.json from another checkout, to compare with")
    args = ap.parse_args(argv)
    if args.against is not None and not args.against.is_file():
        ap.error(f"--against={str(args.against)!r} is not a file")
    got = hashes(args.quick)
    path = Path(args.out) / "state_hashes.json"
    write_json(path, got)
    print(f"wrote {path}")
    if args.against is None:
        return 0
    diff = differences(json.loads(args.against.read_text()), got)
    for run, f in diff:
        print(f"differs: {run}.{f}")
    print("bit-identical" if not diff else f"{len(diff)} hashes differ")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
