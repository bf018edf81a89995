"""The Python edge of the simulator: validate a batch, warm it up (cached), run it, collect metrics."""
import time
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from controllers.policy import empty as no_policy, for_kernel
from controllers.observations import input_dim
from microsim.errors import ConfigError
from microsim import policy_file, snapshot
from microsim.accumulators import VEH_UPDATES
from microsim.energy import COEFFS, SETUP_NAMES, setup_arrays
from microsim.kernels.step import run_batch
from microsim.metrics import scenario_metrics
from microsim.params import pack
from microsim.record import RecordBuffers
from microsim.kernels.lane_passes import LANE_RUN
from microsim.kernels.work import make_work
from microsim.state import Data, copy_state, make_state, no_data, scenarios_of, set_streams

_MODELS, _ = setup_arrays()
assert SETUP_NAMES == ("rav4", "paper-code")  # the kernel's two fuel columns, in this order


@dataclass
class Result:
    """Outcome of one batched run."""
    configs: list
    metrics: list                       # one dict per scenario (microsim.metrics)
    state: object                       # final State
    trajectories: list = field(default_factory=list)  # Trajectory per scenario when recorded
    wall_s: float = 0.0                 # simulation loop of the evaluation window [s]
    warmup_wall_s: float = 0.0          # simulation loop of warm-ups actually run [s]
    compile_s: float = 0.0              # JIT compile or cache load [s]
    warmups_cached: int = 0             # scenarios that did not run their own warm-up (cache, or shared in the batch)
    data: object = None                 # Data of (observation, expert action) pairs when collecting


# what the scenarios of one batch share (a batch is one State of one shape, one time grid, one
# observation layout): simulate() refuses a batch where any of these differ
BATCH_FIELDS = (("road.kind", lambda c: c.road.kind), ("road.lanes", lambda c: c.road.lanes),
                ("sim.dt", lambda c: c.sim.dt), ("sim.warmup", lambda c: c.sim.warmup),
                ("sim.horizon", lambda c: c.sim.horizon), ("capacity", lambda c: c.capacity()),
                ("obs.history", lambda c: c.obs.history), ("obs.every", lambda c: c.obs.every),
                ("sim.metrics", lambda c: c.sim.metrics))


def batch_key(cfg):
    """The values of BATCH_FIELDS: configs with equal keys can run as one batch."""
    return tuple(get(cfg) for _, get in BATCH_FIELDS)


def _check_batch(configs):
    c0 = configs[0]
    for c in configs[1:]:
        for what, get in BATCH_FIELDS:
            if get(c) != get(c0):
                raise ConfigError(f"{what}={get(c)!r} differs within one batch (first scenario has {get(c0)!r}); "
                                  "a batch shares road kind, lanes, time grid, geometry, observation and policy")


def set_threads(threads, batch=None):
    """numba threads for the next runs: `threads` (default all), and never more than the batch,
    since parallelism is over scenarios only and idle workers only cost."""
    n = numba.config.NUMBA_NUM_THREADS if threads is None else int(threads)
    if batch is not None:
        n = min(n, batch)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    return numba.get_num_threads()


def policy_paths(configs):
    """The distinct av.policy files of the scenarios that run the "policy" controller, in order of first use."""
    paths = []
    for c in configs:
        if c.av.controller == "policy" and c.av.policy not in paths:
            paths.append(c.av.policy)
    return paths


def load_policies(configs, loaded=None):
    """(KernelPolicies, per-scenario index) for a batch: every distinct av.policy file of the scenarios
    that run the "policy" controller, stacked in order of first use; a placeholder when none does.
    `loaded` {path: policy_file.load(path)} holds files already read (by a driver, for its workers).
    A scenario's result does not depend on which other policies share its batch."""
    paths = policy_paths(configs)
    if not paths:
        return no_policy(), [0] * len(configs)
    arrays = []
    for path in paths:
        pol, meta = loaded[path] if loaded and path in loaded else policy_file.load(path)
        c = next(c for c in configs if c.av.policy == path)
        if meta["history"] != c.obs.history or abs(meta["every_s"] - c.obs.every) > 1e-9:
            raise ConfigError(f"obs.history={c.obs.history} obs.every={c.obs.every:g} do not match the policy "
                              f"{path!r}, trained with history={meta['history']} every={meta['every_s']:g}")
        if not np.array_equal(pol.sizes, arrays[0].sizes if arrays else pol.sizes):
            raise ConfigError(f"av.policy={path!r} has layer sizes {pol.sizes.tolist()}, but the batch's first "
                              f"policy has {arrays[0].sizes.tolist()}; one batch runs one architecture")
        arrays.append(pol)
    index = [paths.index(c.av.policy) if c.av.controller == "policy" else 0 for c in configs]
    return for_kernel(arrays), index


