"""Command line: `microsim run`, `microsim scenarios`, `microsim gap-recovery` (docs/architecture.md contract; the demo is `imitation demo`).

Bad input gets one line on stderr naming the key, the value and what is allowed, and exit status 2.
"""
import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from controllers import jit_cache
from controllers.validation import ConfigError
from microsim import plots, scenarios
from microsim.config import CONTROLLERS, apply_overrides, known_keys, parse_set_args, to_dict
from microsim.io import write_json
from microsim.metrics import grid_average
from microsim.simulate import simulate
from microsim.table import relative_change, render

SUMMARY_KEYS = ("mean_speed", "speed_std", "approach_speed", "accel_abs_mean", "accel_abs_mean_paper", "mpg",
                "mpg_segments", "mpg_paper_code", "outflow_vph_per_lane", "vehicles_final", "vehicles_waiting",
                "lane_changes", "safety_interventions", "collisions")
GRID_TABLE_KEYS = ("mpg", "mpg_segments", "mpg_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
                   "outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed")


def _controller(text):
    if text in CONTROLLERS and text != "policy" or text.startswith("policy:") and len(text) > 7:
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose idm, fs, expert or policy:PATH)")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def build_config(name, sets=(), controller=None, seed=None):
    """Preset + --set overrides + --controller + --seed, validated."""
    cfg = scenarios.get(name, parse_set_args(sets))
    extra = {}
    if controller is not None and controller.startswith("policy:"):
        from controllers import policy as policy_file
        path = controller.split(":", 1)[1]
        _, meta = policy_file.load(path)
        extra.update({"av.controller": "policy", "av.policy": path, "obs.history": meta["history"],
                      "obs.every": meta["every_s"]})
    elif controller is not None:
        extra["av.controller"] = controller
    if seed is not None:
        extra["sim.seed"] = seed
    return apply_overrides(cfg, extra)


def marks(cfg):
    if cfg.is_ring:
        return ()
    return ((cfg.road.entry_length, "section start"), (cfg.road.slow_start, f"slow segment ({cfg.road.end_speed:g} m/s)"))


def run_one(cfg, out, plot=True, threads=None, quiet=False):
    """Simulate one scenario, write metrics.json (and timespace.png), return the metrics."""
    res = simulate(cfg, record=plot, threads=threads, progress=not quiet)
    m = dict(scenario=cfg.name, seed=cfg.sim.seed, config=to_dict(cfg), dt=cfg.sim.dt, **res.metrics[0],
             wall_s=res.wall_s, warmup_wall_s=res.warmup_wall_s, compile_s=res.compile_s,
             warmup_cached=bool(res.warmups_cached))
    out = Path(out)
    write_json(out / "metrics.json", m)
    if plot and res.trajectories:
        title = f"{cfg.name}: controller {cfg.av.controller}" + (
            "" if cfg.is_ring else f", inflow {cfg.inflow.rate:g} veh/h/lane, end speed {cfg.road.end_speed:g} m/s")
        plots.timespace(res.trajectories[0], out / "timespace.png", title, marks(cfg))
    if not quiet:
        print(render(["metric", "value"], [[k, m[k]] for k in SUMMARY_KEYS if k in m],
                     title=f"{cfg.name} ({cfg.av.controller}), evaluation window {cfg.sim.horizon:g} s"))
        print(f"simulated {m['vehicle_updates']:,} vehicle-updates; eval loop {res.wall_s:.2f} s, "
              f"warm-up loop {res.warmup_wall_s:.2f} s{' (cached)' if res.warmups_cached else ''}, "
              f"compile {res.compile_s:.2f} s -> {out}")
    return m


def run_with_baseline(cfg, out, plot=True, threads=None):
    """A controlled run and, beside it, the all-human baseline of the same scenario (in out/baseline),
    with one table of both and the relative change; returns (metrics, baseline metrics)."""
    base_cfg = replace(cfg, av=replace(cfg.av, controller="idm", policy=""))
    m = run_one(cfg, out, plot=plot, threads=threads, quiet=True)
    base = run_one(base_cfg, Path(out) / "baseline", plot=False, threads=threads, quiet=True)
    rows = [[k, base[k], m[k], relative_change(m[k], base[k])] for k in SUMMARY_KEYS if k in m]
    print(render(["metric", "baseline", cfg.av.controller, "change [%]"], rows,
                 title=f"{cfg.name}, evaluation window {cfg.sim.horizon:g} s"))
    print(f"simulated {m['vehicle_updates'] + base['vehicle_updates']:,} vehicle-updates; eval loops "
          f"{m['wall_s'] + base['wall_s']:.2f} s -> {out} (baseline in {Path(out) / 'baseline'})")
    return m, base


