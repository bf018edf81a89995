"""Evaluate a learned policy beside the baseline and the expert: one cell or the 27-cell grid."""
from dataclasses import replace
from pathlib import Path

from imitation.config import ROAD
from microsim import policy_file, scenarios
from microsim.batch.runs import run_methods_grid, run_one


def policy_config(cfg, path):
    """cfg with AVs running the policy file at `path`, observation spec taken from the file."""
    _, meta = policy_file.load(path)
    return replace(cfg.with_controller("policy", str(path)),
                   obs=replace(cfg.obs, history=meta["history"], every=meta["every_s"]))


def methods_for(cfg, policies):
    """{name: config}: baseline, expert, then each named policy file."""
    out = {"baseline": cfg.with_controller("idm"), "expert": cfg.with_controller("expert")}
    for name, path in policies.items():
        out[name] = policy_config(cfg, path)
    return out


def policy_names(paths):
    """Method names for policy files: "policy" for one; for several, each file's folder (its run)."""
    paths = [Path(p) for p in (paths if isinstance(paths, (list, tuple)) else [paths])]
    if len(paths) == 1:
        return {"policy": paths[0]}
    names = [p.parent.name or p.stem for p in paths]
    if len(set(names)) < len(names):
        names = [str(p) for p in paths]
    return dict(zip(names, paths))


def evaluate(paths, cfg=None, grid=False, out="out/evaluate", threads=None, quiet=False):
    """Metrics (and figures) of the policy file(s) at `paths` against baseline and expert; on the grid,
    policies of one observation spec run as one batch."""
    cfg = cfg or scenarios.get(ROAD)
    methods = methods_for(cfg, policy_names(paths))
    if grid:
        return run_methods_grid(methods, out, threads, quiet)
    return {name: run_one(c, f"{out}/{name}", threads=threads, quiet=quiet) for name, c in methods.items()}