class Stepper:
    """Steps a batch's State in place with the numba kernel, as `simulate` does: the public seam for
    tests, benchmarks and anything that drives the simulation step by step.

    `P` holds one `params.pack` row per scenario; `rec`, `pol` and `data` default to no recording,
    no policy and no collected pairs; `lane_run` is the vehicles per run of a lane (results do not
    depend on it: tests/test_lane_passes.py). `Stepper.of(configs)` builds P and the policies from configs."""

    def __init__(self, P, state, rec=None, pol=None, data=None, lane_run=LANE_RUN, metrics="full"):
        B, N = state.x.shape
        self.P, self.state = P, state
        # the step's metrics block is compiled in for a value and out for None (numba prunes the branch)
        self.full = None if metrics == "lean" else 1
        self.rec = (rec if rec is not None else RecordBuffers.none(B, N)).arrays()
        self.pol = pol if pol is not None else no_policy()
        self.data = data if data is not None else no_data(B)
        self.work = make_work(B, state.order.shape[1], N, input_dim(state.hist.shape[2]),
                              max(int(self.pol.sizes.max()), 1), lane_run)

    @classmethod
    def of(cls, configs, state=None):
        """A stepper for validated configs (one batch), from `state` or their initial State."""
        configs = list(configs) if isinstance(configs, (list, tuple)) else [configs]
        _check_batch(configs)
        pol, index = load_policies(configs)
        P = np.stack([pack(c, policy=k) for c, k in zip(configs, index)])
        return cls(P, make_state(configs) if state is None else state, pol=pol, metrics=configs[0].sim.metrics)

    def _call(self, k):
        # hand scenarios to threads one at a time: cells of a grid differ in cost (their vehicle
        # counts), and static halves left one thread idle at the end of every chunk of steps
        with numba.parallel_chunksize(1):
            run_batch(self.P, self.state, self.work, k, _MODELS, COEFFS, self.rec, self.pol, self.data, self.full)

    def step(self, n_steps=1, bar=None, chunk=250):
        """Advance every scenario n_steps (in chunks, updating `bar`); returns the wall time [s]."""
        t0 = time.perf_counter()
        done = 0
        while done < n_steps:
            k = min(chunk, n_steps - done)
            self._call(k)
            done += k
            if bar is not None:
                bar.update(k)
        return time.perf_counter() - t0

    def compile(self):
        """Compile the kernel, or load it from the cache; returns the time it took [s]."""
        t0 = time.perf_counter()
        self._call(0)
        return time.perf_counter() - t0


def _progress(total, desc, enabled):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)


class _ScaledBar:
    def __init__(self, bar, k):
        self.bar, self.k = bar, k

    def update(self, n):
        self.bar.update(n * self.k)


def run_warmups(configs, threads=None, progress=False):
    """The warm-ups of configs simulated now as one batch, no cache: (State, wall_s). Warm-ups are
    all human and run without observation history (docs/architecture.md, snapshots)."""
    set_threads(threads, len(configs))
    sub = [replace(c, obs=replace(c.obs, history=0)) for c in configs]
    st = make_state(sub)
    # the configs' own metrics variant: the warm-up sums nothing either way, and one variant compiles
    runner = Stepper(np.stack([pack(c) for c in configs]), st, metrics=configs[0].sim.metrics)
    runner.compile()
    w = configs[0].sim.warmup_steps
    bar = _progress(w * len(sub), f"warm-up x{len(sub)}", progress)
    wall = runner.step(w, _ScaledBar(bar, len(sub)) if bar else None)
    if bar:
        bar.close()
    return st, wall


def start_state(configs, states):
    """The batch State of configs from one end-of-warm-up state per scenario (copied): the
    observation history starts empty at its configured size, since warm-ups are all human."""
    state = snapshot.concat(states)
    B, N = state.x.shape
    return state._replace(hist=np.zeros((B, N, configs[0].obs.history, 3)), hist_n=np.zeros((B, N), np.int64))


