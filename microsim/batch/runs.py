"""Runs as a library: a config from a preset and overrides, one scenario with its files, the 27-cell
grid of several methods in shared batches, and their tables and heatmaps (drawn by microsim/output). The command-line tools
(`microsim`, `imitation`) and the study call these; see docs/architecture.md for the output contract."""
import time
from pathlib import Path
from microsim.errors import ConfigError
from microsim import scenarios
from microsim.output import plots
from microsim.output.heatmaps import (COMPARE_HEATMAPS, TRAFFIC_HEATMAPS, compare_heatmap, grid_values, lane_stretches,
                                      marks)
from microsim.batch import tasks
from microsim.overrides import apply_overrides, parse_set_args, to_dict
from microsim.batch.engine import LocalEngine
from microsim.io import write_json
from microsim.metrics import grid_average
from microsim.simulate import simulate
from microsim.output.table import relative_change, render

SUMMARY_KEYS = ("mean_speed", "speed_std", "approach_speed", "accel_abs_mean", "accel_abs_mean_paper", "mpg",
                "mpg_segments", "mpg_paper_code", "outflow_vph_per_lane", "vehicles_final", "vehicles_waiting",
                "lane_changes", "safety_interventions", "collisions")
GRID_TABLE_KEYS = ("mpg", "mpg_segments", "mpg_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
                   "outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed")


def build_config(name, sets=(), controller=None, seed=None):
    """Preset + `--set` overrides + a controller (idm, fs, expert or policy:PATH) + a seed, validated."""
    cfg = scenarios.get(name, parse_set_args(sets))
    extra = {}
    if controller is not None and controller.startswith("policy:"):
        from microsim import policy_file
        path = controller.split(":", 1)[1]
        _, meta = policy_file.load(path)
        extra.update({"av.controller": "policy", "av.policy": path, "obs.history": meta["history"],
                      "obs.every": meta["every_s"]})
    elif controller is not None:
        extra["av.controller"] = controller
    if seed is not None:
        extra["sim.seed"] = seed
    return apply_overrides(cfg, extra)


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
            "" if cfg.is_ring else f", inflow {cfg.inflow.rate:g} veh/h/lane") + (
            f", end speed {cfg.road.end_speed:g} m/s" if not cfg.is_ring and cfg.road.slow_start < cfg.road.length else "")
        plots.timespace(res.trajectories[0], out / "timespace.png", title, marks(cfg), intervals=lane_stretches(cfg))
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
    m = run_one(cfg, out, plot=plot, threads=threads, quiet=True)
    base = run_one(cfg.with_controller("idm"), Path(out) / "baseline", plot=False, threads=threads, quiet=True)
    rows = [[k, base[k], m[k], relative_change(m[k], base[k])] for k in SUMMARY_KEYS if k in m]
    print(render(["metric", "baseline", cfg.av.controller, "change [%]"], rows,
                 title=f"{cfg.name}, evaluation window {cfg.sim.horizon:g} s"))
    print(f"simulated {m['vehicle_updates'] + base['vehicle_updates']:,} vehicle-updates; eval loops "
          f"{m['wall_s'] + base['wall_s']:.2f} s -> {out} (baseline in {Path(out) / 'baseline'})")
    return m, base


def run_grids(methods, threads=None, quiet=False, engine=None):
    """{name: the 27 cells' metrics} for each method's config; methods whose scenarios can share a
    batch (the same observation spec) run as one batch, each scenario with its own policy. The
    batches run as tasks of `engine` (default: this process, on `threads` numba threads)."""
    batches = {}
    for name, cfg in methods.items():
        batches.setdefault((cfg.obs.history, cfg.obs.every), []).append(name)
    groups = list(batches.values())
    grids = [[scenarios.grid(methods[n]) for n in names] for names in groups]
    results = tasks.run(engine or LocalEngine(threads), [[c for g in gs for c in g] for gs in grids],
                        progress=not quiet, spread=True)
    out = {}
    for names, gs, res in zip(groups, grids, results):
        k = 0
        for name, cells in zip(names, gs):
            out[name] = [dict(cell=scenarios.cell_name(c), inflow=c.inflow.rate, end_speed=c.road.end_speed,
                              controller=c.av.controller, seed=c.sim.seed, **m)
                         for c, m in zip(cells, res.metrics[k:k + len(cells)])]
            k += len(cells)
    return {name: out[name] for name in methods}


def check_grid(cfg):
    """The grid varies the inflow and the slow segment's end speed: refuse a road without them."""
    if cfg.is_ring:
        raise ConfigError(f"--grid applies to open roads; scenario {cfg.name!r} is a ring")
    if cfg.road.slow_start >= cfg.road.length:
        raise ConfigError(f"--grid varies road.end_speed, the slow segment's limit; scenario {cfg.name!r} has no "
                          "slow segment (road.segments ends without an 'end' segment)")


def run_grid(cfg, out, threads=None, quiet=False, engine=None):
    """All 27 cells as one batch (and the all-human baseline beside any controller)."""
    check_grid(cfg)
    methods = {}
    if cfg.av.controller != "idm":
        methods["baseline"] = cfg.with_controller("idm")
    methods["baseline" if cfg.av.controller == "idm" else cfg.av.controller] = cfg
    return run_methods_grid(methods, out, threads, quiet, engine)


def run_methods_grid(methods, out, threads=None, quiet=False, engine=None):
    """Each method's config over the 27 cells; writes cells/, grid.json, heatmaps and, with several
    methods, side-by-side comparisons. The first method is the reference."""
    out = Path(out)
    t0 = time.perf_counter()
    results = run_grids(methods, threads, quiet, engine)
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
        plots.heatmaps([(h.label, grid_values(cells, h.key), h.cmap, h.fmt, None) for h in TRAFFIC_HEATMAPS],
                       scenarios.GRID_INFLOWS, scenarios.GRID_END_SPEEDS, out / f"heatmap_{meth}.png",
                       suptitle=f"{first.name}: {meth}")
    if len(results) > 1:
        for h in COMPARE_HEATMAPS:
            compare_heatmap({m: grid_values(c, h.key) for m, c in results.items()}, h,
                            out / f"heatmap_compare_{h.key}.png", first.name)
    if not quiet:
        print(grid_table(summary))
        n_cells = len(next(iter(results.values())))
        print(f"grid of {n_cells} cells x {len(results)} method(s) in {summary['wall_s_total']:.1f} s -> {out}")
    return summary


def grid_table(summary):
    """The grid averages of every method, with each one's change against the first, as a table."""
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
