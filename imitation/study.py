"""The study: DAgger training of every variant and seed, then the evaluations (grid, ablation,
robustness, diagnostics), each part kept on disk and skipped when done, with the wall time each
took; `Study.run` does them in order and writes summary.json, the figures and REPRODUCTION.md."""
import json
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from imitation import config as tconfig
from imitation import report
from imitation.evaluate import policy_config
from imitation.plan import (HUMAN_A, KEYS, LC_FREQUENCY, METHODS, PARTS, PENETRATIONS, ROBUST_METHODS, VARIANTS,
                            train_config, train_overrides)
from microsim import scenarios
from microsim.batch import tasks
from microsim.batch.engine import LocalEngine, PoolEngine
from microsim.io import write_json, write_text
from microsim.metrics import grid_average


def _train_worker(groups):
    """One worker's training groups, one after the other: [(group folder, [(overrides, run folder)])]."""
    from imitation.dagger import CHECKPOINT, train_group
    for group_out, runs in groups:
        cfgs = [tconfig.build(dict(over)) for over, _ in runs]
        train_group(cfgs, [out for _, out in runs], group_out, resume=(Path(group_out) / CHECKPOINT).exists(),
                    progress=False)
    return [g for g, _ in groups]


def _start_worker():
    """A training process's start-up, run while the main process compiles the step: torch and
    the trainer imported, the training kernel compiled or read from its cache."""
    import imitation.dagger  # noqa: F401 (torch)
    from imitation.train_kernel import compile_now
    compile_now()


