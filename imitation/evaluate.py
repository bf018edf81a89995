"""Evaluate a learned policy beside the baseline and the expert: one cell or the 27-cell grid."""
from dataclasses import replace

from controllers import policy as policy_file
from microsim import scenarios
from microsim.cli import run_methods_grid, run_one


def policy_config(cfg, path):
    """cfg with AVs running the policy file at `path`, observation spec taken from the file."""
    _, meta = policy_file.load(path)
    return replace(cfg, av=replace(cfg.av, controller="policy", policy=str(path)),
                   obs=replace(cfg.obs, history=meta["history"], every=meta["every_s"]))


def methods_for(cfg, policies):
    """{name: config}: baseline, expert, then each named policy file."""
    out = {"baseline": replace(cfg, av=replace(cfg.av, controller="idm")),
           "expert": replace(cfg, av=replace(cfg.av, controller="expert"))}
    for name, path in policies.items():
        out[name] = policy_config(cfg, path)
    return out


def evaluate(path, cfg=None, grid=False, out="out/evaluate", threads=None, quiet=False):
    """Metrics (and figures) of the policy at `path` against baseline and expert."""
    cfg = cfg or scenarios.get("i210")
    methods = methods_for(cfg, {"policy": path})
    if grid:
        return run_methods_grid(methods, out, threads, quiet)
    return {name: run_one(c, f"{out}/{name}", threads=threads, quiet=quiet) for name, c in methods.items()}
