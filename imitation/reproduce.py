"""One command for the whole study: every figure and table of the paper, and REPRODUCTION.md.

Parts, each kept on disk and skipped when done, so a killed run continues where it stopped
(DAgger runs resume from their own checkpoints):

    train/       DAgger for imitated_history, imitated_current, imitated_no_gap_recovery x seeds
    grid/        27-cell metrics of baseline, expert and every trained policy      (paper Figure 4)
    ablation/    time-space diagrams and AV gap statistics at 2100 veh/h/lane, 5 m/s (Figure 5)
    robustness/  penetration x end speed, humans' a, lane-change frequency         (Figure 6)
    figures/     Figures 1, 3, 4 and 6 as PNG
    summary.json, REPRODUCTION.md
"""
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from imitation import config as tconfig
from imitation.evaluate import policy_config
from microsim import plots, scenarios
from microsim.runs import grid_values as _grid_values, marks  # moves to microsim.runs on merge
from microsim.io import write_json
from microsim.metrics import grid_average
from microsim.simulate import simulate
from microsim.table import relative_change, render

VARIANTS = {  # name: (history N, gap-recovery c)
    "imitated_history": (5, 0.001),
    "imitated_current": (0, 0.001),
    "imitated_no_gap_recovery": (5, 0.0),
}
METHODS = ("baseline", "expert") + tuple(VARIANTS)
KEYS = ("mpg", "mpg_paper_code", "mpg_segments", "mpg_segments_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
        "outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed")
EVAL_HORIZON = 1200.0  # [s] the authors' evaluation scripts: 3000 steps after the warm-up (DAgger rollouts: 600 s)
# the paper's metric definitions, which its numbers are compared against (docs/model.md section 7)
PAPER_DEFINITION = {"mpg": ("mpg_segments", "mpg_segments_paper_code"), "accel_abs_mean": ("accel_abs_mean_paper",)}
PENETRATIONS = (0.025, 0.05, 0.075, 0.1)
HUMAN_A = (0.9, 1.1, 1.3, 1.5, 1.7)             # IDM a of the humans [m/s^2]; the paper's is 1.3
LC_FREQUENCY = (0.25, 0.5, 1.0, 2.0, 4.0)       # lane reconsiderations per second; ours is 1.0
ROBUST_METHODS = ("baseline", "expert", "imitated_current", "imitated_history")

PAPER = {  # docs/model.md section 7, grid averages
    ("baseline", "mpg"): 29.6, ("expert", "mpg"): 34.5, ("imitated_history", "mpg"): 34.4,
    ("baseline", "accel_abs_mean"): 0.604, ("expert", "accel_abs_mean"): 0.242,
    ("imitated_history", "accel_abs_mean"): 0.240, ("imitated_current", "accel_abs_mean"): 0.278,
}


@dataclass(frozen=True)
class Plan:
    """How much of the study to run; `quick()` is a tiny version of every step."""
    seeds: int = 5
    workers: int = 2                 # processes training DAgger groups side by side
    train_threads: int = 1           # numba threads of each worker's rollouts (torch always runs on 1)
    threads: int = 2                 # numba threads for the evaluations
    train_overrides: tuple = ()      # (key, value) pairs applied to every TrainConfig
    eval_overrides: tuple = (("sim.horizon", EVAL_HORIZON),)  # applied to every evaluation scenario

    @classmethod
    def quick(cls):
        short = (("scenario.sim.warmup", 300.0), ("scenario.sim.horizon", 60.0))
        return cls(seeds=2, train_overrides=short + (
            ("dagger.initial_rollouts", 2), ("dagger.epochs", 2), ("dagger.rollouts_per_epoch", 2),
            ("dagger.steps_per_epoch", 50)), eval_overrides=(("sim.warmup", 300.0), ("sim.horizon", 120.0)))


def _scenario(plan):
    return scenarios.get("i210", dict(plan.eval_overrides))


def train_config(plan, variant, seed):
    return tconfig.build(_overrides(variant, seed, plan))


def _train_worker(groups):
    """One worker's training groups, one after the other: [(group folder, [(overrides, run folder)])]."""
    from imitation.dagger import CHECKPOINT, train_group
    for group_out, runs in groups:
        cfgs = [tconfig.build(dict(over)) for over, _ in runs]
        train_group(cfgs, [out for _, out in runs], group_out, resume=(Path(group_out) / CHECKPOINT).exists(),
                    progress=False)
    return [g for g, _ in groups]