def _diagnostic_task(cases):
    """Diagnostic cases [(name, configs)] one after the other on this process and one numba thread:
    [(name, grid average)] and the wall seconds they took. The training pool runs these while
    training ends."""
    from microsim.simulate import simulate
    t0 = time.perf_counter()
    out = [(name, grid_average(simulate(cfgs, threads=1).metrics)) for name, cfgs in cases]
    return out, time.perf_counter() - t0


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
    """The study of one plan in the folder `out`."""

    def __init__(self, out, plan, progress=True, engine=None):
        self.out, self.plan, self.progress = Path(out), plan, progress
        # where the evaluations' batches and, on another engine than local, the training groups run
        self.engine = engine if engine is not None else LocalEngine(plan.threads)
        self.base = scenarios.get("i210", dict(plan.eval_overrides))  # every evaluation's scenario
        path = self.out / "timings.json"
        # wall seconds each part took when it actually ran, accumulated over resumed invocations
        self.timings = json.loads(path.read_text()) if path.exists() else {}
        self._pool = None      # the local processes that train and evaluate (training_pool), until run() ends
        self._diagnostic_futures = []       # futures of the diagnostic cases queued behind the training groups

    # ---- bookkeeping -------------------------------------------------------------------------

    def _timed(self, name, fn, done_before):
        """Run a part; its time counts only if it was not already done on disk."""
        t0 = time.perf_counter()
        r = fn()
        if not done_before:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            self.timings["total"] = sum(v for k, v in self.timings.items() if k in PARTS)
            write_json(self.out / "timings.json", self.timings)
        return r

    def run_dir(self, variant, seed):
        return self.out / "train" / f"{variant}_s{seed}"

    def policies(self, variant):
        return [self.run_dir(variant, s) / "policy.npz" for s in range(self.plan.seeds)]

    # ---- 1. training ---------------------------------------------------------------------------

    def _jobs(self):
        """Per worker, its groups still to train: [[(group folder, [(overrides, run folder)])]]; on
        another engine than local, one share per engine worker, with absolute folders."""
        runs = [(v, sd) for v in VARIANTS for sd in range(self.plan.seeds)]
        root = self.out if self.engine.local else self.out.resolve()
        jobs = []
        for share in training_plan(runs, self.plan.workers if self.engine.local else self.engine.workers):
            groups = [(str(root / "train" / "groups" / name),
                       [(tuple(train_overrides(self.plan, v, sd).items()), str(root / self.run_dir(v, sd).relative_to(self.out)))
                        for v, sd in g])
                      for name, g in share
                      if not all(_is_trained(self.run_dir(v, sd), train_config(self.plan, v, sd)) for v, sd in g)]
            if groups:
                jobs.append(groups)
        return jobs

    def warm_up(self):
        """The rollout cells' warm-ups, once here, so the training workers only read the cache."""
        from microsim.simulate import warm_states
        warm_states(scenarios.grid(train_config(self.plan, "imitated_history", 0).scenario),
                    threads=self.plan.threads, progress=self.progress)

    def training_pool(self, start_training=False):
        """The local processes (`plan.workers` of them) that train and then run the evaluations,
        made on first use; `start_training` has each start up for training at once
        (`_start_worker`), which runs while this process compiles the step."""
        if self._pool is None:
            import multiprocessing as mp
            self._pool = ProcessPoolExecutor(max_workers=self.plan.workers, mp_context=mp.get_context("spawn"))
            if start_training:
                for _ in range(self.plan.workers):
                    self._pool.submit(_start_worker)
        return self._pool

    def train_all(self, bar):
        """Every DAgger run, as groups of one observation width (imitation.dagger.Trainer) on
        `plan.workers` processes of one core each; a group's runs share its simulator batches.
        On another engine than local, each process's share of the groups is one engine task
        instead (its rollouts run inside it), writing to `out` as the processes do: the cluster's
        nodes must see `out` and the warm-up cache (one machine, or a shared filesystem)."""
        jobs = self._jobs()
        total = len(VARIANTS) * self.plan.seeds * train_config(self.plan, "imitated_history", 0).dagger.epochs
        if jobs:
            if self.engine.local:
                pool = self.training_pool()
                futs = [pool.submit(_train_worker, groups) for groups in jobs]
                # the shares are whole runs of unequal cost, so one process finishes first: it takes
                # the diagnostics, which need no policy, while the others still train
                if len(jobs) > 1 and not (self.out / "diagnostics" / "diagnostics.json").exists():
                    self._diagnostic_futures = [pool.submit(_diagnostic_task, pair) for pair in self.diagnostic_pairs()]
            else:  # the engine's map waits for all its tasks, so it waits in a thread while this one reports
                pool = ThreadPoolExecutor(1)
                futs = [pool.submit(self.engine.map, _train_worker, [(groups,) for groups in jobs])]
            try:
                while not all(f.done() for f in futs):
                    time.sleep(1.0)
                    self._train_progress(bar, total)
                for f in futs:
                    f.result()  # re-raise a worker's error
            finally:
                if not self.engine.local:  # the local pool stays for the evaluations (close())
                    pool.shutdown()
            self.timings["train_worker_s"] = self._worker_seconds()
        self._train_progress(bar, total)

    def _worker_seconds(self):
        """Where the training workers' time went, summed over the groups (worker-seconds, not wall)."""
        out = {"rollouts": 0.0, "minibatch_steps": 0.0}
        for v in VARIANTS:
            for seed in range(self.plan.seeds):
                p = self.run_dir(v, seed) / "train_log.json"
                if p.exists():  # each member's log holds its group's totals: a 1/G share each
                    lg = json.loads(p.read_text())
                    out["rollouts"] += lg["rollout_s"] / lg["group"]
                    out["minibatch_steps"] += lg["train_s"] / lg["group"]
        return out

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
            return [("baseline", base.with_controller("idm"))]
        if method == "expert":
            return [("expert", base.with_controller("expert"))]
        c = VARIANTS[method][1]
        cfg = replace(base, av=replace(base.av, fs=replace(base.av.fs, c=c)))
        return [(f"{method}_s{s}", policy_config(cfg, p)) for s, p in enumerate(self.policies(method))]

    def simulate(self, batches, record=False):
        """Each batch (a list of configs) as tasks of the study's engine, or locally of the training
        processes (microsim.batch.engine.PoolEngine, behind any diagnostics still queued there);
        [BatchResult] in order."""
        engine = PoolEngine(self.training_pool(), self.plan.workers) if self.engine.local else self.engine
        return tasks.run(engine, batches, record=record, spread=True)

    def grid(self):
        """Every method over the 27 cells; the cells of all seeds of a method run as one batch."""
        res = {}
        labelled = {method: self.method_configs(self.base, method) for method in METHODS}
        grids = {method: [scenarios.grid(cfg) for _, cfg in labelled[method]] for method in METHODS}
        results = self.simulate([[c for g in grids[method] for c in g] for method in METHODS])
        for method, result in zip(METHODS, results):
            per_seed, gs, metrics = [], grids[method], result.metrics
            for k, (label, _) in enumerate(labelled[method]):
                cells = metrics[k * len(gs[k]):(k + 1) * len(gs[k])]
                for c, m in zip(gs[k], cells):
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
        labelled = [self.method_configs(cell, method)[0] for _, method in cases]
        results = self.simulate([[cfg] for _, cfg in labelled], record=True)
        for (title, method), (label, cfg), res in zip(cases, labelled, results):
            tr = res.trajectories[0]
            report.timespace(tr, cfg, self.out / "ablation" / f"timespace_{method}.png",
                             f"{title} ({label}): 2100 veh/h/lane, 5 m/s")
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
        # all seeds of a method in one batch: [seed 0's cells, seed 1's cells, ...]; every batch in one call
        cases = [(name, method) for name in sweeps for method in ROBUST_METHODS]
        n_seeds = {method: len(self.method_configs(q, method)) for method in ROBUST_METHODS}
        batches = [[self.method_configs(c, method)[s_idx][1] for s_idx in range(n_seeds[method])
                    for _, _, c in sweeps[name]] for name, method in cases]
        metrics = {case: res.metrics for case, res in zip(cases, self.simulate(batches))}
        out = {}
        for name, cells in sweeps.items():
            table = {}
            for method in ROBUST_METHODS:
                ms = metrics[name, method]
                seeds = [[{k: m.get(k) for k in KEYS} for m in ms[s_idx * len(cells):(s_idx + 1) * len(cells)]]
                         for s_idx in range(n_seeds[method])]
                table[method] = [{"x": x, "end_speed": u,
                                  **{k: float(np.mean([s[i][k] for s in seeds])) for k in KEYS},
                                  **{k + "_std": float(np.std([s[i][k] for s in seeds])) for k in KEYS}}
                                 for i, (x, u, _) in enumerate(cells)]
            out[name] = table
        return out

    # ---- 5. diagnostics: what drives the differences from the paper -------------------------

    def diagnostic_pairs(self):
        """Baseline and expert over the grid with one thing changed: no lane changes; no human noise;
        SUMO's native limit semantics (`desired`) instead of the paper's hard cap; the approach rule
        on; the 600 s window of the DAgger rollouts instead of the evaluations' 1200 s. One pair
        [(name, grid configs)] per change: the two methods share their warm-ups."""
        short = min(600.0, self.base.sim.horizon / 2)
        changes = (("no_lane_changes", lambda c: replace(c, lane_change=replace(c.lane_change, enabled=False))),
                   ("no_noise", lambda c: replace(c, idm=replace(c.idm, noise=0.0))),
                   ("desired", lambda c: replace(c, road=replace(c.road, limit_model="desired"))),
                   ("approach", lambda c: replace(c, road=replace(c.road, approach=True))),
                   ("window_600", lambda c: replace(c, sim=replace(c.sim, horizon=short))))
        return [[(f"{method}_{name}", scenarios.grid(change(self.method_configs(self.base, method)[0][1])))
                 for method in ("baseline", "expert")] for name, change in changes]

    def diagnostics(self):
        """The diagnostic cases' grid averages: from the training processes when they ran them
        (their wall time then counts in `diagnostics_worker_s`, not in a part), else run here."""
        if self._diagnostic_futures:
            got = [f.result() for f in self._diagnostic_futures]
            self.timings["diagnostics_worker_s"] = sum(wall for _, wall in got)
            return {name: avg for averages, _ in got for name, avg in averages}
        self.timings.pop("diagnostics_worker_s", None)  # from an earlier run whose diagnostics were deleted
        cases = [case for pair in self.diagnostic_pairs() for case in pair]
        return {name: grid_average(res.metrics) for (name, _), res in zip(cases, self.simulate([g for _, g in cases]))}

    def close(self):
        """Stop the training processes (diagnostics not started are cancelled)."""
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool, self._diagnostic_futures = None, []

    # ---- 6. summary, figures, report --------------------------------------------------------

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
        try:
            return self._run()
        finally:
            self.close()

    def _run(self):
        bar = None
        epochs = train_config(self.plan, "imitated_history", 0).dagger.epochs
        total = len(VARIANTS) * self.plan.seeds * epochs + 5
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=total, desc="reproduce", unit="step", dynamic_ncols=True)
        trained = all(_is_trained(self.run_dir(v, sd), train_config(self.plan, v, sd))
                      for v in VARIANTS for sd in range(self.plan.seeds))
        if not trained:  # the workers read the warm-ups from the cache; a finished study needs none
            if self.engine.local and self._jobs():
                self.training_pool(start_training=True)  # its processes start up while this one compiles
            self._timed("warmups", self.warm_up, False)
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
        self._timed("figures", lambda: report.figures(self.out, res["grid"], res["robustness"]), "figures" in self.timings)
        summary = self.summary(res["grid"], res["ablation"], res["robustness"], res["diagnostics"])
        write_text(self.out / "REPRODUCTION.md", report.report(summary, self.plan))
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


