"""Timing: best-of-N runs of simulate() in vehicle-updates per second, compilation excluded.

Every rate is in vehicle-updates per second (docs/style.md): the sum over steps of the vehicles on
the road, divided by the wall seconds of the simulation loop. The loop is timed by
`microsim.simulate` itself (`Result.wall_s`), so JIT compilation, state set-up and file output
are excluded; every measurement is preceded by an untimed pilot run of the same shapes.
"""
import statistics
import time
from dataclasses import dataclass

from benchmarks.workloads import filled_highway_state, highway_config, ring_config
from microsim.simulate import set_threads, simulate


def best_of(repeats, run, wall):
    """Call run() max(1, repeats) times: (the result with the least wall(result), every result in order)."""
    results = [run() for _ in range(max(1, repeats))]
    return min(results, key=wall), results


def best_call_time(fn, reps, repeats):
    """Best wall time of fn(reps) over `repeats` calls after one untimed fn(1), per repetition [s]."""
    fn(1)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(reps)
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


@dataclass(frozen=True)
class Budget:
    """How much work one measurement may take.

    steps = per-step work scaled to fill `target_s` at the pilot's rate, within
    [min_steps, max_work / per_step]; a combination whose max_work allows fewer than
    min_steps steps is skipped."""
    max_work: float = 2e8        # vehicle-updates per measurement, at most [-]
    min_steps: int = 300         # steps per measurement, at least [-]
    target_s: float = 1.5        # wall time one measurement aims at [s]
    repeats: int = 3             # timed runs per measurement (best and median reported) [-]
    pilot_updates: float = 2e6   # vehicle-updates of the untimed pilot run, at most [-]

    def max_steps(self, per_step):
        return int(self.max_work // max(per_step, 1))

    def feasible(self, per_step):
        return self.max_steps(per_step) >= self.min_steps


def _run(configs, threads, state):
    res = simulate(configs, threads=threads, use_cache=False, state=state)
    updates = int(sum(m["vehicle_updates"] for m in res.metrics))
    return res, updates


def measure(make_configs, per_step, threads, budget, make_state=None, steps=None):
    """Time simulate() on the batch make_configs(steps); returns a dict of rates, or None if skipped.

    make_configs(steps) -> list of ScenarioConfig whose evaluation window is `steps` steps.
    per_step: expected vehicle-updates per step of the whole batch (for the step count).
    make_state(configs) -> fresh end-of-warm-up State, or None to let simulate build it.
    steps: fix the step count instead of deriving it from the budget.
    """
    if steps is None and not budget.feasible(per_step):
        return None
    fresh = (lambda cfgs: make_state(cfgs) if make_state else None)
    # pilot: untimed; loads the compiled kernel, starts the thread pool, estimates the rate
    p_steps = max(5, min(budget.min_steps, int(budget.pilot_updates // max(per_step, 1))))
    if steps is not None:
        p_steps = min(p_steps, steps)
    cfgs = make_configs(p_steps)
    res, upd = _run(cfgs, threads, fresh(cfgs))
    compile_s = res.compile_s
    if steps is None:
        rate = upd / res.wall_s if res.wall_s > 0 and upd > 0 else 1e7
        want = int(budget.target_s * rate / max(per_step, 1))
        steps = max(budget.min_steps, min(want, budget.max_steps(per_step)))
    cfgs = make_configs(steps)
    _, runs = best_of(budget.repeats, lambda: _run(cfgs, threads, fresh(cfgs)), wall=lambda run: run[0].wall_s)
    walls, updates, last = [res.wall_s for res, _ in runs], [upd for _, upd in runs], runs[-1][0]
    rates = [u / w for u, w in zip(updates, walls) if w > 0]
    best = max(rates) if rates else float("nan")
    return {
        "threads": set_threads(threads),
        "batch": len(cfgs),
        "steps": steps,
        "vehicle_updates": updates[-1],
        "vehicles_mean": updates[-1] / steps / len(cfgs),
        "wall_s": min(walls),
        "wall_s_all": walls,
        "vups": best,
        "vups_median": statistics.median(rates) if rates else float("nan"),
        "ns_per_update": 1e9 / best if best > 0 else float("nan"),
        "compile_s": compile_s,
        "result": last,
    }


def public(row):
    """A measurement row without the in-memory Result (for JSON)."""
    return {k: v for k, v in row.items() if k != "result"}


def warm_up(threads):
    """Load the compiled kernels and start numba's thread pool for every thread count, untimed."""
    t0 = time.perf_counter()
    for t in threads:
        simulate(ring_config(22, steps=5), threads=t, use_cache=False)
        simulate([highway_config(50, lanes=2, steps=5)] * 2, threads=t, use_cache=False,
                 state=filled_highway_state([highway_config(50, lanes=2, steps=5)] * 2))
    return time.perf_counter() - t0