def training_plan(runs, workers):
    """Split the runs [(variant, seed)] into `workers` contiguous shares of near-equal size, in order
    of observation width, and each share into groups of one width (a group trains and rolls out as
    one model and one simulator batch). Returns [[(name, [(variant, seed)])] per worker]."""
    width = lambda r: VARIANTS[r[0]][0]
    runs = sorted(runs, key=lambda r: (width(r), list(VARIANTS).index(r[0]), r[1]))
    shares, start = [], 0
    for w in range(workers):
        n = len(runs) // workers + (w < len(runs) % workers)
        shares.append(runs[start:start + n])
        start += n
    plan = []
    for share in shares:
        groups = {}
        for r in share:
            groups.setdefault(width(r), []).append(r)
        plan.append([("_".join(f"{v}_s{s}" for v, s in g) if len(g) == 1 else
                      f"group_h{h}_" + "_".join(f"{v.split('_', 1)[1]}{s}" for v, s in g), g)
                     for h, g in groups.items()])
    return [p for p in plan if p]


def _is_trained(out, cfg):
    p = Path(out) / "progress.json"
    return p.exists() and json.loads(p.read_text())["epoch"] >= cfg.dagger.epochs and (Path(out) / "policy.npz").exists()


class Study:
    def __init__(self, out, plan, progress=True):
        self.out, self.plan, self.progress = Path(out), plan, progress
        self.base = _scenario(plan)
        path = self.out / "timings.json"
        # wall seconds each part took when it actually ran, accumulated over resumed invocations
        self.timings = json.loads(path.read_text()) if path.exists() else {}

    # ---- bookkeeping -------------------------------------------------------------------------

    def _timed(self, name, fn, done_before):
        """Run a part; its time counts only if it was not already done on disk."""
        t0 = time.perf_counter()
        r = fn()
        if not done_before:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            self.timings["total"] = sum(v for k, v in self.timings.items() if k != "total")
            write_json(self.out / "timings.json", self.timings)
        return r

    def run_dir(self, variant, seed):
        return self.out / "train" / f"{variant}_s{seed}"

    def policies(self, variant):
        return [self.run_dir(variant, s) / "policy.npz" for s in range(self.plan.seeds)]

    # ---- 1. training ---------------------------------------------------------------------------

    def train_all(self, bar):
        """Every DAgger run, as groups of one observation width (imitation.dagger.Trainer) on
        `plan.workers` processes of one core each; a group's runs share its model and its batches."""
        runs = [(v, sd) for v in VARIANTS for sd in range(self.plan.seeds)]
        jobs = []
        for share in training_plan(runs, self.plan.workers):
            groups = [(str(self.out / "train" / "groups" / name),
                       [(tuple(_overrides(v, sd, self.plan).items()), str(self.run_dir(v, sd))) for v, sd in g])
                      for name, g in share
                      if not all(_is_trained(self.run_dir(v, sd), train_config(self.plan, v, sd)) for v, sd in g)]
            if groups:
                jobs.append(groups)
        total = len(runs) * train_config(self.plan, "imitated_history", 0).dagger.epochs
        if jobs:
            # the first warm-ups happen here once, so the workers only read the cache
            from microsim.simulate import warm_states
            warm_states(scenarios.grid(train_config(self.plan, "imitated_history", 0).scenario),
                        threads=self.plan.threads, progress=self.progress)
            import multiprocessing as mp
            with ProcessPoolExecutor(max_workers=self.plan.workers, mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(_train_worker, groups) for groups in jobs]
                while not all(f.done() for f in futs):
                    time.sleep(1.0)
                    self._train_progress(bar, total)
                for f in futs:
                    f.result()  # re-raise a worker's error
        self._train_progress(bar, total)

    def _train_progress(self, bar, total):
        done = 0
        for variant in VARIANTS:
            for seed in range(self.plan.seeds):
                p = self.run_dir(variant, seed) / "progress.json"
                if p.exists():
                    try:
                        done += json.loads(p.read_text())["epoch"]
                    except (OSError, ValueError):
                        pass
        if bar is not None:
            bar.n = bar.initial + min(done, total)
            bar.set_postfix_str(f"DAgger epochs {done}/{total}")
            bar.refresh()

    # ---- 2. grid ------------------------------------------------------------------------------

    def method_configs(self, base, method):
        """[(label, config)] for a method; imitated methods give one per seed."""
        if method == "baseline":
            return [("baseline", replace(base, av=replace(base.av, controller="idm")))]
        if method == "expert":
            return [("expert", replace(base, av=replace(base.av, controller="expert")))]
        c = VARIANTS[method][1]
        cfg = replace(base, av=replace(base.av, fs=replace(base.av.fs, c=c)))
        return [(f"{method}_s{s}", policy_config(cfg, p)) for s, p in enumerate(self.policies(method))]

    def grid(self):
        """Every method over the 27 cells; the cells of all seeds of a method run as one batch."""
        res = {}
        for method in METHODS:
            labelled = self.method_configs(self.base, method)
            grids = [scenarios.grid(cfg) for _, cfg in labelled]
            metrics = simulate([c for g in grids for c in g], threads=self.plan.threads).metrics
            per_seed = []
            for k, (label, _) in enumerate(labelled):
                cells = metrics[k * len(grids[k]):(k + 1) * len(grids[k])]
                for c, m in zip(grids[k], cells):
                    m.update(inflow=c.inflow.rate, end_speed=c.road.end_speed)
                per_seed.append({"label": label, "cells": cells, "average": grid_average(cells)})
            res[method] = per_seed
        return res

    # ---- 3. ablation ---------------------------------------------------------------------------

    def ablation(self):
        cell = replace(self.base, inflow=replace(self.base.inflow, rate=2100.0),
                       road=replace(self.base.road, end_speed=5.0))
        out = {}
        cases = (("without gap recovery", "imitated_no_gap_recovery"), ("without history", "imitated_current"),
                 ("final approach", "imitated_history"), ("expert", "expert"), ("baseline", "baseline"))
        for title, method in cases:
            label, cfg = self.method_configs(cell, method)[0]
            res = simulate(cfg, record=True, threads=self.plan.threads)
            tr = res.trajectories[0]
            plots.timespace(tr, self.out / "ablation" / f"timespace_{method}.png",
                            f"{title} ({label}): 2100 veh/h/lane, 5 m/s", marks(cfg))
            out[method] = {"title": title, "label": label, **{k: res.metrics[0].get(k) for k in KEYS},
                           **av_gap_stats(tr, cfg)}
        return out

    # ---- 4. robustness -------------------------------------------------------------------------

    def robustness(self):
        q = replace(self.base, inflow=replace(self.base.inflow, rate=2100.0))
        sweeps = {
            "penetration": [(p, u, replace(q, road=replace(q.road, end_speed=u), av=replace(q.av, penetration=p)))
                            for p in PENETRATIONS for u in scenarios.GRID_END_SPEEDS],
            "human_a": [(a, 5.0, replace(q, road=replace(q.road, end_speed=5.0), idm=replace(q.idm, a=a)))
                        for a in HUMAN_A],
            "lane_change_frequency": [(f, 5.0, replace(q, road=replace(q.road, end_speed=5.0),
                                                       lane_change=replace(q.lane_change, frequency=f)))
                                      for f in LC_FREQUENCY],
        }
        out = {}
        for name, cells in sweeps.items():
            table = {}
            for method in ROBUST_METHODS:
                # all seeds of a method in one batch: [seed 0's cells, seed 1's cells, ...]
                n_seeds = len(self.method_configs(q, method))
                cfgs = [self.method_configs(c, method)[s_idx][1] for s_idx in range(n_seeds) for _, _, c in cells]
                ms = simulate(cfgs, threads=self.plan.threads).metrics
                seeds = [[{k: m.get(k) for k in KEYS} for m in ms[s_idx * len(cells):(s_idx + 1) * len(cells)]]
                         for s_idx in range(n_seeds)]
                table[method] = [{"x": x, "end_speed": u,
                                  **{k: float(np.mean([s[i][k] for s in seeds])) for k in KEYS},
                                  **{k + "_std": float(np.std([s[i][k] for s in seeds])) for k in KEYS}}
                                 for i, (x, u, _) in enumerate(cells)]
            out[name] = table
        return out

    # ---- 5. diagnostics: what drives the differences from the paper -------------------------

    def diagnostics(self):
        """Baseline and expert over the grid with one thing changed: no lane changes; no human noise;
        SUMO's native limit semantics (`desired`) instead of the paper's hard cap; the approach rule
        on; the 600 s window of the DAgger rollouts instead of the evaluations' 1200 s."""
        out = {}
        short = min(600.0, self.base.sim.horizon / 2)
        for name, change in (("no_lane_changes", lambda c: replace(c, lane_change=replace(c.lane_change, enabled=False))),
                             ("no_noise", lambda c: replace(c, idm=replace(c.idm, noise=0.0))),
                             ("desired", lambda c: replace(c, road=replace(c.road, limit_model="desired"))),
                             ("approach", lambda c: replace(c, road=replace(c.road, approach=True))),
                             ("window_600", lambda c: replace(c, sim=replace(c.sim, horizon=short)))):
            for method in ("baseline", "expert"):
                cfg = change(self.method_configs(self.base, method)[0][1])
                out[f"{method}_{name}"] = grid_average(simulate(scenarios.grid(cfg), threads=self.plan.threads).metrics)
        return out

    # ---- 6. figures, summary, report ---------------------------------------------------------

    def figures(self, grid, robust):
        from microsim.gap_recovery import figure
        fig = self.out / "figures"
        figure(fig / "fig3_gap_recovery.png")
        for method in ("baseline", "expert"):
            src = self.out / "ablation" / f"timespace_{method}.png"
            if src.exists():
                (fig / f"fig1_timespace_{method}.png").write_bytes(src.read_bytes())
        for key, label, cmap, f in (("mpg", "mpg", "RdYlGn", ".1f"),
                                    ("mpg_segments", "mpg (paper's def.)", "RdYlGn", ".1f"),
                                    ("accel_abs_mean", "|accel| [m/s^2]", "RdYlGn_r", ".2f"),
                                    ("accel_abs_mean_paper", "|accel| (paper's def.) [m/s^2]", "RdYlGn_r", ".2f"),
                                    ("outflow_vph_per_lane", "outflow [veh/h/lane]", "cividis", ".0f")):
            vals = {m: np.mean([_grid_values(s["cells"], key) for s in grid[m]], axis=0) for m in METHODS}
            allv = np.concatenate([v.ravel() for v in vals.values()])
            plots.heatmaps([(f"{m}: {label}", v, cmap, f, (np.nanmin(allv), np.nanmax(allv))) for m, v in vals.items()],
                           scenarios.GRID_INFLOWS, scenarios.GRID_END_SPEEDS, fig / f"fig4_{key}.png",
                           suptitle="grid of boundary conditions; imitated methods averaged over seeds")
        robustness_figures(robust, fig)

    def summary(self, grid, ablation, robust, diagnostics):
        s = {"methods": {}, "ablation": ablation, "robustness": robust, "diagnostics": diagnostics,
             "timings_s": self.timings,
             "plan": {"seeds": self.plan.seeds, "train_overrides": dict(self.plan.train_overrides),
                      "eval_overrides": dict(self.plan.eval_overrides)}}
        for m in METHODS:
            avgs = [r["average"] for r in grid[m]]
            s["methods"][m] = {k: float(np.mean([a[k] for a in avgs])) for k in KEYS}
            s["methods"][m].update({k + "_seed_std": float(np.std([a[k] for a in avgs])) for k in KEYS})
            s["methods"][m]["seeds"] = len(avgs)
        logs = []
        for v in VARIANTS:
            for seed in range(self.plan.seeds):
                p = self.run_dir(v, seed) / "train_log.json"
                if p.exists():
                    lg = json.loads(p.read_text())
                    logs.append({"run": f"{v}_s{seed}", "rollout_s": lg["rollout_s"], "train_s": lg["train_s"],
                                 "pairs": lg["log"][-1]["pairs"], "steps": lg["log"][-1]["steps"]})
        s["training"] = logs
        write_json(self.out / "summary.json", s)
        return s

    def run(self):
        bar = None
        epochs = train_config(self.plan, "imitated_history", 0).dagger.epochs
        total = len(VARIANTS) * self.plan.seeds * epochs + 5
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=total, desc="reproduce", unit="step", dynamic_ncols=True)
        trained = all(_is_trained(self.run_dir(v, sd), train_config(self.plan, v, sd))
                      for v in VARIANTS for sd in range(self.plan.seeds))
        self._timed("train", lambda: self.train_all(bar), trained)
        steps = (("grid", self.grid), ("ablation", self.ablation), ("robustness", self.robustness),
                 ("diagnostics", self.diagnostics))
        res = {}
        for name, fn in steps:
            if bar is not None:
                bar.set_postfix_str(name)
            path = self.out / name / f"{name}.json"
            res[name] = self._timed(name, lambda: _kept(path, fn), path.exists())
            if bar is not None:
                bar.update(1)
        self._timed("figures", lambda: self.figures(res["grid"], res["robustness"]), "figures" in self.timings)
        summary = self.summary(res["grid"], res["ablation"], res["robustness"], res["diagnostics"])
        (self.out / "REPRODUCTION.md").write_text(report(summary, self.plan))
        if bar is not None:
            bar.update(1)
            bar.close()
        return summary


