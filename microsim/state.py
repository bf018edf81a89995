"""Simulation state: one NamedTuple of arrays with a leading batch axis and fixed capacity.

Fields (B scenarios, L lanes, N vehicle slots per scenario):

    x            (B, N)    float64  rear-bumper position [m]; on rings unwrapped (grows without bound)
    v            (B, N)    float64  speed [m/s]
    a            (B, N)    float64  last step's metric acceleration (commanded, noise-free, after the cap and safety) [m/s^2]
    lane         (B, N)    int32    lane index, 0 = rightmost [-]
    active       (B, N)    bool     slot holds a vehicle on the road
    is_av        (B, N)    bool     vehicle is an AV
    order        (B, L, N) int32    per-lane slot indices, front (most downstream) first
    count        (B, L)    int32    vehicles in each lane
    free         (B, N)    int32    stack of free slots
    n_free       (B,)      int64    height of the free stack
    rng          (B, 2)    uint64   each scenario's key and its scenario stream's count of draws (microsim.rng)
    step         (B,)      int64    steps taken since t = 0 [-]
    next_arrival (B, L)    float64  time of the next inflow arrival per lane [s]
    waiting      (B, L)    int64    vehicles queued upstream of the entry, per lane [-]
    av_credit    (B, L)    float64  AV share accumulator per lane (an AV whenever it reaches 1) [-]
    acc          (B, NACC) float64  metric accumulators, see microsim.accumulators
    hist         (B, N, H, 3) float64  each AV's last H scaled observations, a ring (controllers.observations)
    hist_n       (B, N)    int64    observations pushed into each slot's ring since it became an AV
    seg          (B, 3, N) float64  the vehicle's open fuel-economy segment (the paper's mpg), a row each:
                                    distance since its last record [m], fuel under set-ups rav4 and
                                    paper-code [g] (rows, not a record per slot: a ring's run of slots
                                    then grows them in a loop that vectorises)
    vid          (B, N)    int64    the vehicle's id, never reused within a run: its creation order on a
                                    ring, the count of insertions before it on an open road [-]
    vseed        (B, N)    uint64   the seed of the vehicle's random stream, rng.vehicle_seed(key, vid)
    placed       (B,)      bool     the end-of-warm-up AV placement has run (at the start of the first
                                    window step, or earlier by an external caller: microsim.external)
    wait         (B, N)    float64  time the vehicle has been stopped at its lane's end, 0 elsewhere [s]

The step's scratch buffers (`Work`) belong to the kernels: microsim/kernels/work.py.
"""
from typing import NamedTuple

import numpy as np

from microsim import accumulators as A
from microsim import rng as _rng


class State(NamedTuple):
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    lane: np.ndarray
    active: np.ndarray
    is_av: np.ndarray
    order: np.ndarray
    count: np.ndarray
    free: np.ndarray
    n_free: np.ndarray
    rng: np.ndarray
    step: np.ndarray
    next_arrival: np.ndarray
    waiting: np.ndarray
    av_credit: np.ndarray
    acc: np.ndarray
    hist: np.ndarray
    hist_n: np.ndarray
    seg: np.ndarray
    vid: np.ndarray
    vseed: np.ndarray
    placed: np.ndarray
    wait: np.ndarray


class Data(NamedTuple):
    """(observation, expert action) pairs recorded during rollouts, for imitation."""
    obs: np.ndarray      # (B, M, D) float32 policy inputs
    act: np.ndarray      # (B, M) float32 expert accelerations [m/s^2]
    n: np.ndarray        # (B,) int64 pairs written (may exceed M: the rest were dropped)


def scenarios_of(state, b, copy=False):
    """Scenarios b (an int or a slice) of a batch State, as a batch State (views, or copies)."""
    sl = slice(b, b + 1) if isinstance(b, (int, np.integer)) else b
    return State(*(a[sl].copy() if copy else a[sl] for a in state))


def copy_state(state):
    """An independent copy of every array of a State."""
    return State(*(a.copy() for a in state))


def no_data(batch):
    return Data(np.zeros((batch, 0, 1), np.float32), np.zeros((batch, 0), np.float32), np.zeros(batch, np.int64))


