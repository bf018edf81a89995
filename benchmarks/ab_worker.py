"""One version's runs for benchmarks.ab, in a process of its own: python ab_worker.py ROOT SPEC OUT.

SPEC is a JSON file {"repeats": N, "cases": {name: [preset, overrides]}}; OUT gets {name: [Mvups, ...]}.
It imports only `microsim.scenarios` and `microsim.simulate`, from the checkout at ROOT (which
must be first on PYTHONPATH), so that a checkout older than benchmarks.ab can be measured as long
as its `simulate(cfg, threads=, use_cache=)` returns `wall_s` and `metrics[0]["vehicle_updates"]`.
"""
import json
import sys
from pathlib import Path


def rates(simulate, cfg, repeats):
    """Mvups of `repeats` runs of cfg on 1 thread after one that compiles and warms (the warm-up from
    the warm-up cache): the evaluation loop's vehicle-updates over its wall seconds."""
    simulate(cfg, threads=1, use_cache=True)
    out = []
    for _ in range(repeats):
        r = simulate(cfg, threads=1, use_cache=True)
        out.append(r.metrics[0]["vehicle_updates"] / r.wall_s / 1e6)
    return out


def main(argv):
    root, spec, out = (Path(a).resolve() for a in argv)
    import microsim
    if root not in Path(microsim.__file__).resolve().parents:
        print(f"ab_worker: microsim imported from {microsim.__file__}, not from ROOT={root} "
              "(put ROOT first on PYTHONPATH)", file=sys.stderr)
        return 2
    from microsim import scenarios
    from microsim.simulate import simulate
    s = json.loads(spec.read_text())
    got = {name: rates(simulate, scenarios.get(preset, {**ov, "sim.record_every": 0.0}), int(s["repeats"]))
           for name, (preset, ov) in s["cases"].items()}
    out.write_text(json.dumps(got))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