def _kept(path, compute):
    """A part's result from disk if a run already wrote it, else computed and written atomically."""
    if path.exists():
        return json.loads(path.read_text())
    out = compute()
    write_json(path, out)
    return out


def _overrides(variant, seed, plan):
    history, c = VARIANTS[variant]
    ov = {"seed": seed, "threads": plan.train_threads, "scenario.obs.history": history, "scenario.av.fs.c": c}
    ov.update(dict(plan.train_overrides))
    return ov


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


def robustness_figures(robust, fig):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from microsim.io import save_figure
    pen = robust["penetration"]
    base = {(r["x"], r["end_speed"]): r["mpg"] for r in pen["baseline"]}
    panels = []
    for m in ROBUST_METHODS[1:]:
        vals = np.array([[relative_change(next(r["mpg"] for r in pen[m] if r["x"] == p and r["end_speed"] == u),
                                          base[(p, u)]) for p in PENETRATIONS] for u in scenarios.GRID_END_SPEEDS])
        panels.append((m, vals))
    fig_, axes = plt.subplots(1, len(panels), figsize=(4.3 * len(panels), 3.2), squeeze=False)
    lim = max(abs(np.nanmin([p[1] for p in panels])), abs(np.nanmax([p[1] for p in panels])), 1.0)
    for ax, (m, vals) in zip(axes[0], panels):
        im = ax.imshow(vals, origin="lower", aspect="auto", cmap="RdYlGn", vmin=-lim, vmax=lim)
        ax.set_xticks(range(len(PENETRATIONS)), [f"{100 * p:g}%" for p in PENETRATIONS])
        ax.set_yticks(range(3), [f"{u:g}" for u in scenarios.GRID_END_SPEEDS])
        ax.set_xlabel("penetration")
        ax.set_ylabel("end speed [m/s]")
        ax.set_title(f"{m}: mpg vs baseline [%]", fontsize=9)
        ax.add_patch(Rectangle((PENETRATIONS.index(0.05) - 0.5, -0.5), 1, 3, fill=False, lw=2, ec="k"))
        for r in range(vals.shape[0]):
            for c in range(vals.shape[1]):
                ax.text(c, r, f"{vals[r, c]:.1f}", ha="center", va="center", fontsize=7)
        fig_.colorbar(im, ax=ax, fraction=0.046)
    fig_.suptitle("robustness to penetration at 2100 veh/h/lane (box: training regime)")
    fig_.tight_layout()
    save_figure(fig_, fig / "fig6_penetration.png")
    plt.close(fig_)
    for name, xs, label, default in (("human_a", HUMAN_A, "humans' IDM a [m/s^2]", 1.3),
                                     ("lane_change_frequency", LC_FREQUENCY, "lane-change frequency [1/s]", 1.0)):
        tab = robust[name]
        vals = np.array([[relative_change(r["mpg"], b["mpg"]) for r, b in zip(tab[m], tab["baseline"])]
                         for m in ROBUST_METHODS[1:]])
        f2, ax = plt.subplots(figsize=(6, 2.6))
        lim = max(np.nanmax(np.abs(vals)), 1.0)
        im = ax.imshow(vals, aspect="auto", cmap="RdYlGn", vmin=-lim, vmax=lim)
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
        ax.set_yticks(range(len(ROBUST_METHODS) - 1), ROBUST_METHODS[1:])
        ax.set_xlabel(label)
        ax.add_patch(Rectangle((xs.index(default) - 0.5, -0.5), 1, len(ROBUST_METHODS) - 1, fill=False, lw=2, ec="k"))
        for r in range(vals.shape[0]):
            for c in range(vals.shape[1]):
                ax.text(c, r, f"{vals[r, c]:.1f}", ha="center", va="center", fontsize=7)
        ax.set_title(f"mpg vs baseline [%] at 2100 veh/h/lane, 5 m/s (box: training regime)", fontsize=9)
        f2.colorbar(im, ax=ax, fraction=0.046)
        f2.tight_layout()
        save_figure(f2, fig / f"fig6_{name}.png")
        plt.close(f2)


