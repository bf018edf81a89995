"""Invariants of the step kernel (docs/architecture.md "Invariants"), checked after every single step.

Small, short roads so that a few hundred steps see waves, lane changes, queues at the entry,
exits, AV placement and the controllers; roads of segments (docs/model.md section 4, "Road
geometry") with lanes that are added and dropped, lane ends and on-ramps, where every vehicle also
lies inside an interval of its lane. Then batch, thread and slot-permutation invariance.
"""
from dataclasses import replace
from functools import lru_cache

import numba
import numpy as np

from microsim.errors import ConfigError
import pytest
from numpy.testing import assert_array_equal

from microsim.config import IDMParams
from microsim import accumulators as ACC
from microsim.config import (AVConfig, InflowConfig, LaneChangeParams, RingConfig, RoadConfig, ScenarioConfig,
                             SimConfig)
from microsim import geometry
from microsim.params import pack
from microsim.simulate import Stepper
from microsim.state import State, copy_state, make_state
from tests.fuzz import lane_rates

DT = 0.4


def ring(lanes=2, vehicles=14, length=160.0, noise=0.6, controller="fs", pen=0.15, seed=0, perturbation=0.3):
    return ScenarioConfig(
        name="ring-inv",
        road=RoadConfig(kind="ring", lanes=lanes),
        ring=RingConfig(vehicles=vehicles, length=length, perturbation=perturbation),
        idm=IDMParams(noise=noise),
        lane_change=LaneChangeParams(enabled=False),
        av=AVConfig(penetration=pen, controller=controller, u=4.0),
        sim=SimConfig(dt=DT, warmup=20.0, horizon=100.0, seed=seed),
    )


def highway(lanes=3, rate=2600.0, end_speed=5.0, freq=1.0, noise=0.3, headways="deterministic",
            controller="expert", pen=0.2, seed=0, warmup=40.0, limit_model="cap"):
    return ScenarioConfig(
        name="highway-inv",
        road=RoadConfig(kind="highway", lanes=lanes, end_speed=end_speed, entry_length=100.0, section_length=300.0,
                        slow_length=50.0, limit_model=limit_model),
        idm=IDMParams(noise=noise),
        lane_change=LaneChangeParams(frequency=freq, politeness=0.1),
        inflow=InflowConfig(rate=rate, headways=headways),
        av=AVConfig(penetration=pen, controller=controller),
        sim=SimConfig(dt=DT, warmup=warmup, horizon=100.0, seed=seed),
    )


def segment_road(segments, rate=1800.0, controller="expert", pen=0.2, seed=0, warmup=40.0, horizon=60.0, freq=1.0,
                 noise=0.3, end_speed=5.0, enabled=True, headways="deterministic"):
    """A small open road of segments; road.lanes and road.speed_limit from the segments."""
    lay = geometry.layout(geometry.parse(segments))
    return ScenarioConfig(
        name="segments-inv",
        road=RoadConfig(kind="highway", lanes=lay.lanes, speed_limit=lay.limits[0][1], end_speed=end_speed,
                        segments=segments),
        idm=IDMParams(noise=noise),
        lane_change=LaneChangeParams(enabled=enabled, frequency=freq, politeness=0.1),
        inflow=InflowConfig(rate=rate, headways=headways),
        av=AVConfig(penetration=pen, controller=controller),
        sim=SimConfig(dt=DT, warmup=warmup, horizon=horizon, seed=seed),
    )


@lru_cache(maxsize=None)
def lane_intervals(road):
    """Per lane, the arrays (S, E) of its intervals, S increasing (E = +inf to the road's end)."""
    return [(np.array([s for s, _ in ivs]), np.array([e for _, e in ivs])) for ivs in road.layout().intervals]


def check_lane_intervals(cfg, st, b, where):
    """Every active vehicle lies inside an interval [S, E) of its lane: S <= x and x + length <= E,
    written as the gap to the lane's end, E - length - x >= 0, the expression of the overlap check (and
    of the kernel). A vehicle stopped at its lane's end (front within a length of it) waits, and only
    such a vehicle (these roads insert faster than 0.1 m/s, so no newcomer is stopped there yet)."""
    from microsim.state import scenarios_of
    from tests.fuzz import _check_intervals
    _check_intervals(cfg, scenarios_of(st, b), where)  # inside a stretch, and waiting only at a lane's end
    x, v, lane, active, wait = st.x[b], st.v[b], st.lane[b], st.active[b], st.wait[b]
    ends = np.full(x.shape, np.inf)
    for l, (S, E) in enumerate(lane_intervals(cfg.road)):
        idx = np.flatnonzero(active & (lane == l))
        ends[idx] = E[np.maximum(np.searchsorted(S, x[idx], side="right") - 1, 0)]
    at_end = (ends < np.inf) & (v < 0.1) & (ends - (x + cfg.vehicle.length) <= cfg.vehicle.length)
    assert np.all(wait[active & at_end] > 0.0), f"{where}: a vehicle stopped at its lane's end does not wait"


