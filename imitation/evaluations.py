"""The study's evaluations, from `imitation.plan`: each part (`Grid`, `Ablation`, `Robustness`)
gives its scenario batches (`batches()`, recording trajectories if `record`) and the table it
makes of their results (`table(results)`); the diagnostics' cases; and the measures taken beyond
the simulator's metrics. Where and when they run is `imitation.study`."""
import numpy as np

from imitation import report
from imitation.evaluate import policy_config
from imitation.plan import (ABLATION, DIAGNOSED, DIAGNOSTICS, KEYS, METHODS, REFERENCES, ROBUST_METHODS, STUDY_CELL,
                            SWEEPS, VARIANTS, diagnostic_overrides, sweep_cells)
from microsim import scenarios
from microsim.metrics import grid_average
from microsim.overrides import apply_overrides


def method_configs(base, method, policies=None):
    """[(label, config)] of a method on `base`; an imitated method gives one per policy file of
    `policies` {variant: [path per seed]}, in its variant's scenario."""
    if method in REFERENCES:
        return [(method, base.with_controller(REFERENCES[method]))]
    cfg = apply_overrides(base, VARIANTS[method])
    return [(f"{method}_s{s}", policy_config(cfg, p)) for s, p in enumerate(policies[method])]


def over_seeds(rows, std_suffix):
    """Each metric of KEYS averaged over the seeds' rows, then its spread (std) as key + std_suffix."""
    return {**{k: float(np.mean([r[k] for r in rows])) for k in KEYS},
            **{k + std_suffix: float(np.std([r[k] for r in rows])) for k in KEYS}}


def method_averages(grid):
    """{method: grid averages over seeds, their seed std, the seeds} from the grid part's table."""
    out = {}
    for m in METHODS:
        avgs = [r["average"] for r in grid[m]]
        out[m] = {**over_seeds(avgs, "_seed_std"), "seeds": len(avgs)}
    return out


class Grid:
    """Every method over the 27 cells (paper Figure 4); the cells of all seeds of a method run as one batch."""
    record = False

    def __init__(self, base, policies):
        self.labelled = {method: method_configs(base, method, policies) for method in METHODS}
        self.grids = {method: [scenarios.grid(cfg) for _, cfg in self.labelled[method]] for method in METHODS}

    def batches(self):
        return [[c for g in self.grids[method] for c in g] for method in METHODS]

    def table(self, results):
        res = {}
        for method, result in zip(METHODS, results):
            per_seed, gs, metrics = [], self.grids[method], result.metrics
            for k, (label, _) in enumerate(self.labelled[method]):
                cells = metrics[k * len(gs[k]):(k + 1) * len(gs[k])]
                for c, m in zip(gs[k], cells):
                    m.update(inflow=c.inflow.rate, end_speed=c.road.end_speed)
                per_seed.append({"label": label, "cells": cells, "average": grid_average(cells)})
            res[method] = per_seed
        return res


class Ablation:
    """Paper Figure 5: each case (an imitated method's first seed) once at the study cell, recorded:
    its metrics, its AV gaps and its time-space diagram, drawn into `folder`."""
    record = True

    def __init__(self, base, policies, folder):
        cell = apply_overrides(base, STUDY_CELL.overrides())
        self.labelled = [method_configs(cell, method, policies)[0] for method in ABLATION]
        self.folder = folder

    def batches(self):
        return [[cfg] for _, cfg in self.labelled]

    def table(self, results):
        out = {}
        for (method, title), (label, cfg), res in zip(ABLATION.items(), self.labelled, results):
            tr = res.trajectories[0]
            report.timespace(tr, cfg, self.folder / f"timespace_{method}.png", f"{title} ({label}): {STUDY_CELL.label}")
            out[method] = {"title": title, "label": label, **{k: res.metrics[0].get(k) for k in KEYS},
                           **av_gap_stats(tr, cfg)}
        return out


class Robustness:
    """Paper Figure 6: each sweep's cells for each robust method, all seeds of a method in one
    batch ([seed 0's cells, seed 1's cells, ...]); the table has the mean and std over seeds."""
    record = False

    def __init__(self, base, policies):
        self.cells = {name: [(x, u, apply_overrides(base, ov)) for x, u, ov in sweep_cells(name)] for name in SWEEPS}
        self.cases = [(name, method) for name in SWEEPS for method in ROBUST_METHODS]
        self.policies = policies

    def batches(self):
        out = []
        for name, method in self.cases:
            per_cell = [[cfg for _, cfg in method_configs(c, method, self.policies)] for _, _, c in self.cells[name]]
            out.append([cell[s] for s in range(len(per_cell[0])) for cell in per_cell])
        return out

    def table(self, results):
        metrics = {case: res.metrics for case, res in zip(self.cases, results)}
        out = {}
        for name, cells in self.cells.items():
            table = {}
            for method in ROBUST_METHODS:
                ms, n = metrics[name, method], len(cells)
                seeds = [[{k: m.get(k) for k in KEYS} for m in ms[s * n:(s + 1) * n]] for s in range(len(ms) // n)]
                table[method] = [{"x": x, "end_speed": u, **over_seeds([s[i] for s in seeds], "_std")}
                                 for i, (x, u, _) in enumerate(cells)]
            out[name] = table
        return out


def diagnostic_pairs(base):
    """Each diagnostic's cases, one per diagnosed method over the grid with its one change:
    [[(name, grid configs)] per diagnostic]; a pair's methods share their warm-ups."""
    return [[(f"{method}_{name}", scenarios.grid(apply_overrides(method_configs(base, method)[0][1],
                                                                 diagnostic_overrides(name, base.sim.horizon))))
             for method in DIAGNOSED] for name in DIAGNOSTICS]


def av_gap_stats(traj, cfg):
    """Gaps [m] of AVs to their leaders inside the control range, over all recorded frames."""
    gaps = []
    c0, c1 = cfg.control_range()
    for f in range(len(traj.t)):
        occ = traj.lane[f] >= 0
        for lane in range(traj.lanes):
            idx = np.nonzero(occ & (traj.lane[f] == lane))[0]
            if len(idx) < 2:
                continue
            order = idx[np.argsort(-traj.x[f, idx])]
            xs = traj.x[f, order]
            g = xs[:-1] - xs[1:] - cfg.vehicle.length
            followers = order[1:]
            sel = traj.av[f, followers] & (xs[1:] >= c0) & (xs[1:] < c1)
            gaps.append(g[sel])
    g = np.concatenate(gaps) if gaps else np.zeros(0)
    if not len(g):
        return {"av_gap_mean_m": None}
    return {"av_gap_mean_m": float(g.mean()), "av_gap_p90_m": float(np.percentile(g, 90)),
            "av_gap_max_m": float(g.max()), "av_gap_share_over_50m": float((g > 50.0).mean())}