def _holds(ours, paper, tol):
    return abs(ours - paper) <= tol * abs(paper)


def _pm(r, k, digits):
    return f"{r[k]:.{digits}f} ± {r[k + '_seed_std']:.{digits}f}"


def report(s, plan):
    """REPRODUCTION.md: the paper's numbers against ours, by the paper's metric definitions and by ours."""
    M = s["methods"]
    lines = ["# Reproduction of \"Learning energy-efficient driving behaviors by imitating experts\"", "",
             f"Generated by `imitation reproduce` with {plan.seeds} seed(s) per imitated method"
             + (" (QUICK: a tiny smoke-test version; numbers are not meaningful)" if plan.train_overrides else "")
             + f". Wall time {s['timings_s'].get('total', float('nan')):.0f} s. Evaluations run "
             f"{dict(plan.eval_overrides).get('sim.horizon', EVAL_HORIZON):g} s after the warm-up (the authors' "
             "evaluation scripts: 3000 steps); DAgger rollouts 600 s. The slow segment acts as in the paper's system "
             "(`road.limit_model=cap`: IDM keeps v0 = 30 m/s, the limit caps the acceleration after the noise; "
             "docs/model.md section 4). Energy set-ups: `rav4` (RAV4 2019 v2 for every vehicle) and `paper-code` "
             "(midsize sedan v1 humans, RAV4 v1 AVs, factor 1.119, as the authors' code). Grid averages over the 27 "
             "(inflow, end speed) cells; ± is the spread (std) over seeds.", "",
             "## Grid averages (paper Figure 4)", "",
             "The paper's definitions (docs/model.md section 7): mpg is the mean of per-vehicle 50 m segment values "
             "below 100 from the second half of the window; |accel| is the per-step mean over vehicles of the raw "
             "command (before noise and failsafes), averaged over steps. Ours: mpg is the fleet's miles over its "
             "gallons; |accel| is the commanded, noise-free acceleration after limits, bounds and the safety bound, "
             "pooled over vehicle-steps.", ""]
    header = ["method", "mpg, paper's def. (rav4 / paper-code)", "mpg, ours (rav4 / paper-code)",
              "abs accel, paper's def. [m/s^2]", "abs accel, ours", "outflow [veh/h/lane]"]
    rows = [[m, f"{_pm(M[m], 'mpg_segments', 2)} / {_pm(M[m], 'mpg_segments_paper_code', 2)}",
             f"{_pm(M[m], 'mpg', 2)} / {_pm(M[m], 'mpg_paper_code', 2)}", _pm(M[m], "accel_abs_mean_paper", 3),
             _pm(M[m], "accel_abs_mean", 3), _pm(M[m], "outflow_vph_per_lane", 0)] for m in METHODS]
    lines += _md_table(header, rows)
    lines += ["", "How far apart the two definitions are (grid averages, the paper's against ours): "
              + "; ".join(f"{m}: mpg {relative_change(M[m]['mpg_segments'], M[m]['mpg']):+.1f} % (rav4), "
                          f"|accel| {relative_change(M[m]['accel_abs_mean_paper'], M[m]['accel_abs_mean']):+.1f} %"
                          for m in METHODS) + ". "
              "The claims below compare the paper's numbers with ours under the paper's definitions, since those are "
              "the numbers its code produced. The network ratio stays our own headline for new studies: it is the fleet's "
              "fuel economy (total miles over total gallons), where a mean of per-segment ratios weighs a coasting "
              "segment like a braking one and depends on the arbitrary 50 m length and the 100 mpg cut-off.",
              "", "## Claim by claim", ""]
    lines += _md_table(["claim", "paper", "ours, paper's definition", "ours, our definition", "verdict"], claims(s))
    ab = s["ablation"]
    lines += ["", "## Ablation at 2100 veh/h/lane, 5 m/s (paper Figure 5)", ""]
    lines += _md_table(["case", "mpg (paper's def.)", "mpg (ours)", "abs accel (paper's def.)", "speed std",
                        "mean AV gap [m]", "p90 AV gap [m]", "AV gaps > 50 m"],
                       [[v["title"], _f(v.get("mpg_segments"), "", 2), f"{v['mpg']:.2f}",
                         _f(v.get("accel_abs_mean_paper"), "", 3), f"{v['speed_std']:.2f}",
                         _f(v.get("av_gap_mean_m")), _f(v.get("av_gap_p90_m")),
                         _f(100 * v["av_gap_share_over_50m"], "%") if v.get("av_gap_share_over_50m") is not None else "-"]
                        for v in ab.values()])
    lines += ["", "## Diagnostics: one thing changed at a time (grid averages)", ""]
    lines += _md_table(["variant", "baseline mpg (paper's def.)", "expert mpg (paper's def.)", "expert mpg gain",
                        "baseline abs accel", "expert abs accel", "expert abs accel change", "baseline outflow",
                        "expert outflow change"], diagnostic_rows(s))
    lines += ["", "## Why our numbers differ where they do", "", why(s), "",
              "## Figures", "", "`figures/fig1_timespace_*.png` (Figure 1), `figures/fig3_gap_recovery.png` (Figure 3), "
              "`figures/fig4_*.png` (Figure 4), `ablation/timespace_*.png` (Figure 5), `figures/fig6_*.png` (Figure 6).", ""]
    return "\n".join(lines)


