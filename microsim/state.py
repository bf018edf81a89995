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
    rng          (B, 4)    uint64   xoshiro256** state of each scenario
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
    placed       (B,)      bool     the end-of-warm-up AV placement has run (at the start of the first
                                    window step, or earlier by an external caller: microsim.external)
"""
from typing import NamedTuple

import numpy as np

from microsim import accumulators as A
from microsim import rng as _rng
from microsim.kernels import lane_change as LC
from microsim.kernels import lane_passes as LP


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
    placed: np.ndarray


RNG_PAD = 8  # uint64 words before (and after) each scenario's stream copy in Work.rng_pad: 128-byte rows



class Work(NamedTuple):
    """Per-step scratch buffers (B, N); never part of a snapshot. The first five are column views of
    slot_rec, so that the values of one slot share a cache line (six separate arrays measured
    27 against 42 Mvups on `i210`, lane changes knocked out)."""
    a_cmd: np.ndarray    # float64 commanded noise-free acceleration [m/s^2]
    a_raw: np.ndarray    # float64 raw command before noise and failsafes (the paper's |accel|) [m/s^2]
    noise: np.ndarray    # float64 this step's noise [m/s^2]
    free: np.ndarray     # float64 IDM free-road term under the local limit [m/s^2]
    cap: np.ndarray      # float64 acceleration cap from the posted limits (+inf: none) [m/s^2]
    slot_rec: np.ndarray  # (B, N, REC_COLS) float64 the record the five above are columns of (lane_passes.REC_*)
    prop: np.ndarray     # int32 proposing slots, in priority order
    prop_tl: np.ndarray  # int32 target lane of each proposal
    prop_j: np.ndarray   # int32 insertion index in the target lane
    prop_nf: np.ndarray  # int32 new follower slot of the proposal, -1 = none
    prop_a: np.ndarray   # float64 acceleration in the target lane [m/s^2]
    prop_raw: np.ndarray  # float64 its raw IDM value [m/s^2]
    lc_rows: np.ndarray  # (B, CANDIDATE_ROWS, N) int32 propose's per-candidate scratch (lane_change)
    lc_x: np.ndarray     # (B, L, N + WINDOW) float64 propose's lane-ordered positions, padded with -inf [m]
    tmp: np.ndarray      # int32 merge buffer
    inc: np.ndarray      # int32 incoming slots of one lane
    obs_in: np.ndarray   # (B, D) float64 policy input of the AV being evaluated
    mlp_a: np.ndarray    # (B, W) float64 MLP scratch
    mlp_b: np.ndarray    # (B, W) float64 MLP scratch
    rng_pad: np.ndarray  # (B, 16) uint64 the stream being stepped, at words 8..11, away from its neighbours' lines
    ext_a: np.ndarray    # float64 input: the caller's acceleration for each AV slot, controller "external" [m/s^2]
    eval_sums: np.ndarray  # (B, N_SUMS) float64 this step's sums over the evaluated vehicle-steps (lane_passes.evaluation_sums)
    lane: np.ndarray     # (B, K, LANE_ROWS, LANE_RUN) float64 the run of a lane being stepped, in lane order
    #                      (microsim.kernels.lane_passes): K = lanes + 1 on a multi-lane road, where a lane
    #                      that fits in one run keeps rows [l] from the accelerations to the move, else 1
    lane_flags: np.ndarray  # (B, K, FLAG_ROWS, LANE_RUN) uint8 its flags, in the same order
    lane_moved: np.ndarray  # (B, L) uint8 1 where this step's lane changes rebuilt the lane (lane_change)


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
        rng=np.zeros((B, 4), np.uint64), step=np.zeros(B, np.int64),
        next_arrival=np.zeros((B, L)), waiting=np.zeros((B, L), np.int64), av_credit=np.zeros((B, L)),
        acc=np.zeros((B, A.NACC)),
        hist=np.zeros((B, N, history, 3)), hist_n=np.zeros((B, N), np.int64), seg=np.zeros((B, 3, N)),
        vid=np.zeros((B, N), np.int64), placed=np.zeros(B, np.bool_),
    )


def make_work(batch, lanes, capacity, input_dim=3, mlp_width=1, lane_run=LP.LANE_RUN):
    B, N = batch, capacity
    f = lambda: np.zeros((B, N))
    i = lambda: np.zeros((B, N), np.int32)
    rec = np.zeros((B, N, LP.REC_COLS))  # one 64-byte record per slot; the five fields are column views of it
    K = lanes + 1 if lanes > 1 else 1  # rows for each lane of a multi-lane road, and one shared (sweep)
    return Work(a_cmd=rec[:, :, LP.REC_A_CMD], a_raw=rec[:, :, LP.REC_A_RAW],
                noise=rec[:, :, LP.REC_NOISE], free=rec[:, :, LP.REC_FREE], cap=rec[:, :, LP.REC_CAP], slot_rec=rec,
                prop=i(), prop_tl=i(), prop_j=i(),
                prop_nf=i(), prop_a=f(), prop_raw=f(), lc_rows=np.zeros((B, LC.CANDIDATE_ROWS, N), np.int32),
                lc_x=np.zeros((B, lanes, N + LC.WINDOW)), tmp=i(), inc=i(), obs_in=np.zeros((B, input_dim)),
                mlp_a=np.zeros((B, mlp_width)), mlp_b=np.zeros((B, mlp_width)),
                rng_pad=np.zeros((B, 2 * RNG_PAD), np.uint64), ext_a=f(),
                eval_sums=np.zeros((B, LP.N_SUMS)), lane=np.zeros((B, K, LP.LANE_ROWS, lane_run)),
                lane_flags=np.zeros((B, K, LP.FLAG_ROWS, lane_run), np.uint8), lane_moved=np.zeros((B, lanes), np.uint8))


def make_state(configs):
    """Initial state for a batch of configs sharing road kind, lanes and capacity.

    Rings start at rest with uniform spacing (docs/architecture.md), optionally with each lane's rearmost
    vehicle displaced by `ring.perturbation` spacings. Open roads start empty; the inflow fills them.
    """
    c0 = configs[0]
    L, N = c0.road.lanes, max(c.capacity() for c in configs)
    st = empty_state(len(configs), L, N, c0.obs.history)
    st.rng[:] = _rng.make_states([c.sim.seed for c in configs])
    for b, c in enumerate(configs):
        if c.is_ring:
            _place_ring(st, b, c)
        else:
            _stagger_inflow(st, b, c)
    return st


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
    if c.inflow.rate <= 0:
        st.next_arrival[b, :] = np.inf
        return
    headway = 3600.0 / c.inflow.rate
    for lane in range(c.road.lanes):
        st.next_arrival[b, lane] = headway * (lane + 0.5) / c.road.lanes