def empty_state(batch, lanes, capacity, history=0):
    """All-empty state: every slot free, zeroed streams."""
    B, L, N = batch, lanes, capacity
    free = np.empty((B, N), np.int32)
    free[:] = np.arange(N - 1, -1, -1, dtype=np.int32)  # pop gives slot 0 first
    return State(
        x=np.zeros((B, N)), v=np.zeros((B, N)), a=np.zeros((B, N)),
        lane=np.zeros((B, N), np.int32), active=np.zeros((B, N), np.bool_), is_av=np.zeros((B, N), np.bool_),
        order=np.full((B, L, N), -1, np.int32), count=np.zeros((B, L), np.int32),
        free=free, n_free=np.full(B, N, np.int64),
        rng=np.zeros((B, 2), np.uint64), step=np.zeros(B, np.int64),
        next_arrival=np.zeros((B, L)), waiting=np.zeros((B, L), np.int64), av_credit=np.zeros((B, L)),
        acc=np.zeros((B, A.NACC)),
        hist=np.zeros((B, N, history, 3)), hist_n=np.zeros((B, N), np.int64), seg=np.zeros((B, 3, N)),
        vid=np.zeros((B, N), np.int64), vseed=np.zeros((B, N), np.uint64), placed=np.zeros(B, np.bool_), wait=np.zeros((B, N)),
    )


def make_state(configs):
    """Initial state for a batch of configs sharing road kind, lanes and capacity.

    Rings start at rest with uniform spacing (docs/architecture.md), optionally with each lane's rearmost
    vehicle displaced by `ring.perturbation` spacings. Open roads start empty; the inflow fills them.
    """
    c0 = configs[0]
    L, N = c0.road.lanes, max(c.capacity() for c in configs)
    st = empty_state(len(configs), L, N, c0.obs.history)
    for b, c in enumerate(configs):
        if c.is_ring:
            _place_ring(st, b, c)
        else:
            _stagger_inflow(st, b, c)
    set_streams(st, np.arange(len(configs)), [c.sim.seed for c in configs])
    return st


def set_streams(st, rows, seeds):
    """Give scenarios `rows` the random streams of `seeds`: their keys, a zero scenario count, and
    every slot's vehicle seed under the new key (microsim/rng.py)."""
    rows = np.asarray(rows, np.int64)
    st.rng[rows] = _rng.make_states(seeds)
    vseed = np.empty(st.vid[rows].shape, np.uint64)
    _rng.vehicle_seeds(st.rng[rows, 0].copy(), np.ascontiguousarray(st.vid[rows]), vseed)
    st.vseed[rows] = vseed


def _place_ring(st, b, c):
    n, Lr = c.ring.vehicles, c.ring.length
    spacing = Lr / n
    slot = 0
    for lane in range(c.road.lanes):
        # front first: vehicle k of the lane sits at (n - 1 - k) * spacing
        for k in range(n):
            s = st.free[b, st.n_free[b] - 1]
            st.n_free[b] -= 1
            pos = (n - 1 - k) * spacing
            if k == n - 1:
                pos += c.ring.perturbation * spacing
            st.x[b, s], st.v[b, s], st.lane[b, s] = pos, 0.0, lane
            st.active[b, s] = True
            st.vid[b, s] = slot
            st.order[b, lane, k] = s
            slot += 1
        st.count[b, lane] = n


def _stagger_inflow(st, b, c):
    """Each inflow lane's first arrival: the main inflow's k-th lane at headway*(k + 0.5)/lanes, an
    on-ramp's at half its headway; +inf where nothing enters (docs/model.md section 4)."""
    if c.road.segments:
        st.next_arrival[b, :] = np.inf
        lay = c.road.layout()
        for lane, _, rate in lay.ramps:
            st.next_arrival[b, lane] = 0.5 * (3600.0 / rate)
        lanes = lay.inflow_lanes
    else:
        lanes = tuple(range(c.road.lanes))
    if c.inflow.rate <= 0:
        st.next_arrival[b, list(lanes)] = np.inf
        return
    headway = 3600.0 / c.inflow.rate
    for k, lane in enumerate(lanes):
        st.next_arrival[b, lane] = headway * (k + 0.5) / len(lanes)