def run_grids(methods, threads=None, quiet=False):
    """{name: the 27 cells' metrics} for each method's config; methods whose scenarios can share a
    batch (the same observation spec) run as one batch, each scenario with its own policy."""
    batches = {}
    for name, cfg in methods.items():
        batches.setdefault((cfg.obs.history, cfg.obs.every), []).append(name)
    out = {}
    for names in batches.values():
        grids = [scenarios.grid(methods[n]) for n in names]
        res = simulate([c for g in grids for c in g], threads=threads, progress=not quiet)
        k = 0
        for name, cells in zip(names, grids):
            out[name] = [dict(cell=scenarios.cell_name(c), inflow=c.inflow.rate, end_speed=c.road.end_speed,
                              controller=c.av.controller, seed=c.sim.seed, **m)
                         for c, m in zip(cells, res.metrics[k:k + len(cells)])]
            k += len(cells)
    return {name: out[name] for name in methods}


def _grid_values(cells, key):
    vals = np.full((len(scenarios.GRID_END_SPEEDS), len(scenarios.GRID_INFLOWS)), np.nan)
    for m in cells:
        r = scenarios.GRID_END_SPEEDS.index(m["end_speed"])
        c = scenarios.GRID_INFLOWS.index(int(m["inflow"]))
        vals[r, c] = m.get(key, np.nan)
    return vals


def run_grid(cfg, out, threads=None, quiet=False):
    """All 27 cells as one batch (and the all-human baseline beside any controller)."""
    if cfg.is_ring:
        raise ConfigError(f"--grid applies to open roads; scenario {cfg.name!r} is a ring")
    methods = {}
    if cfg.av.controller != "idm":
        methods["baseline"] = replace(cfg, av=replace(cfg.av, controller="idm"))
    methods["baseline" if cfg.av.controller == "idm" else cfg.av.controller] = cfg
    return run_methods_grid(methods, out, threads, quiet)


def run_methods_grid(methods, out, threads=None, quiet=False):
    """Each method's config over the 27 cells (one batch per method); writes cells/, grid.json,
    heatmaps and, with several methods, side-by-side comparisons. The first method is the reference."""
    out = Path(out)
    t0 = time.perf_counter()
    results = run_grids(methods, threads, quiet)
    first = next(iter(methods.values()))
    summary = {"scenario": first.name, "configs": {n: to_dict(c) for n, c in methods.items()},
               "inflows": scenarios.GRID_INFLOWS, "end_speeds": scenarios.GRID_END_SPEEDS, "methods": {}}
    for meth, cells in results.items():
        for m in cells:
            write_json(out / "cells" / meth / f"{m['cell']}.json", m)
        summary["methods"][meth] = {"average": grid_average(cells), "cells": cells}
    summary["wall_s_total"] = time.perf_counter() - t0
    write_json(out / "grid.json", summary)
    for meth, cells in results.items():
        plots.heatmaps([
            ("mean speed [m/s]", _grid_values(cells, "mean_speed"), "viridis", ".1f", None),
            ("speed std [m/s]", _grid_values(cells, "speed_std"), "magma_r", ".2f", None),
            ("outflow [veh/h/lane]", _grid_values(cells, "outflow_vph_per_lane"), "cividis", ".0f", None),
        ], scenarios.GRID_INFLOWS, scenarios.GRID_END_SPEEDS, out / f"heatmap_{meth}.png",
            suptitle=f"{first.name}: {meth}")
    if len(results) > 1:
        _compare_heatmaps(results, out / "heatmap_compare.png", first.name)
    if not quiet:
        print(grid_table(summary))
        n_cells = len(next(iter(results.values())))
        print(f"grid of {n_cells} cells x {len(results)} method(s) in {summary['wall_s_total']:.1f} s -> {out}")
    return summary