def claims(s):
    """[claim, paper, ours (paper's definition), ours (our definition), verdict] rows."""
    M, b = s["methods"], s["methods"]["baseline"]
    rows = []
    for (m, k), paper in PAPER.items():
        theirs = [M[m][d] for d in PAPER_DEFINITION[k]]
        ok = any(_holds(v, paper, 0.10) for v in theirs)
        ours = M[m][k] if k != "mpg" else f"{M[m]['mpg']:.3f} / {M[m]['mpg_paper_code']:.3f}"
        rows.append([f"{m} {k}", f"{paper:g}", " / ".join(f"{v:.3f}" for v in theirs),
                     ours if isinstance(ours, str) else f"{ours:.3f}", "holds (within 10 %)" if ok else "differs"])
    for m, paper_gain in (("expert", 16.6), ("imitated_history", 16.2)):
        g = relative_change(M[m]["mpg_segments"], b["mpg_segments"])
        g_pc = relative_change(M[m]["mpg_segments_paper_code"], b["mpg_segments_paper_code"])
        g_ours = relative_change(M[m]["mpg"], b["mpg"])
        ok = any(v > 0 and 0.5 < v / paper_gain < 2 for v in (g, g_pc))
        rows.append([f"{m} mpg gain vs baseline [%]", f"{paper_gain:+.1f}", f"{g:+.1f} / {g_pc:+.1f}", f"{g_ours:+.1f}",
                     "holds (same sign, within a factor 2)" if ok else "differs"])
    for m, paper_drop in (("expert", -59.9), ("imitated_history", -60.3), ("imitated_current", -54.0)):
        d = relative_change(M[m]["accel_abs_mean_paper"], b["accel_abs_mean_paper"])
        rows.append([f"{m} abs accel vs baseline [%]", f"{paper_drop:+.1f}", f"{d:+.1f}",
                     f"{relative_change(M[m]['accel_abs_mean'], b['accel_abs_mean']):+.1f}",
                     "holds (within 10 points)" if abs(d - paper_drop) <= 10.0 else "differs"])
    for m in ("expert", "imitated_history"):
        d = relative_change(M[m]["outflow_vph_per_lane"], b["outflow_vph_per_lane"])
        rows.append([f"{m} throughput vs baseline [%]", "about -2", f"{d:+.1f}", "same",
                     "holds (a small loss, under 5 %)" if -5.0 <= d <= 0.5 else "differs"])
    hist, cur = M["imitated_history"], M["imitated_current"]
    k = "accel_abs_mean_paper"
    spread = max(hist[k + "_seed_std"], cur[k + "_seed_std"])
    margin = cur[k] - hist[k]
    rows.append(["history beats current step only (abs accel)", "0.240 < 0.278",
                 f"{_pm(hist, k, 3)} vs {_pm(cur, k, 3)}",
                 f"{hist['accel_abs_mean']:.3f} vs {cur['accel_abs_mean']:.3f}",
                 "holds" if margin > spread else
                 ("differs: no difference beyond the seed spread" if margin > -spread else "differs: reversed")])
    ab = s["ablation"]
    ng, fa = ab.get("imitated_no_gap_recovery", {}), ab.get("imitated_history", {})
    if ng.get("av_gap_mean_m") is not None and fa.get("av_gap_mean_m") is not None:
        rows.append(["no gap recovery forms large gaps (mean AV gap [m], share > 50 m)", "qualitative (Figure 5a)",
                     f"{ng['av_gap_mean_m']:.1f} ({100 * ng['av_gap_share_over_50m']:.1f} %) vs "
                     f"{fa['av_gap_mean_m']:.1f} ({100 * fa['av_gap_share_over_50m']:.1f} %)", "same",
                     "holds" if (ng["av_gap_mean_m"] > 1.5 * fa["av_gap_mean_m"]
                                 or ng["av_gap_share_over_50m"] > fa["av_gap_share_over_50m"] + 0.05)
                     else "differs: no large gaps form without gap recovery"])
    rob = s["robustness"]
    for name, label in (("penetration", "at 2.5-10 % penetration (cells won)"),
                        ("human_a", "across the humans' a (values won)"),
                        ("lane_change_frequency", "across lane-change frequency (values won)")):
        tab = rob[name]
        won = {d: [r[d] > bb[d] for r, bb in zip(tab["imitated_history"], tab["baseline"])]
               for d in ("mpg_segments", "mpg")}
        rows.append([f"imitated beats baseline {label}", "all", f"{sum(won['mpg_segments'])}/{len(won['mpg'])}",
                     f"{sum(won['mpg'])}/{len(won['mpg'])}", "holds" if all(won["mpg_segments"]) else "differs"])
    return rows