def stuck(cfg, st, b):
    """Vehicles stopped at their lane's end for lane_change.stuck_after (the metric vehicles_stuck)."""
    return int(((st.wait[b] >= cfg.lane_change.stuck_after) & st.active[b]).sum())


class Runner:
    def __init__(self, cfgs, st=None):
        self.cfgs = cfgs
        self.P = np.stack([pack(c) for c in cfgs])
        self.st = make_state(cfgs) if st is None else st
        self.kernel = Stepper(self.P, self.st)  # as simulate() calls it

    def step(self, n=1):
        self.kernel.step(n)


def lane_lists(st, b):
    L = st.order.shape[1]
    return [st.order[b, l, :st.count[b, l]].copy() for l in range(L)]


def check_invariants(cfg, st, b, prev_lists, prev_x, where):
    x, v, lane, active = st.x[b], st.v[b], st.lane[b], st.active[b]
    N = x.shape[0]
    length = cfg.vehicle.length
    lists = lane_lists(st, b)
    # lane lists: exactly the active vehicles of each lane, front (largest x) first
    seen = np.concatenate(lists) if lists else np.zeros(0, int)
    assert len(seen) == len(set(seen.tolist())), f"{where}: a slot is listed twice"
    for l, o in enumerate(lists):
        assert set(o.tolist()) == set(np.flatnonzero(active & (lane == l)).tolist()), f"{where}: lane {l} list"
        assert np.all(np.diff(x[o]) < 0.0), f"{where}: lane {l} list is not sorted front first"
        # no overlap, bumper to bumper
        gaps = x[o[:-1]] - length - x[o[1:]]
        assert np.all(gaps >= 0.0), f"{where}: overlap in lane {l}, gap {gaps.min()}"
        if cfg.is_ring and len(o):
            wrap = x[o[-1]] + cfg.ring.length - length - x[o[0]]
            assert wrap >= 0.0, f"{where}: overlap across the ring seam in lane {l}, gap {wrap}"
    # free stack and active slots partition the capacity
    free = st.free[b, :st.n_free[b]]
    assert len(set(free.tolist())) == len(free), f"{where}: free stack holds a slot twice"
    assert not active[free].any(), f"{where}: an active slot is on the free stack"
    assert len(free) + active.sum() == N, f"{where}: slots lost"
    # speeds
    assert np.all(np.isfinite(x[active])) and np.all(np.isfinite(v[active]))
    assert np.all(v[active] >= 0.0), f"{where}: negative speed {v[active].min()}"
    # order within a lane is preserved for vehicles that stayed in it (a slot that was freed at
    # the exit and refilled at the entry within the step holds a new vehicle, behind the old one)
    if prev_lists is not None:
        for l, (o0, o1) in enumerate(zip(prev_lists, lists)):
            stay = {i for i in set(o0.tolist()) & set(o1.tolist()) if x[i] >= prev_x[i]}
            a = [i for i in o0 if i in stay]
            c = [i for i in o1 if i in stay]
            assert a == c, f"{where}: order changed in lane {l}"
    acc = st.acc[b]
    assert acc[ACC.COLLISIONS] == 0, f"{where}: collision"
    assert np.all(st.waiting[b] >= 0)
    if cfg.is_ring:
        assert active.sum() == cfg.ring.vehicles * cfg.road.lanes
        assert acc[ACC.ENTERED] == 0 and acc[ACC.EXITED] == 0
    else:
        assert acc[ACC.ENTERED] == acc[ACC.EXITED] + active.sum(), f"{where}: entered != exited + on road"
        check_lane_intervals(cfg, st, b, where)
    return lists