def warm_states(configs, use_cache=True, threads=None, progress=False):
    """Batch State at the end of warm-up, from the snapshot cache where possible.

    Returns (state, warmup_wall_s, n_cached)."""
    set_threads(threads, len(configs))
    keys = [snapshot.warmup_key(c) for c in configs]
    states = [snapshot.load_warmup(k) if use_cache else None for k in keys]
    # scenarios that share a warm-up (seeds of a policy, say) warm it up once
    first = {}
    for b, s in enumerate(states):
        if s is None:
            first.setdefault(keys[b], b)
    missing = list(first.values())
    wall = 0.0
    if missing:
        st, wall = run_warmups([configs[b] for b in missing], threads, progress)
        for j, b in enumerate(missing):
            if use_cache:
                snapshot.save_warmup(keys[b], st, j)
            states[b] = scenarios_of(st, j, copy=True)
    for b, s in enumerate(states):
        if s is None:
            states[b] = copy_state(states[first[keys[b]]])
    return start_state(configs, states), wall, len(configs) - len(missing)  # scenarios that did not run their own warm-up


def reseed(state, seeds):
    """Give each scenario of a state a fresh random stream (e.g. many rollouts from one cached warm-up)."""
    set_streams(state, np.arange(len(state.rng)), seeds)


def simulate(configs, *, threads=None, record=False, progress=False, use_cache=None, state=None,
             collect=0.0, data_capacity=0, salts=None, policies=None):
    """Simulate a batch of scenarios through warm-up and the evaluation window.

    Parameters
    ----------
    configs : ScenarioConfig or list of them (sharing road kind, lanes, time grid and geometry)
    threads : int, optional   numba threads (default: numba's)
    record : bool             record trajectories every `sim.record_every` s of the window
    progress : bool           show a progress bar
    use_cache : bool          reuse cached warm-up snapshots (default: on for open roads)
    state : State, optional   start from this end-of-warm-up state instead
    collect : float           > 0: record (policy input, expert action) pairs for this fraction of
                              AV-steps in the control range, into `Result.data`
    data_capacity : int       pairs kept per scenario when collecting (the count beyond is reported)
    salts : list of int       per-scenario salt of the keep decision (default: the seeds)
    policies : dict           {av.policy path: policy_file.load(path)} already read (default: read the files)
    """
    configs = list(configs) if isinstance(configs, (list, tuple)) else [configs]
    _check_batch(configs)
    if any(c.av.controller == "external" for c in configs):
        raise ConfigError("av.controller=external takes its accelerations from a caller each step "
                          "(microsim.external with a Stepper, or microsim.envs); simulate() has none to give")
    set_threads(threads, len(configs))
    c0 = configs[0]
    if use_cache is None:
        use_cache = not c0.is_ring
    pol, pol_index = load_policies(configs, policies)
    salts = salts if salts is not None else [c.sim.seed for c in configs]
    P = np.stack([pack(c, collect, s, k) for c, s, k in zip(configs, salts, pol_index)])
    compile_s = Stepper(P[:1], make_state(configs[:1]), pol=pol, metrics=c0.sim.metrics).compile()
    n_cached = 0
    warm_wall = 0.0
    if state is None:
        if c0.sim.warmup_steps > 0:
            state, warm_wall, n_cached = warm_states(configs, use_cache, threads, progress)
        else:
            state = make_state(configs)
    H = c0.sim.horizon_steps
    every = int(round(c0.sim.record_every / c0.sim.dt)) if record and c0.sim.record_every > 0 else 0
    B, N = state.x.shape
    if c0.av.controller != "policy" and collect <= 0 and state.hist.shape[2] > 0 and not state.hist_n.any():
        # only a policy's input or recorded pairs read the observation history: skip its memory
        state = state._replace(hist=np.zeros((B, N, 0, 3)))
    rec = RecordBuffers(B, (H + every - 1) // every, N, every) if every else RecordBuffers.none(B, N)
    data = None
    if collect > 0:
        D = input_dim(c0.obs.history)
        data = Data(np.zeros((B, data_capacity, D), np.float32), np.zeros((B, data_capacity), np.float32),
                    np.zeros(B, np.int64))
    runner = Stepper(P, state, rec, pol, data, metrics=c0.sim.metrics)
    updates_before = state.acc[:, VEH_UPDATES].copy()
    bar = _progress(H, "evaluate", progress)
    wall = runner.step(H, bar)
    if bar:
        bar.close()
    metrics = []
    for b, c in enumerate(configs):
        stuck = (state.wait[b] >= c.lane_change.stuck_after) & state.active[b]
        metrics.append(scenario_metrics(state.acc[b], c, state.active[b].sum(), state.waiting[b].sum(), H,
                                        updates_before[b], stuck.sum()))
    trajs = []
    if every:
        length = c0.ring.length if c0.is_ring else c0.road.length
        trajs = [rec.trajectory(b, c0.sim.warmup, c0.sim.dt, c0.road.lanes, length, c0.is_ring) for b in range(B)]
    return Result(configs, metrics, state, trajs, wall, warm_wall, compile_s, n_cached, data)