def _compare_heatmaps(methods, path, title):
    metrics = (("mpg", "mpg", "RdYlGn", ".1f"), ("accel_abs_mean", "|accel| [m/s^2]", "RdYlGn_r", ".2f"),
               ("outflow_vph_per_lane", "outflow [veh/h/lane]", "cividis", ".0f"))
    for key, label, cmap, f in metrics:
        allv = np.concatenate([_grid_values(c, key).ravel() for c in methods.values()])
        lim = (np.nanmin(allv), np.nanmax(allv))
        plots.heatmaps([(f"{meth}: {label}", _grid_values(c, key), cmap, f, lim) for meth, c in methods.items()],
                       scenarios.GRID_INFLOWS, scenarios.GRID_END_SPEEDS,
                       path.with_name(f"{path.stem}_{key}.png"), suptitle=title)


def grid_table(summary):
    meths = list(summary["methods"])
    base = summary["methods"][meths[0]]["average"]
    header = ["grid average"] + meths + ([f"{m} vs {meths[0]} [%]" for m in meths[1:]])
    rows = []
    for k in GRID_TABLE_KEYS:
        if k not in base:
            continue
        vals = [summary["methods"][m]["average"][k] for m in meths]
        rows.append([k] + vals + [relative_change(v, vals[0]) for v in vals[1:]])
    return render(header, rows, title=f"{summary['scenario']}: averages over {len(summary['methods'][meths[0]]['cells'])} cells")


def cmd_scenarios(_args):
    names = scenarios.names()
    cfgs = [scenarios.get(n) for n in names]
    for n in names:
        print(f"{n:14s} {scenarios.describe(n)}")
    print()
    rows = []
    for key in known_keys():
        vals = []
        for c in cfgs:
            obj = c
            for part in key.split("."):
                obj = getattr(obj, part)
            vals.append(obj)
        rows.append([key] + vals)
    print(render(["key"] + list(names), rows, title="parameters and their defaults (set any with --set KEY=VALUE)"))


def cmd_run(args):
    cfg = build_config(args.scenario, args.set, args.controller, args.seed)
    out = args.out or f"out/{cfg.name}" + ("_grid" if args.grid else "")
    if args.grid:
        run_grid(cfg, out, args.threads)
    elif cfg.av.controller != "idm" and not args.no_baseline:
        run_with_baseline(cfg, out, plot=not args.no_plot, threads=args.threads)
    else:
        run_one(cfg, out, plot=not args.no_plot, threads=args.threads)


def cmd_gap_recovery(args):
    from microsim.gap_recovery import figure
    out = Path(args.out)
    summary = figure(out / "gap_recovery.png")
    write_json(out / "gap_recovery.json", {str(c): v for c, v in summary.items()})
    rows = [[f"c = {c:g}", v["max_gap_m"], v["gap_end_m"], v["lag_end_m"]] for c, v in summary.items()]
    print(render(["controller", "max gap [m]", "final gap [m]", "final lag [m]"], rows,
                 title="Follower Stopper after a gap-opening error (paper Figure 3)"))
    print(f"-> {out}/gap_recovery.png")


def main(argv=None):
    ap = _Parser(prog="microsim", description="Batched numba traffic microsimulator")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="simulate a preset scenario")
    r.add_argument("scenario", choices=scenarios.names())
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    r.add_argument("--controller", type=_controller, metavar="{idm,fs,expert,policy:PATH}",
                   help="AV controller (idm = all-human baseline; policy:PATH = a learned policy file)")
    r.add_argument("--seed", type=int)
    r.add_argument("--out", help="output folder (default out/SCENARIO)")
    r.add_argument("--no-plot", action="store_true", help="skip the time-space diagram")
    r.add_argument("--grid", action="store_true", help="all 27 (inflow, end speed) cells as one batch")
    r.add_argument("--no-baseline", action="store_true",
                   help="with a controller, skip the all-human baseline run beside it")
    r.add_argument("--threads", type=int, help="numba threads (default: all cores)")
    r.set_defaults(fn=cmd_run)
    s = sub.add_parser("scenarios", help="list presets and their parameters")
    s.set_defaults(fn=cmd_scenarios)
    g = sub.add_parser("gap-recovery", help="paper Figure 3: the Follower Stopper with and without gap recovery")
    g.add_argument("--out", default="out/gap_recovery")
    g.set_defaults(fn=cmd_gap_recovery)
    args = ap.parse_args(argv)
    jit_cache.prune_old()
    try:
        args.fn(args)
    except ConfigError as e:
        sys.stderr.write(f"microsim: error: {e}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