def run_with_invariants(cfgs, n_steps, on_step=None):
    """Run cfgs as one batch for n_steps, checking every invariant after every step; on_step(r, t),
    if given, sees the runner after each step's checks."""
    r = Runner(cfgs)
    B = len(cfgs)
    lists = [lane_lists(r.st, b) for b in range(B)]
    xs = [r.st.x[b].copy() for b in range(B)]
    na0 = r.st.next_arrival.copy()
    for t in range(n_steps):
        r.step()
        for b, c in enumerate(cfgs):
            lists[b] = check_invariants(c, r.st, b, lists[b], xs[b], f"scenario {b}, step {t + 1}")
            xs[b] = r.st.x[b].copy()
            if not c.is_ring and c.inflow.headways == "deterministic":
                # every arrival is either on the road (entered) or queued: none dropped; each lane's
                # clock moves by its own headway (an on-ramp's is its RAMP rate's), a lane without
                # inflow queues nobody
                q = lane_rates(c.road, c.inflow.rate)
                fed = q > 0.0
                arrivals = np.rint((r.st.next_arrival[b, fed] - na0[b, fed]) / (3600.0 / q[fed])).sum()
                assert arrivals == r.st.acc[b, ACC.ENTERED] + r.st.waiting[b].sum(), f"step {t + 1}: arrivals"
                assert (r.st.waiting[b, ~fed] == 0).all(), f"step {t + 1}: a queue on a lane without inflow"
        if on_step is not None:
            on_step(r, t)
    return r


def test_ring_invariants():
    cfgs = [ring(seed=0), ring(seed=1, controller="expert", noise=1.0), ring(seed=2, controller="idm", pen=0.0),
            ring(seed=3, length=90.0, noise=1.5, perturbation=0.1)]
    r = run_with_invariants(cfgs, 300)
    assert r.st.is_av[0].any() and r.st.is_av[1].any()  # placed at the end of warm-up


@pytest.mark.parametrize("perturbation", [0.3, -0.3])
def test_ring_perturbation_that_would_overlap_is_rejected(perturbation):
    with pytest.raises(ConfigError, match="ring.perturbation"):
        ring(lanes=1, vehicles=14, length=90.0, perturbation=perturbation)  # spacing 6.43 m, gap 1.43 m


@pytest.mark.parametrize("perturbation", [0.2, -0.2])
def test_ring_initial_state_has_no_overlap(perturbation):
    cfg = ring(lanes=1, vehicles=14, length=90.0, perturbation=perturbation)
    st = make_state([cfg])
    x = np.sort(st.x[0])
    gaps = np.append(np.diff(x), x[0] + cfg.ring.length - x[-1]) - cfg.vehicle.length
    assert gaps.min() >= 0.0, f"initial gap {gaps.min():.3f} m"


def test_highway_invariants():
    cfgs = [highway(seed=0), highway(seed=1, freq=5.0, rate=3000.0, end_speed=6.0),
            highway(seed=2, headways="poisson", rate=3400.0, controller="fs"),
            # noise-free lanes under the hard cap stay alike and nobody changes; SUMO's semantics differ
            highway(seed=3, freq=0.5, controller="idm", pen=0.0, noise=0.0, limit_model="desired")]
    r = run_with_invariants(cfgs, 400)
    acc = r.st.acc
    assert (acc[:, ACC.LANE_CHANGES] > 0).all()
    assert (acc[:, ACC.EXITS] > 0).all()
    assert r.st.is_av[:3].any()
    assert r.st.waiting.sum() > 0  # the entry is saturated somewhere: queues form and are counted


def test_highway_two_lanes_invariants():
    cfgs = [highway(lanes=2, seed=s, freq=f, rate=q) for s, f, q in ((0, 2.0, 2200.0), (1, 10.0, 3200.0))]
    run_with_invariants(cfgs, 300)


# ---- roads of segments: lanes added and dropped, lane ends, on-ramps ------------------------------

# the presets with their warm-ups and windows cut short (long enough to fill the road, reach every lane
# end and the exit); the expert drives the AVs, so the controller meets the lane ends too
SEGMENT_PRESETS = {
    "i210-network": {"sim.warmup": 60.0, "sim.horizon": 140.0},
    "merge": {"sim.warmup": 60.0, "sim.horizon": 120.0},
    "lane-drop": {"sim.warmup": 60.0, "sim.horizon": 140.0},
}


class Seen:
    """What a run showed, step by step: the most vehicles each lane held, the longest wait."""

    def __init__(self, lanes):
        self.most = np.zeros(lanes, int)
        self.longest_wait = 0.0

    def __call__(self, r, t):
        self.most = np.maximum(self.most, r.st.count[0])
        self.longest_wait = max(self.longest_wait, float(r.st.wait[0][r.st.active[0]].max(initial=0.0)))


