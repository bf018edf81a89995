"""Simulation batches as engine tasks (microsim.batch.engine): one task is one whole numba batch.

    run(engine, batches, ...) -> one BatchResult per batch, in order

Warm-ups come first and are computed once per cluster (`warm`): the end-of-warm-up state of
every distinct warm-up key among the batches is read from this machine's snapshot cache, or
simulated (the missing ones as batches of their own, through the engine, spread over its
workers) and cached here. Each state is then put in the engine once, and a batch task receives
its scenarios' states as handles, so a worker never reads the driver's disk. Policy files are
read here and put once per call. A task returns metrics, and the trajectories or collected
pairs asked for, never its State; every result carries the source hash of the code that made
it, and a worker running other code is an error, not a silent difference.
"""
import math
from dataclasses import dataclass
from typing import NamedTuple

from microsim import policy_file, snapshot
from microsim.jit_cache import source_hash
from microsim.simulate import batch_key, policy_paths, run_warmups, simulate, start_state
from microsim.state import copy_state, scenarios_of


class BatchResult(NamedTuple):
    """What a batch task sends back (microsim.simulate.Result without the State)."""
    metrics: list
    trajectories: list
    data: object
    wall_s: float
    warmup_wall_s: float
    compile_s: float
    code: str              # microsim.jit_cache.source_hash() of the worker


@dataclass(frozen=True)
class Options:
    """simulate() settings of a batch task (microsim.simulate.simulate)."""
    threads: int = None
    record: bool = False
    progress: bool = False
    collect: float = 0.0
    data_capacity: int = 0
    salts: tuple = None


def simulate_batch(configs, opts, state, policies, *warm):
    """The task: one batch from `state`, else from its scenarios' end-of-warm-up states `warm`, else
    from the start (warm-up included); `policies` {path: policy_file.load(path)} or None."""
    if state is not None and not all(a.flags.writeable for a in state):
        state = copy_state(state)  # an engine's shared memory is read-only; the step writes in place
    elif state is None and warm:
        state = start_state(configs, warm)
    res = simulate(configs, state=state, threads=opts.threads, record=opts.record, progress=opts.progress,
                   collect=opts.collect, data_capacity=opts.data_capacity,
                   salts=None if opts.salts is None else list(opts.salts), policies=policies)
    return BatchResult(res.metrics, res.trajectories, res.data, res.wall_s, res.warmup_wall_s, res.compile_s,
                       source_hash())


def warm_batch(configs, threads, progress=False):
    """The warm-up task: [end-of-warm-up State per config], wall seconds, source hash."""
    st, wall = run_warmups(configs, threads, progress)
    return [scenarios_of(st, j, copy=True) for j in range(len(configs))], wall, source_hash()


def check_code(code):
    if code != source_hash():
        raise RuntimeError(f"a worker ran simulator code {code}, this process has {source_hash()}; "
                           "install the same code on every node of the cluster")


def chunks(items, size=None, parts=1):
    """items in consecutive near-equal chunks of at most `size` (None: any), and at least `parts` of them."""
    n = max(1, parts, math.ceil(len(items) / size) if size else 1)
    n = min(n, len(items)) or 1
    step, extra = divmod(len(items), n)
    out, start = [], 0
    for k in range(n):
        end = start + step + (k < extra)
        out.append(items[start:end])
        start = end
    return [c for c in out if c]


def group(configs, size=None, parts=1):
    """Indices of configs as batches: configs that can share a batch (microsim.simulate.batch_key),
    in order of first appearance, each group split into chunks of at most `size`, at least `parts`."""
    groups = {}
    for i, c in enumerate(configs):
        groups.setdefault(batch_key(c), []).append(i)
    return [ch for idx in groups.values() for ch in chunks(idx, size, parts)]


def warm(engine, configs, chunk=None, progress=False):
    """{warm-up key: engine handle of its end-of-warm-up State} for the configs with a warm-up;
    read from the snapshot cache (open roads) or simulated once through the engine and cached."""
    reps = {}
    for c in configs:
        if c.sim.warmup_steps > 0:
            reps.setdefault(snapshot.warmup_key(c), c)
    states = {k: snapshot.load_warmup(k) for k, c in reps.items() if not c.is_ring}
    states = {k: s for k, s in states.items() if s is not None}
    missing = [k for k in reps if k not in states]
    tasks = []
    for idx in group([reps[k] for k in missing]):
        for ch in chunks(idx, chunk, engine.workers):
            tasks.append(([missing[i] for i in ch], [reps[missing[i]] for i in ch]))
    results = engine.map(warm_batch, [(cfgs, engine.threads, progress and engine.local) for _, cfgs in tasks])
    for (keys, cfgs), (sts, _, code) in zip(tasks, results):
        check_code(code)
        for k, c, s in zip(keys, cfgs, sts):
            if not c.is_ring:  # as simulate(): rings are not cached
                snapshot.save_warmup(k, s)
            states[k] = s
    return {k: engine.put(s) for k, s in states.items()}


def shared_policies(engine, configs):
    """The policy files the configs run, read once here and put in the engine once (None if none)."""
    paths = policy_paths(configs)
    return engine.put({p: policy_file.load(p) for p in paths}) if paths else None


def join(results):
    """The BatchResults of consecutive pieces of one batch as one."""
    r0 = results[0]
    if len(results) == 1:
        return r0
    return BatchResult([m for r in results for m in r.metrics], [t for r in results for t in r.trajectories], None,
                       sum(r.wall_s for r in results), sum(r.warmup_wall_s for r in results),
                       max(r.compile_s for r in results), r0.code)


def run(engine, batches, record=False, progress=False, done=None, warmed=None, chunk=None, spread=False):
    """Each batch (a list of configs that can share one) as one task; [BatchResult] in batch order.

    done(i, result) is called as batch i finishes. With `progress`, a local engine shows each
    batch's own step bars, another engine one bar over all scenarios. `warmed` is `warm`'s output
    when the caller made it already; `chunk` caps the scenarios of one warm-up task. `spread`
    splits each batch into `engine.workers` tasks (joined back; nothing changes on one worker)."""
    configs = [c for b in batches for c in b]
    if warmed is None:
        warmed = warm(engine, configs, chunk, progress)
    policies = shared_policies(engine, configs)
    opts = Options(threads=engine.threads, record=record, progress=progress and engine.local)
    pieces = [(i, ch) for i, b in enumerate(batches) for ch in (chunks(list(b), None, engine.workers) if spread
                                                                  else [list(b)])]
    tasks = [(ch, opts, None, policies,
              *([warmed[snapshot.warmup_key(c)] for c in ch] if ch[0].sim.warmup_steps > 0 else []))
             for _, ch in pieces]
    bar = None
    if progress and not engine.local:
        from tqdm import tqdm
        bar = tqdm(total=len(configs), desc=f"{len(tasks)} tasks", unit="run", dynamic_ncols=True)
    parts = [[] for _ in batches]
    for k, (i, _) in enumerate(pieces):
        parts[i].append(k)
    got = {}

    def finished(k, res):
        check_code(res.code)
        got[k] = res
        if bar is not None:
            bar.update(len(pieces[k][1]))
        i = pieces[k][0]
        if done is not None and all(j in got for j in parts[i]):
            done(i, join([got[j] for j in parts[i]]))
    try:
        results = engine.map(simulate_batch, tasks, finished)
    finally:
        if bar is not None:
            bar.close()
    return [join([results[k] for k in ks]) for ks in parts]
