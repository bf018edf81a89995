"""microsim.batch.engine.PoolEngine, which runs the local study's evaluations on its training processes:
the same numbers as the local engine, in task order, with done() once per task."""
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

from microsim import scenarios
from microsim.batch import tasks
from microsim.batch.engine import LocalEngine, PoolEngine


def _square(x):
    return x * x


def test_pool_engine_gives_the_local_numbers_in_order():
    cfg = scenarios.get("highway-1lane", {"sim.warmup": 60.0, "sim.horizon": 60.0})
    grid = scenarios.grid(cfg.with_controller("expert"))[:5]
    batches = [grid[:3], grid[3:], [cfg]]
    local = tasks.run(LocalEngine(1), batches, spread=True)
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        engine = PoolEngine(pool, 2)
        done = []
        pooled = tasks.run(engine, batches, spread=True)
        assert engine.map(_square, [(k,) for k in range(7)], lambda i, r: done.append((i, r))) == [k * k for k in range(7)]
    assert sorted(done) == [(k, k * k) for k in range(7)]
    same = lambda rs: json.dumps([r.metrics for r in rs], sort_keys=True)  # NaN == NaN as text
    assert same(pooled) == same(local)
    assert [len(r.metrics) for r in pooled] == [3, 2, 1]