@pytest.fixture(scope="module")
def preset_runs():
    """Each segment preset, run once with the invariants checked after every step (memoised)."""
    from microsim import scenarios
    done = {}

    def run(preset):
        if preset not in done:
            cfg = scenarios.get(preset, {**SEGMENT_PRESETS[preset], "av.controller": "expert"})
            seen = Seen(cfg.road.lanes)
            done[preset] = cfg, run_with_invariants([cfg], cfg.sim.warmup_steps + cfg.sim.horizon_steps, seen), seen
        return done[preset]
    return run


@pytest.mark.parametrize("preset", SEGMENT_PRESETS)
def test_segment_presets_keep_the_invariants(preset_runs, preset):
    cfg, r, seen = preset_runs(preset)
    assert r.st.acc[0, ACC.EXITED] > 0
    assert r.st.is_av[0].any()
    assert (seen.most > 0).all(), f"a lane never held a vehicle: {seen.most}"  # every lane, and every ramp, used


@pytest.mark.parametrize("preset", SEGMENT_PRESETS)
def test_nobody_is_stuck_on_the_segment_presets(preset_runs, preset):
    """docs/model.md section 4: vehicles_stuck must be 0; and the lane ends are left by lane changes.
    (merge's ramp vehicles once waited at the lane's end for good: the safety criterion never let a
    stopped vehicle in ahead of the main lane's 25 m/s; the cooperation of microsim/kernels/yielding.py
    lets them in.)"""
    cfg, r, seen = preset_runs(preset)
    assert stuck(cfg, r.st, 0) == 0, f"vehicles_stuck (the longest wait {seen.longest_wait:g} s)"
    assert r.st.acc[0, ACC.LANE_CHANGES] > 0


# hand-written roads, each with a few of the model's paths switched on
HAND_ROADS = {
    "added-right-with-ramp": ("300:2:1:30,200:3:0:30:900,300:2:1:30", {}),
    "dropped-left": ("300:3:0:30,400:2:0:30,100:2:0:end", {"freq": 3.0}),
    "dropped-both-sides": ("300:4:0:30,300:2:1:30,100:2:1:end", {"rate": 1200.0, "headways": "poisson"}),
    "comes-and-goes-twice": ("200:2:0:30,150:1:0:30,200:2:0:30,150:1:0:30,200:2:0:30", {"controller": "fs"}),
    # lane 0 twice, fed by a ramp the first time only (a lane takes one inflow)
    "ramp-lane-comes-and-goes-twice": ("200:1:1:30,150:2:0:30:600,200:1:1:25,150:2:0:25,200:1:1:25,100:1:1:end",
                                       {"noise": 0.6}),
    # two ramps: lane 1 added at 200 m runs to the end, lane 0 on [550, 700)
    "two-ramps": ("200:2:2:30,150:3:1:30:500,200:3:1:30,150:4:0:30:500,200:3:1:30", {"rate": 1500.0}),
}


@pytest.mark.parametrize("name", HAND_ROADS)
def test_hand_written_segment_roads_keep_the_invariants(name):
    segments, kw = HAND_ROADS[name]
    cfg = segment_road(segments, seed=len(name), **kw)
    seen = Seen(cfg.road.lanes)
    r = run_with_invariants([cfg], cfg.sim.warmup_steps + cfg.sim.horizon_steps, seen)
    acc = r.st.acc[0]
    assert acc[ACC.EXITED] > 0 and acc[ACC.LANE_CHANGES] > 0
    assert (seen.most > 0).all(), f"a lane never held a vehicle: {seen.most}"


def test_without_lane_changes_a_lane_end_holds_its_queue():
    """Lane 0 ends at 150 m and nobody may leave it: its vehicles queue at the end, never past it,
    the first waits there (lane_end_waits) and after stuck_after counts as stuck."""
    cfg = segment_road("150:2:0:30,300:1:1:30", rate=1500.0, enabled=False, controller="idm", pen=0.0,
                       warmup=0.0, horizon=100.0)
    cfg = replace(cfg, lane_change=replace(cfg.lane_change, stuck_after=20.0))
    r = run_with_invariants([cfg], cfg.sim.horizon_steps)
    st, length = r.st, cfg.vehicle.length
    front = st.order[0, 0, 0]
    assert 0.0 <= 150.0 - length - st.x[0, front] <= length and st.v[0, front] < 0.1
    assert st.acc[0, ACC.LANE_END_WAITS] > 0 and stuck(cfg, st, 0) >= 1
    assert st.acc[0, ACC.EXITED] > 0  # lane 1 runs on