DIAGNOSTICS = (("as evaluated (cap, 1200 s)", None), ("no lane changes", "no_lane_changes"),
               ("no human noise", "no_noise"), ("SUMO's limit semantics (desired)", "desired"),
               ("approach rule on", "approach"), ("600 s window", "window_600"))


def diagnostic_rows(s):
    M, D = s["methods"], s["diagnostics"]
    rows = []
    for title, key in DIAGNOSTICS:
        b, e = (M["baseline"], M["expert"]) if key is None else (D.get(f"baseline_{key}"), D.get(f"expert_{key}"))
        if b is None or e is None:
            continue
        rows.append([title, f"{b['mpg_segments']:.2f}", f"{e['mpg_segments']:.2f}",
                     f"{relative_change(e['mpg_segments'], b['mpg_segments']):+.1f} %",
                     f"{b['accel_abs_mean_paper']:.3f}", f"{e['accel_abs_mean_paper']:.3f}",
                     _change(e['accel_abs_mean_paper'], b['accel_abs_mean_paper']),
                     f"{b['outflow_vph_per_lane']:.0f}",
                     f"{relative_change(e['outflow_vph_per_lane'], b['outflow_vph_per_lane']):+.1f} %"])
    return rows


def _change(new, base, floor=1e-3):
    """Relative change in %, or the absolute one where the base is about zero (a noise-free baseline)."""
    return f"{relative_change(new, base):+.1f} %" if abs(base) > floor else f"{new - base:+.3f} (absolute)"


