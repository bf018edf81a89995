"""The study's scheduling: DAgger training of every variant and seed, then the evaluations (grid,
ablation, robustness, diagnostics; what they run is `imitation.plan`, their batches and tables
`imitation.evaluations`), each part kept on disk and skipped when done, with the wall time each
took; `Study.run` does them in order and writes summary.json, the figures and REPRODUCTION.md."""
import json
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

from imitation import config as tconfig
from imitation import report
from imitation.evaluations import Ablation, Grid, Robustness, diagnostic_pairs, method_averages
from imitation.plan import PARTS, ROAD, VARIANTS, train_config, train_overrides
from imitation.run_folder import CHECKPOINT, POLICY, TRAIN_LOG, epochs_done, is_trained
from microsim import scenarios
from microsim.batch import tasks
from microsim.batch.engine import LocalEngine, PoolEngine
from microsim.io import write_json, write_text
from microsim.metrics import grid_average


def _train_worker(groups):
    """One worker's training groups, one after the other: [(group folder, [(overrides, run folder)])]."""
    from imitation.dagger import train_group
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
    width = lambda r: VARIANTS[r[0]]["obs.history"]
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


class Study:
    """The study of one plan in the folder `out`."""

    def __init__(self, out, plan, progress=True, engine=None):
        self.out, self.plan, self.progress = Path(out), plan, progress
        # where the evaluations' batches and, on another engine than local, the training groups run
        self.engine = engine if engine is not None else LocalEngine(plan.threads)
        self.base = scenarios.get(ROAD, dict(plan.eval_overrides))  # every evaluation's scenario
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

    def runs(self):
        """Every DAgger run, [(variant, seed)]."""
        return [(v, sd) for v in VARIANTS for sd in range(self.plan.seeds)]

    def run_dir(self, variant, seed):
        return self.out / "train" / f"{variant}_s{seed}"

    def _is_trained(self, variant, seed):
        return is_trained(self.run_dir(variant, seed), train_config(self.plan, variant, seed).dagger.epochs)

    def _epochs(self):
        """DAgger epochs of all the runs together."""
        return len(self.runs()) * train_config(self.plan, "imitated_history", 0).dagger.epochs

    def _train_logs(self):
        """[(run name, its train log)] of the runs that have one."""
        paths = [(f"{v}_s{sd}", self.run_dir(v, sd) / TRAIN_LOG) for v, sd in self.runs()]
        return [(name, json.loads(p.read_text())) for name, p in paths if p.exists()]

    def policies(self):
        """{variant: [policy file per seed]}."""
        return {v: [self.run_dir(v, s) / POLICY for s in range(self.plan.seeds)] for v in VARIANTS}

    # ---- 1. training ---------------------------------------------------------------------------

    def _jobs(self):
        """Per worker, its groups still to train: [[(group folder, [(overrides, run folder)])]]; on
        another engine than local, one share per engine worker, with absolute folders."""
        root = self.out if self.engine.local else self.out.resolve()
        jobs = []
        for share in training_plan(self.runs(), self.plan.workers if self.engine.local else self.engine.workers):
            groups = [(str(root / "train" / "groups" / name),
                       [(tuple(train_overrides(self.plan, v, sd).items()), str(root / self.run_dir(v, sd).relative_to(self.out)))
                        for v, sd in g])
                      for name, g in share
                      if not all(self._is_trained(v, sd) for v, sd in g)]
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
        total = self._epochs()
        if jobs:
            if self.engine.local:
                pool = self.training_pool()
                futs = [pool.submit(_train_worker, groups) for groups in jobs]
                # the shares are whole runs of unequal cost, so one process finishes first: it takes
                # the diagnostics, which need no policy, while the others still train
                if len(jobs) > 1 and not (self.out / "diagnostics" / "diagnostics.json").exists():
                    self._diagnostic_futures = [pool.submit(_diagnostic_task, pair) for pair in diagnostic_pairs(self.base)]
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
        for _, lg in self._train_logs():  # each member's log holds its group's totals: a 1/G share each
            out["rollouts"] += lg["rollout_s"] / lg["group"]
            out["minibatch_steps"] += lg["train_s"] / lg["group"]
        return out

    def _train_progress(self, bar, total):
        done = sum(epochs_done(self.run_dir(v, sd)) for v, sd in self.runs())
        if bar is not None:
            bar.n = bar.initial + min(done, total)
            bar.set_postfix_str(f"DAgger epochs {done}/{total}")
            bar.refresh()

    # ---- 2.-5. the evaluations (imitation.evaluations) ---------------------------------------

    def simulate(self, batches, record=False):
        """Each batch (a list of configs) as tasks of the study's engine, or locally of the training
        processes (microsim.batch.engine.PoolEngine, behind any diagnostics still queued there);
        [BatchResult] in order."""
        engine = PoolEngine(self.training_pool(), self.plan.workers) if self.engine.local else self.engine
        return tasks.run(engine, batches, record=record, spread=True)

    def _evaluate(self, part):
        return part.table(self.simulate(part.batches(), record=part.record))

    def grid(self):
        return self._evaluate(Grid(self.base, self.policies()))

    def ablation(self):
        return self._evaluate(Ablation(self.base, self.policies(), self.out / "ablation"))

    def robustness(self):
        return self._evaluate(Robustness(self.base, self.policies()))

    def diagnostics(self):
        """The diagnostic cases' grid averages: from the training processes when they ran them
        (their wall time then counts in `diagnostics_worker_s`, not in a part), else run here."""
        if self._diagnostic_futures:
            got = [f.result() for f in self._diagnostic_futures]
            self.timings["diagnostics_worker_s"] = sum(wall for _, wall in got)
            return {name: avg for averages, _ in got for name, avg in averages}
        self.timings.pop("diagnostics_worker_s", None)  # from an earlier run whose diagnostics were deleted
        cases = [case for pair in diagnostic_pairs(self.base) for case in pair]
        return {name: grid_average(res.metrics) for (name, _), res in zip(cases, self.simulate([g for _, g in cases]))}

    def close(self):
        """Stop the training processes (diagnostics not started are cancelled)."""
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool, self._diagnostic_futures = None, []

    # ---- 6. summary, figures, report --------------------------------------------------------

    def summary(self, grid, ablation, robust, diagnostics):
        s = {"methods": method_averages(grid), "ablation": ablation, "robustness": robust,
             "diagnostics": diagnostics, "timings_s": self.timings,
             "plan": {"seeds": self.plan.seeds, "train_overrides": dict(self.plan.train_overrides),
                      "eval_overrides": dict(self.plan.eval_overrides)},
             "training": [{"run": name, "rollout_s": lg["rollout_s"], "train_s": lg["train_s"],
                           "pairs": lg["log"][-1]["pairs"], "steps": lg["log"][-1]["steps"]}
                          for name, lg in self._train_logs()]}
        write_json(self.out / "summary.json", s)
        return s

    def run(self):
        try:
            return self._run()
        finally:
            self.close()

    def _run(self):
        steps = (("grid", self.grid), ("ablation", self.ablation), ("robustness", self.robustness),
                 ("diagnostics", self.diagnostics))
        bar = None
        if self.progress:  # a step per epoch, per evaluation, and one for the figures and the report
            from tqdm import tqdm
            bar = tqdm(total=self._epochs() + len(steps) + 1, desc="reproduce", unit="step", dynamic_ncols=True)
        trained = all(self._is_trained(v, sd) for v, sd in self.runs())
        if not trained:  # the workers read the warm-ups from the cache; a finished study needs none
            if self.engine.local and self._jobs():
                self.training_pool(start_training=True)  # its processes start up while this one compiles
            self._timed("warmups", self.warm_up, False)
        self._timed("train", lambda: self.train_all(bar), trained)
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