# ---- batch, thread and slot invariance -------------------------------------------------------

def _row(st, b):
    return {f: getattr(st, f)[b] for f in State._fields}


def assert_rows_equal(st1, b1, st2, b2, what):
    for f, a in _row(st1, b1).items():
        assert_array_equal(a, getattr(st2, f)[b2], err_msg=f"{what}: field {f}")


def _mixed_batch():
    return [highway(seed=7), highway(seed=8, rate=3000.0, end_speed=7.0, freq=3.0),
            highway(seed=9, headways="poisson", controller="fs"), highway(seed=10, controller="idm", pen=0.0)]


@pytest.mark.parametrize("kind", ["ring", "highway"])
def test_batch_of_copies_is_identical(kind):
    cfg = ring(seed=5) if kind == "ring" else highway(seed=5, headways="poisson")
    r = Runner([cfg] * 4)
    r.step(250)
    for b in range(1, 4):
        assert_rows_equal(r.st, 0, r.st, b, f"copy {b}")


def test_scenario_alone_equals_scenario_in_mixed_batch():
    cfgs = _mixed_batch()
    batch = Runner(cfgs)
    batch.step(250)
    for b in (0, 2):
        alone = Runner([cfgs[b]])
        alone.step(250)
        assert_rows_equal(alone.st, 0, batch.st, b, f"scenario {b}")


def test_thread_count_does_not_change_results():
    n_max = numba.config.NUMBA_NUM_THREADS
    if n_max < 2:
        pytest.skip("numba has a single thread")
    before = numba.get_num_threads()
    out = []
    try:
        for n in (1, 2):
            numba.set_num_threads(n)
            r = Runner(_mixed_batch())
            r.step(250)
            out.append(r.st)
    finally:
        numba.set_num_threads(before)
    for b in range(4):
        assert_rows_equal(out[0], b, out[1], b, f"scenario {b}, 1 vs 2 threads")


def _permuted(st, pi):
    """The same scenario with slot i moved to slot pi[i] (lane lists and free stack relabelled)."""
    new = {}
    for f in State._fields:
        a = getattr(st, f)
        if a.shape[:2] == st.x.shape and f not in ("free", "acc"):  # per-slot fields (B, N, ...)
            b = np.empty_like(a)
            b[:, pi] = a
            new[f] = b
        elif f == "seg":  # (B, 3, N): a row per quantity
            b = np.empty_like(a)
            b[:, :, pi] = a
            new[f] = b
        else:
            new[f] = a.copy()
    new["order"] = np.where(st.order >= 0, pi[np.maximum(st.order, 0)], -1).astype(st.order.dtype)
    n = int(st.n_free[0])
    new["free"][0, :n] = pi[st.free[0, :n]]
    return State(**new)


def test_slot_permutation_invariance():
    """Without noise and with every human looking at every step, nothing random depends on slots,
    so relabelling the slots relabels the result and changes nothing else."""
    cfg = highway(seed=3, noise=0.0, freq=5.0, controller="expert", pen=0.25, warmup=20.0)
    base = Runner([cfg])
    base.step(60)
    pi = np.random.default_rng(0).permutation(base.st.x.shape[1]).astype(np.int32)
    other = Runner([cfg], _permuted(base.st, pi))
    base.step(150)
    other.step(150)
    expect = _permuted(base.st, pi)
    act = expect.active[0]
    for f in ("x", "v", "a", "lane", "is_av"):
        assert_array_equal(getattr(other.st, f)[0][act], getattr(expect, f)[0][act], err_msg=f)
    assert_array_equal(other.st.seg[0][:, act], expect.seg[0][:, act], err_msg="seg")
    assert expect.seg[0][0, act].any()  # open segments were compared, not zeros
    for f in ("active", "count", "acc", "waiting", "next_arrival", "av_credit", "rng", "step"):
        assert_array_equal(getattr(other.st, f), getattr(expect, f), err_msg=f)
    for l in range(cfg.road.lanes):
        n = other.st.count[0, l]
        assert_array_equal(other.st.order[0, l, :n], expect.order[0, l, :n], err_msg=f"order {l}")
    assert base.st.acc[0, ACC.LANE_CHANGES] > 0 and base.st.acc[0, ACC.ENTERED] > 0


# ---- MOBIL's safety criterion under simultaneous changes -------------------------------------