def why(s):
    """The differences from the paper, with this run's own diagnostic numbers."""
    M, D = s["methods"], s["diagnostics"]
    b, e = M["baseline"], M["expert"]
    k = "accel_abs_mean_paper"
    da = lambda new, old: relative_change(new[k], old[k])
    bd, ed = D["baseline_desired"], D["expert_desired"]
    bl, el = D["baseline_no_lane_changes"], D["expert_no_lane_changes"]
    return (
        "This simulator is not SUMO: humans are IDM with the paper's parameters and acceleration noise "
        "sqrt(dt)*N(0, 0.3), under Flow's failsafes (hard speed cap, vehicle bounds) and a documented safety bound; "
        "lane changes are MOBIL-like (docs/model.md section 3), not SUMO's LC2013; vehicles enter at 25.5 m/s only "
        "when that is safe; the road is a straight 5-lane highway, not the I-210 network. "
        f"Our all-human baseline has a mean |accel| of {b[k]:.3f} m/s^2 (paper 0.604) and "
        f"{b['mpg_segments']:.1f} / {b['mpg_segments_paper_code']:.1f} mpg (rav4 / paper-code set-up, the paper's "
        f"definition) against the paper's 29.6; the section runs at {b['mean_speed']:.1f} m/s on average "
        f"(speed std {b['speed_std']:.2f} m/s), and the queue just before the slow segment at "
        f"{b['approach_speed']:.2f} m/s. The slow segment's semantics decide the expert's effect: under the "
        f"paper's hard cap the slow segment discharges {b['outflow_vph_per_lane']:.0f} veh/h/lane and the jam runs "
        f"near the end speed, which is the expert's U, and the expert changes |accel| by {da(e, b):+.1f} %; "
        f"under SUMO's native semantics (v0 = min(v0, limit)) it discharges {bd['outflow_vph_per_lane']:.0f}, "
        f"the jam runs slower than U and the expert changes |accel| by only {da(ed, bd):+.1f} %. "
        f"Lane changes cost the expert part of its effect, as humans cut into the gaps AVs open: without lane "
        f"changes the expert changes |accel| by {da(el, bl):+.1f} %. The Follower Stopper is implemented exactly, "
        "with the authors' lower-level bound a_max = 1 m/s^2, so when a leader brakes harder the documented safety "
        "bound slows the AV, and is counted. Nothing was tuned to match the paper."
    )


def _f(v, unit="", digits=1):
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def _md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def reproduce(out="results", quick=False, progress=True):
    plan = Plan.quick() if quick else Plan()
    return Study(out, plan, progress).run()


def terminal_summary(s):
    M = s["methods"]
    b = M["baseline"]
    rows = [[m, M[m]["mpg_segments"], M[m]["mpg"], relative_change(M[m]["mpg"], b["mpg"]), M[m]["accel_abs_mean_paper"],
             relative_change(M[m]["accel_abs_mean_paper"], b["accel_abs_mean_paper"]),
             M[m]["outflow_vph_per_lane"], relative_change(M[m]["outflow_vph_per_lane"], b["outflow_vph_per_lane"])]
            for m in METHODS]
    return render(["method", "mpg (paper's def.)", "mpg", "mpg vs base [%]", "|accel| (paper's def.)",
                   "|accel| vs base [%]", "outflow", "outflow vs base [%]"], rows,
                  title="grid averages (imitated: mean over seeds)")