def test_lane_change_never_forces_actual_new_follower_below_bsafe():
    """3 lanes, no noise, every human looks. Lane 1: S stopped at 170, M (8 m/s) at 130, F (20 m/s)
    at 100. Lane 2: L stopped at 156, C (6 m/s) at 150. C moves right into lane 1 ahead of M, which
    MOBIL finds safe for M; M moves right into the empty lane 0 in the same step, so F, not M,
    ends up behind C, and F's IDM acceleration behind C is -4.5 m/s^2 < -b_safe = -4."""
    cfg = highway(lanes=3, rate=0.0, noise=0.0, freq=10.0, pen=0.0, controller="idm", warmup=0.0)
    cfg = replace(cfg, lane_change=LaneChangeParams(frequency=10.0, politeness=0.0, threshold=0.1,
                                                    keep_right_bias=0.0))
    st = make_state([cfg])
    vehicles = {"S": (1, 170.0, 0.0), "M": (1, 130.0, 8.0), "F": (1, 100.0, 20.0),
                "L": (2, 156.0, 0.0), "C": (2, 150.0, 6.0)}
    slot = {}
    for k, (name, (l, x, v)) in enumerate(vehicles.items()):
        i = int(st.free[0, st.n_free[0] - 1])
        st.n_free[0] -= 1
        st.x[0, i], st.v[0, i], st.lane[0, i], st.active[0, i] = x, v, l, True
        st.order[0, l, st.count[0, l]] = i
        st.count[0, l] += 1
        slot[name] = i
    x0, v0 = st.x[0].copy(), st.v[0].copy()
    r = Runner([cfg], st)
    r.step()
    lane_of = {n: int(r.st.lane[0, i]) for n, i in slot.items()}
    changed = [n for n in slot if lane_of[n] != vehicles[n][0]]
    assert changed, "someone changes lane in this situation"
    assert not ("C" in changed and "M" in changed), "C's new follower M may not leave in the same step"
    from controllers.idm import idm_accel
    p = cfg
    for n in changed:
        i = slot[n]
        # the changer's actual follower in its new lane, from the positions before the step
        behind = [j for m, j in slot.items() if m != n and lane_of[m] == lane_of[n] and x0[j] < x0[i]]
        if not behind:
            continue
        f = max(behind, key=lambda j: x0[j])
        a_f = max(idm_accel(v0[f], v0[i], x0[i] - p.vehicle.length - x0[f], p.idm.v0, p.idm.T, p.idm.a, p.idm.b,
                            p.idm.delta, p.idm.s0), p.vehicle.accel_min)
        assert a_f >= -p.lane_change.safe_decel, f"{n}'s new follower: {a_f:.2f} m/s^2"


@pytest.mark.parametrize("preset,overrides", [
    ("ring", {"av.controller": "fs", "av.penetration": 2 / 22, "sim.warmup": 30.0}),
    ("highway-1lane", {"av.controller": "expert", "av.penetration": 0.1, "sim.warmup": 60.0, "sim.horizon": 60.0}),
])
def test_one_fused_pass_equals_the_two_passes_of_a_lane_change_step(preset, overrides):
    """Without lane changes a step does the accelerations and the move in one pass over each
    lane, carrying the leader's state; as two passes, the way a step with lane changes runs
    them, every array and accumulator must come out the same, bit for bit (AVs included)."""
    from controllers import policy
    from microsim import scenarios
    from microsim.energy import COEFFS, setup_arrays
    from microsim.kernels.step import advance_lanes
    from microsim.params import GEO, read
    from microsim.simulate import simulate
    from microsim.kernels.work import make_work
    from microsim.state import no_data

    cfg = scenarios.get(preset, overrides)
    start = simulate(cfg, use_cache=False).state
    assert start.is_av[0, start.active[0]].any()
    P = pack(cfg)[None]
    models, p, geo = setup_arrays()[0], read(P, 0), P[0, GEO:]
    one, two = (copy_state(start) for _ in range(2))
    for _ in range(50):
        for st, passes in ((one, [(True, True)]), (two, [(True, False), (False, True)])):
            wk = make_work(1, st.order.shape[1], st.x.shape[1])
            for do_accel, do_move in passes:
                advance_lanes(p, geo, 0, int(st.step[0]), st, wk, cfg.road.lanes, policy.empty(),
                              no_data(1), models, COEFFS, do_accel, do_move, 1)
            st.step[0] += 1
    for name in State._fields:
        assert_array_equal(getattr(one, name), getattr(two, name), err_msg=name)
    assert one.acc[0, ACC.VEH_STEPS] > 0
