"""The numba step kernel against the slow numpy reference (tests/reference.py) on random small states.

Each case builds a batch of random scenarios (rings, straight highways, and short random roads of
segments with lanes added and dropped, on-ramps and lane ends; random positions with positive
gaps, inside the lanes' intervals, random speeds, random AV flags, slots scattered over the
capacity), steps the kernel one step at a time, and steps the reference from its own copy of
each row. After every step everything the step writes is compared: positions, speeds, metric
accelerations, lanes, masks, free stack, random streams, queues, AV credits, wait timers and
every accumulator; the kernel's lane lists are also checked against the reference's
from-scratch sort.
"""
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as hst
from numpy.testing import assert_allclose, assert_array_equal

from microsim.config import FollowerStopperParams, IDMParams
from microsim import accumulators as ACC
from tests import reference as R
from microsim import rng as mrng
from microsim.errors import ConfigError
from microsim import geometry, scenarios
from microsim.params import GEO, INDEX
from microsim.config import (AVConfig, InflowConfig, LaneChangeParams, RingConfig, RoadConfig, ScenarioConfig,
                             SimConfig)
from microsim.params import pack
from microsim.simulate import Stepper
from microsim.state import empty_state

from builders import crafted_state, place

RTOL, ATOL = 1e-12, 1e-11  # ATOL for quantities that cross 0 (speeds, accelerations) [SI]
# under the hard cap a = (limit - v)/dt: a rounding difference within RTOL of v (~25 m/s) is
# divided by dt, so accelerations are compared this much looser [m/s^2]
ATOL_CAPPED = 1e-9
DT = 0.4


# ---- configs ---------------------------------------------------------------------------------

def ring_cfg(r, lanes, seed):
    n = int(r.integers(2, 7))
    return ScenarioConfig(
        name="ring-test",
        road=RoadConfig(kind="ring", lanes=lanes, speed_limit=float(r.uniform(20, 30))),
        ring=RingConfig(vehicles=n, length=float(r.uniform(12 * n, 40 * n))),
        idm=IDMParams(noise=float(r.choice([0.0, 0.3, 1.0]))),
        lane_change=LaneChangeParams(enabled=False),
        av=AVConfig(penetration=float(r.choice([0.0, 0.3, 1.0])), controller=str(r.choice(["idm", "fs", "expert"])),
                    u=float(r.uniform(3, 12)), fs=FollowerStopperParams(c=float(r.choice([0.0, 0.001])))),
        sim=SimConfig(dt=DT, warmup=DT * int(r.integers(0, 6)), horizon=60.0, seed=seed),
    )


def highway_cfg(r, lanes, seed, look_every_step):
    freq = float(r.uniform(3.0, 20.0)) if look_every_step else float(r.uniform(0.3, 2.0))  # freq*dt >= 1 or < 1
    return ScenarioConfig(
        name="highway-test",
        road=RoadConfig(kind="highway", lanes=lanes, speed_limit=30.0, end_speed=float(r.uniform(4, 8)),
                        entry_length=100.0, section_length=300.0, slow_length=50.0,
                        limit_model=str(r.choice(["cap", "desired"])), approach=bool(r.integers(2))),
        idm=IDMParams(noise=float(r.choice([0.0, 0.3])), a=float(r.uniform(0.8, 1.6))),
        lane_change=LaneChangeParams(enabled=True, frequency=freq, politeness=float(r.uniform(0, 0.5)),
                                     threshold=float(r.uniform(0.0, 0.2)), keep_right_bias=float(r.uniform(0, 0.3))),
        inflow=InflowConfig(rate=float(r.uniform(1500, 3600)), depart_speed=float(r.choice([25.5, 15.0])),
                            headways=str(r.choice(["deterministic", "poisson"]))),
        av=AVConfig(penetration=float(r.choice([0.2, 0.5])), controller=str(r.choice(["idm", "fs", "expert"])),
                    u=float(r.uniform(3, 12)), fs=FollowerStopperParams(c=float(r.choice([0.0, 0.001])))),
        # a short horizon puts the segment-mpg records (second half of the window) inside the test
        sim=SimConfig(dt=DT, warmup=DT * int(r.integers(0, 8)), horizon=float(r.choice([4.0, 60.0])), seed=seed),
    )


LIMITS = (18.0, 22.0, 26.0, 30.0)  # [m/s] the posted limits of the random roads of segments


def random_segments(r, lanes):
    """A random valid road.segments text over `lanes` lanes, and its first limit: 2..5 short segments
    (lane ends come fast), lanes added and dropped on either side, on-ramps into lanes added on the
    right, piecewise limits, sometimes a slow last segment."""
    while True:
        n_seg = int(r.integers(2, 6))
        segs, ramp_lanes = [], set()
        for k in range(n_seg):
            while True:
                first = int(r.integers(0, lanes))
                last = int(r.integers(first, lanes))
                if not segs or (first <= segs[-1][2] + segs[-1][1] - 1 and last >= segs[-1][2]):
                    break
            limit = float(r.choice(LIMITS)) if not segs or r.random() < 0.4 else segs[-1][3]
            ramp = 0.0
            if segs and first == segs[-1][2] - 1 and first not in ramp_lanes and r.random() < 0.7:
                if not segs[0][2] <= first < segs[0][2] + segs[0][1]:  # one inflow a lane
                    ramp = float(r.uniform(600.0, 2400.0))
                    ramp_lanes.add(first)
            segs.append((float(r.uniform(25.0, 90.0)), last - first + 1, first, limit, ramp))
        if max(f + n for _, n, f, _, _ in segs) != lanes:
            continue
        parts = []
        for k, (length, n, first, limit, ramp) in enumerate(segs):
            lim = "end" if k == n_seg - 1 and k > 0 and r.random() < 0.4 else f"{limit:g}"
            parts.append(f"{length:.3f}:{n}:{first}:{lim}" + (f":{ramp:.1f}" if ramp > 0.0 else ""))
        text = ",".join(parts)
        try:
            RoadConfig(kind="highway", lanes=lanes, speed_limit=segs[0][3], end_speed=4.0, segments=text)
        except ConfigError:  # too many limit changes, or a lane with too many stretches
            continue
        return text, segs[0][3]


def segments_cfg(r, lanes, seed, look_every_step):
    """A random road of segments with traffic, lane changes (mandatory ones within a random distance of a
    lane's end), noise on or off and AVs under fs, expert or idm."""
    text, limit = random_segments(r, lanes)
    freq = float(r.uniform(3.0, 20.0)) if look_every_step else float(r.uniform(0.3, 2.0))
    return ScenarioConfig(
        name="segments-test",
        road=RoadConfig(kind="highway", lanes=lanes, speed_limit=limit, end_speed=float(r.uniform(4, 8)),
                        segments=text, limit_model=str(r.choice(["cap", "desired"])), approach=bool(r.integers(2))),
        idm=IDMParams(noise=float(r.choice([0.0, 0.3])), a=float(r.uniform(0.8, 1.6))),
        lane_change=LaneChangeParams(enabled=True, frequency=freq, politeness=float(r.uniform(0, 0.5)),
                                     threshold=float(r.uniform(0.0, 0.2)), keep_right_bias=float(r.uniform(0, 0.3)),
                                     mandatory_distance=float(r.uniform(15.0, 200.0)),
                                     urgency=float(r.uniform(0.2, 2.0)), into_ending=bool(r.random() < 0.7)),
        inflow=InflowConfig(rate=float(r.uniform(1500, 3600)), depart_speed=float(r.choice([25.5, 15.0])),
                            headways=str(r.choice(["deterministic", "poisson"])), ramp_speed=float(r.uniform(5, 20))),
        av=AVConfig(penetration=float(r.choice([0.2, 0.5])), controller=str(r.choice(["idm", "fs", "expert"])),
                    u=float(r.uniform(3, 12)), fs=FollowerStopperParams(c=float(r.choice([0.0, 0.001])))),
        sim=SimConfig(dt=DT, warmup=DT * int(r.integers(0, 8)), horizon=float(r.choice([4.0, 60.0])), seed=seed),
    )


# ---- random states ---------------------------------------------------------------------------

def _place(st, b, r, lane_positions, speeds_hi, av_share):
    """Put vehicles (positions per lane) into randomly chosen slots; the rest go on the free stack."""
    N = st.x.shape[1]
    perm = [int(s) for s in r.permutation(N)]
    vehicles = []
    for l, xs in enumerate(lane_positions):
        for xk in np.sort(np.asarray(xs))[::-1]:  # front first; draws in this order
            v, a = r.uniform(0, speeds_hi), r.uniform(-2, 2)
            vehicles.append((l, xk, v, r.random() < av_share, a))
    place(st, b, vehicles, perm)
    # junk in inactive slots must never matter
    for i in perm[len(vehicles):]:
        st.x[b, i], st.v[b, i], st.lane[b, i] = r.uniform(-50, 500), r.uniform(0, 30), r.integers(0, st.order.shape[1])


def random_ring_state(cfgs, r):
    L, N = cfgs[0].road.lanes, max(c.capacity() for c in cfgs)
    st = empty_state(len(cfgs), L, N)
    st.rng[:] = mrng.make_states([c.sim.seed for c in cfgs])
    for b, c in enumerate(cfgs):
        Lr, length, n_max = c.ring.length, c.vehicle.length, c.ring.vehicles
        lanes = []
        laps = float(r.integers(0, 4)) * Lr  # unwrapped positions
        for _ in range(L):
            n = int(r.integers(1, n_max + 1))
            room = Lr - n * length
            gaps = r.dirichlet(np.ones(n)) * room * 0.999 + room * 0.001 / n  # every gap > 0, incl. the wrap
            start = laps + r.uniform(0, Lr)
            lanes.append(start + np.cumsum(gaps + length) - gaps[0] - length)
        _place(st, b, r, lanes, 15.0, c.av.penetration)
        st.step[b] = int(r.integers(0, 3))
    return st


def random_highway_state(cfgs, r):
    L, N = cfgs[0].road.lanes, max(c.capacity() for c in cfgs)
    st = empty_state(len(cfgs), L, N)
    st.rng[:] = mrng.make_states([c.sim.seed for c in cfgs])
    for b, c in enumerate(cfgs):
        lanes = []
        for _ in range(L):
            n = int(r.integers(0, 12))
            gaps = r.uniform(0.3, 45.0, n) + c.vehicle.length
            xs = r.uniform(-5.0, 40.0) + np.cumsum(gaps)
            lanes.append(xs[(xs >= 0.0) & (xs <= 405.0)])
        _place(st, b, r, lanes, 30.0, c.av.penetration)
        st.step[b] = int(r.integers(0, 3))
        st.next_arrival[b] = r.uniform(0.0, 3.0, L) + st.step[b] * DT
        st.waiting[b] = r.integers(0, 3, L)
        st.av_credit[b] = r.uniform(0, 1, L)
    return st


def random_segments_state(cfgs, r):
    """Vehicles inside their lanes' intervals (rear at S or after, front at E or before), some standing
    at a lane's end with a running wait timer; random queues, arrival times and AV credits."""
    L, N = cfgs[0].road.lanes, max(c.capacity() for c in cfgs)
    st = empty_state(len(cfgs), L, N)
    st.rng[:] = mrng.make_states([c.sim.seed for c in cfgs])
    for b, c in enumerate(cfgs):
        lay, length = c.road.layout(), c.vehicle.length
        lanes = []
        for l in range(L):
            xs = []
            for S, E in lay.intervals[l]:
                # from the front of the interval upstream: at its end (exactly, or a little before), or anywhere
                x = (E - length - float(r.choice([0.0, 0.0, r.uniform(0, 3), r.uniform(0, 40)])) if E < np.inf
                     else lay.length - r.uniform(0.0, 30.0))
                while x >= S and r.random() < 0.85:
                    xs.append(x)
                    x -= length + r.uniform(0.3, 25.0)
            lanes.append(np.array(xs))
        _place(st, b, r, lanes, 25.0, c.av.penetration)
        for i in np.flatnonzero(st.active[b]):
            E = next(e for s_, e in lay.intervals[st.lane[b, i]] if s_ <= st.x[b, i] < e)
            if E - (st.x[b, i] + length) <= length and r.random() < 0.6:  # standing at the end, waiting a while
                st.v[b, i], st.wait[b, i] = 0.0, r.uniform(0.0, 3.0)
        st.wait[b, ~st.active[b]] = r.uniform(0.0, 9.0, int((~st.active[b]).sum()))  # junk a newcomer must clear
        st.step[b] = int(r.integers(0, 3))
        st.next_arrival[b] = r.uniform(0.0, 3.0, L) + st.step[b] * DT
        st.waiting[b] = r.integers(0, 3, L)
        st.av_credit[b] = r.uniform(0, 1, L)
    return st


# ---- comparison ------------------------------------------------------------------------------

def check_row(st, b, ref, where):
    act = ref.active
    assert_array_equal(st.active[b], act, err_msg=f"{where}: active")
    assert_array_equal(st.is_av[b], ref.is_av, err_msg=f"{where}: is_av")
    assert_array_equal(st.lane[b][act], ref.lane[act], err_msg=f"{where}: lane")
    assert_allclose(st.x[b][act], ref.x[act], rtol=RTOL, atol=ATOL, err_msg=f"{where}: x")
    assert_allclose(st.v[b][act], ref.v[act], rtol=RTOL, atol=ATOL, err_msg=f"{where}: v")
    assert_allclose(st.a[b][act], ref.a[act], rtol=RTOL, atol=ATOL_CAPPED, err_msg=f"{where}: a")
    assert_array_equal(st.free[b, :st.n_free[b]], ref.free, err_msg=f"{where}: free stack")
    assert_array_equal(st.rng[b], ref.rng, err_msg=f"{where}: random stream (draw count or order differs)")
    assert st.step[b] == ref.step
    assert_array_equal(st.waiting[b], ref.waiting, err_msg=f"{where}: waiting")
    assert_allclose(st.next_arrival[b], ref.next_arrival, rtol=RTOL, err_msg=f"{where}: next_arrival")
    assert_allclose(st.av_credit[b], ref.av_credit, rtol=RTOL, atol=ATOL, err_msg=f"{where}: av_credit")
    assert_allclose(st.wait[b][act], ref.wait[act], rtol=RTOL, atol=ATOL, err_msg=f"{where}: wait")
    for c, name in enumerate(ACC.NAMES):
        if c == ACC.HARD_STOPS:  # a hard stop at exactly bE is decided by rounding (R.HARD_STOP_TIE_RTOL)
            assert abs(st.acc[b, c] - ref.acc[c]) <= ref.hard_stop_ties, f"{where}: acc {name}"
            continue
        assert_allclose(st.acc[b, c], ref.acc[c], rtol=RTOL, atol=ATOL, err_msg=f"{where}: acc {name}")
    for l in range(st.order.shape[1]):
        want = R.lane_order(ref.x, ref.lane, ref.active, l)
        assert_array_equal(st.order[b, l, :st.count[b, l]], want, err_msg=f"{where}: order of lane {l}")


def run_and_compare(cfgs, st, n_steps, lane_run=None):
    P = np.stack([pack(c) for c in cfgs])
    B, N = st.x.shape
    # the kernel, called as simulate() calls it; lane_run cuts its lanes into runs of that many vehicles
    kernel = Stepper(P, st) if lane_run is None else Stepper(P, st, lane_run=lane_run)
    refs = [R.from_state(st, b) for b in range(B)]
    for t in range(n_steps):
        kernel.step(1)
        for b in range(B):
            refs[b] = R.reference_step(P[b], refs[b])
            check_row(st, b, refs[b], f"scenario {b} ({cfgs[b].name}), step {t + 1}")
    return st, refs


# ---- tests -----------------------------------------------------------------------------------

@pytest.mark.parametrize("lanes", [1, 2])
@pytest.mark.parametrize("seed", range(4))
def test_ring_matches_reference(lanes, seed):
    r = np.random.default_rng(1000 + 10 * lanes + seed)
    cfgs = [ring_cfg(r, lanes, seed * 100 + b) for b in range(6)]
    st = random_ring_state(cfgs, r)
    run_and_compare(cfgs, st, 40)


@pytest.mark.parametrize("look_every_step", [True, False])
@pytest.mark.parametrize("lanes", [2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_highway_matches_reference(lanes, look_every_step, seed):
    r = np.random.default_rng(2000 + 100 * lanes + 10 * look_every_step + seed)
    cfgs = [highway_cfg(r, lanes, seed * 100 + b, look_every_step) for b in range(6)]
    st = random_highway_state(cfgs, r)
    run_and_compare(cfgs, st, 40)


@pytest.mark.parametrize("seed", range(2))
def test_lanes_in_runs_of_two_match_reference(seed):
    """A lane stepped in runs of 2 vehicles: each run's first vehicle follows the previous run's last."""
    r = np.random.default_rng(3000 + seed)
    cfgs = [highway_cfg(r, 3, seed * 100 + b, bool(b % 2)) for b in range(4)]
    run_and_compare(cfgs, random_highway_state(cfgs, r), 40, lane_run=2)
    cfgs = [ring_cfg(r, 2, seed * 100 + b) for b in range(4)]
    run_and_compare(cfgs, random_ring_state(cfgs, r), 40, lane_run=2)


def test_dense_ring_matches_reference():
    """Fast vehicles on tight rings: the safety bound binds, also for each lane's front vehicle,
    whose leader (the lane's last vehicle, a lap ahead) is integrated after it."""
    r = np.random.default_rng(99)
    cfgs = [replace(ring_cfg(r, 2, b), ring=RingConfig(vehicles=4, length=float(r.uniform(24, 36))))
            for b in range(8)]
    st = random_ring_state(cfgs, r)
    st.v[:] = r.uniform(10, 30, st.v.shape)
    st, _ = run_and_compare(cfgs, st, 30)
    assert st.acc[:, ACC.SAFETY].sum() > 0


def small_highway(lanes, **kw):
    base = ScenarioConfig(
        name="crafted",
        road=RoadConfig(kind="highway", lanes=lanes, end_speed=5.0, entry_length=100.0, section_length=300.0,
                        slow_length=50.0),
        idm=IDMParams(noise=0.0),
        lane_change=LaneChangeParams(frequency=10.0, keep_right_bias=0.0),
        inflow=InflowConfig(rate=0.0),
        sim=SimConfig(dt=DT, warmup=0.0, horizon=60.0, seed=0),
    )
    return replace(base, **kw)


def test_lane_change_tie_goes_right():
    """Without keep-right bias, a vehicle stuck behind a slow leader with two identical free
    neighbour lanes has two equal MOBIL margins; the right-hand move wins the tie."""
    cfg = small_highway(3)
    st = crafted_state(cfg, [[], [(120.0, 0.0, False), (100.0, 20.0, False)], []])
    st, _ = run_and_compare([cfg], st, 1)
    moved = [i for i in range(st.x.shape[1]) if st.active[0, i] and st.lane[0, i] != 1]
    assert len(moved) == 1 and st.lane[0, moved[0]] == 0


def test_multiple_exits_then_insertions_reuse_slots_in_stack_order():
    """Several vehicles leave one lane in one step, queued vehicles then enter into the freed
    slots: which slot each newcomer gets follows the free stack (pushed front first)."""
    cfg = small_highway(2, inflow=InflowConfig(rate=3000.0), lane_change=LaneChangeParams(enabled=False))
    lane0 = [(399.0, 25.0, False), (393.0, 25.0, False), (387.0, 25.0, True)]
    lane1 = [(398.0, 28.0, False), (391.0, 28.0, False), (20.0, 20.0, False)]
    st = crafted_state(cfg, [lane0, lane1], perm_seed=5)
    st.waiting[0] = [3, 2]
    st, _ = run_and_compare([cfg], st, 12)
    assert st.acc[0, ACC.EXITED] == 5
    assert st.acc[0, ACC.ENTERED] > 2


def test_full_capacity_queues_wait():
    """With every slot taken, arrivals queue up (counted) until exits free a slot."""
    cfg = small_highway(2, inflow=InflowConfig(rate=3600.0, headways="poisson"),
                        lane_change=LaneChangeParams(frequency=1.0))
    lane0 = [(395.0 - 12.0 * k, 24.0, False) for k in range(6)]
    lane1 = [(380.0 - 15.0 * k, 20.0, False) for k in range(5)]
    st = crafted_state(cfg, [lane0, lane1], capacity=11)
    st, _ = run_and_compare([cfg], st, 30)
    assert st.acc[0, ACC.ENTERED] == st.acc[0, ACC.EXITED] > 0
    assert st.waiting[0].sum() > 0


def test_highway_cases_exercise_every_phase():
    """The random highway cases are not vacuous: they change lanes, refuse conflicts, bound, exit and insert."""
    tot = np.zeros(ACC.NACC)
    for lanes in (2, 3):
        for look in (True, False):
            r = np.random.default_rng(7 + lanes + 10 * look)
            cfgs = [replace(highway_cfg(r, lanes, b, look), sim=SimConfig(dt=DT, warmup=0.0, horizon=8.0, seed=b))
                    for b in range(6)]
            st = random_highway_state(cfgs, r)
            st, _ = run_and_compare(cfgs, st, 40)
            tot += st.acc.sum(axis=0)
    for name in ("LANE_CHANGES", "LC_CONFLICTS", "SAFETY", "EXITS", "ENTERED", "AV_STEPS", "N_APPROACH",
                 "SEG_N_RAV4", "SEG_N_PAPER", "EVAL_STEPS"):
        assert tot[getattr(ACC, name)] > 0, name


@settings(max_examples=15)
@given(seed=hst.integers(0, 2**31 - 1), lanes=hst.integers(2, 3), look=hst.booleans(), ring=hst.booleans())
def test_random_states_match_reference(seed, lanes, look, ring):
    r = np.random.default_rng(seed)
    if ring:
        cfgs = [ring_cfg(r, lanes - 1, seed % 1000 + b) for b in range(2)]
        st = random_ring_state(cfgs, r)
    else:
        cfgs = [highway_cfg(r, lanes, seed % 1000 + b, look) for b in range(2)]
        st = random_highway_state(cfgs, r)
    run_and_compare(cfgs, st, 25)


def test_reference_does_not_mutate_its_input():
    r = np.random.default_rng(3)
    cfgs = [highway_cfg(r, 2, 0, True)]
    st = random_highway_state(cfgs, r)
    ref = R.from_state(st, 0)
    before = ref.copy()
    R.reference_step(pack(cfgs[0]), ref)
    for f in ref.__dataclass_fields__:
        assert_array_equal(np.asarray(getattr(ref, f)), np.asarray(getattr(before, f)), err_msg=f)


def test_reference_fuel_table_matches_energy_module():
    """The reference's fuel fits are copied from docs/model.md; the shipped ones must agree with them."""
    from microsim.energy import fuel_rate
    for model in R.FUEL_FITS:
        for v in (0.0, 3.0, 5.98, 6.0, 15.0, 30.0):
            for a in (-3.0, -0.5, 0.0, 0.4, 2.0):
                assert fuel_rate(model, v, a) == pytest.approx(R.fuel_rate(model, v, a), rel=1e-13, abs=1e-15)


# ---- roads of segments (docs/model.md section 4, "Road geometry") ------------------------------

@pytest.mark.parametrize("look_every_step", [True, False])
@pytest.mark.parametrize("lanes", [2, 3, 4])
@pytest.mark.parametrize("seed", range(2))
def test_segments_match_reference(lanes, look_every_step, seed):
    """Random short roads of segments: lanes added and dropped on either side, on-ramps, lane ends
    reached within a few steps, mandatory changes, AVs that must leave an ending lane."""
    r = np.random.default_rng(5000 + 100 * lanes + 10 * look_every_step + seed)
    cfgs = [segments_cfg(r, lanes, seed * 100 + b, look_every_step) for b in range(4)]
    run_and_compare(cfgs, random_segments_state(cfgs, r), 40)


@pytest.mark.parametrize("seed", range(2))
def test_segments_in_runs_of_two_match_reference(seed):
    """Lanes of a road of segments stepped in runs of 2: a run's first vehicle takes the previous run's
    last as its leader only within its interval, judged where that one was before the step."""
    r = np.random.default_rng(6000 + seed)
    cfgs = [segments_cfg(r, 3, seed * 100 + b, bool(b % 2)) for b in range(4)]
    run_and_compare(cfgs, random_segments_state(cfgs, r), 40, lane_run=2)


def _tally_segments(cfgs, st, n_steps):
    """run_and_compare, counting what the random roads of segments exercised (from the reference's states)."""
    P = np.stack([pack(c) for c in cfgs])
    kernel = Stepper(P, st)
    refs = [R.from_state(st, b) for b in range(len(cfgs))]
    pars = [R._Par(P[b]) for b in range(len(cfgs))]
    tally = {k: 0 for k in ("leader on a later interval", "mandatory change", "discretionary change", "AV change",
                            "AV driving as a human", "ramp entry", "waiting at an end", "making room")}
    for t in range(n_steps):
        kernel.step(1)
        for b, c in enumerate(cfgs):
            p, prev = pars[b], refs[b]
            refs[b] = new = R.reference_step(P[b], prev)
            check_row(st, b, new, f"scenario {b} ({c.road.segments}), step {t + 1}")
            tally["making room"] += len(R.cooperation(p, prev, R.lane_orders(prev)))
            for o in R.lane_orders(prev):
                for k, i in enumerate(o):
                    E = R.stretch_of(p, prev, i)[1]
                    tally["leader on a later interval"] += k > 0 and prev.x[o[k - 1]] >= E
                    must = R.must_change(p, prev.x[i], E)
                    if prev.is_av[i] and must and R.in_control(p, prev.x[i]):
                        tally["AV driving as a human"] += 1
                    if new.active[i] and new.lane[i] != prev.lane[i]:
                        tally["mandatory change" if must else "discretionary change"] += 1
                        tally["AV change"] += bool(prev.is_av[i])
            starts = {x_in for rate, x_in in p.inflows if rate > 0.0 and x_in > 0.0}
            fresh = new.active & (~prev.active | (new.x < prev.x))
            tally["ramp entry"] += int(sum(new.x[i] in starts for i in np.flatnonzero(fresh)))
            tally["waiting at an end"] += int((new.wait[new.active] > 0).sum())
    return st, tally


def test_segment_cases_exercise_every_path():
    """The random roads of segments are not vacuous: leaders beyond a lane's end are ignored, vehicles
    change lanes because they must and because they want to, AVs among them, AVs drive as humans
    before their lane ends, ramps insert, vehicles wait at lane ends, the bound acts."""
    tot, tally = np.zeros(ACC.NACC), {}
    for lanes in (2, 3, 4):
        for look in (True, False):
            r = np.random.default_rng(70 + lanes + 10 * look)
            cfgs = [replace(segments_cfg(r, lanes, b, look), sim=SimConfig(dt=DT, warmup=0.0, horizon=8.0, seed=b))
                    for b in range(4)]
            st, t = _tally_segments(cfgs, random_segments_state(cfgs, r), 40)
            tot += st.acc.sum(axis=0)
            tally = {k: tally.get(k, 0) + n for k, n in t.items()}
    for k, n in tally.items():
        assert n > 0, k
    for name in ("LANE_CHANGES", "LC_CONFLICTS", "SAFETY", "HARD_STOPS", "EXITS", "ENTERED", "AV_STEPS",
                 "LANE_END_WAITS", "SEG_N_RAV4", "EVAL_STEPS"):
        assert tot[getattr(ACC, name)] > 0, name


def _segments_road(segments, lanes, **kw):
    base = ScenarioConfig(
        name="crafted-segments",
        road=RoadConfig(kind="highway", lanes=lanes, speed_limit=30.0, segments=segments),
        idm=IDMParams(noise=0.0),
        inflow=InflowConfig(rate=0.0),
        sim=SimConfig(dt=DT, warmup=0.0, horizon=60.0, seed=0),
    )
    return replace(base, **kw)


def test_a_lane_end_is_a_standing_obstacle():
    """Alone in a lane that ends, with lane changes off: the vehicle brakes behind the end, stops with
    its front at the end at most, and waits there, each step of the window counted."""
    cfg = _segments_road("100:2:0:30,100:1:1:30", 2, lane_change=LaneChangeParams(enabled=False))
    st = crafted_state(cfg, [[(20.0, 15.0, False)], []])
    st, refs = run_and_compare([cfg], st, 60)
    i = int(np.flatnonzero(st.active[0])[0])
    assert st.lane[0, i] == 0 and st.v[0, i] == 0.0
    assert 100.0 - cfg.vehicle.length - st.x[0, i] >= 0.0
    assert st.acc[0, ACC.LANE_END_WAITS] > 0 and st.wait[0, i] > 0.0


def test_a_ramp_vehicle_enters_an_empty_stretch_whatever_stands_beyond_it():
    """An on-ramp lane whose added stretch [50, 70) is empty inserts at once, although a standing vehicle
    on the same lane's next stretch (from 110 m) would be too close a leader for a newcomer at 20 m/s."""
    cfg = _segments_road("50:1:1:30,20:2:0:30:1800,40:1:1:30,100:2:0:30", 2,
                         inflow=InflowConfig(rate=0.0, ramp_speed=20.0))
    st = crafted_state(cfg, [[(112.0, 0.0, False)], []])
    st.next_arrival[0] = [0.0, np.inf]
    st, _ = run_and_compare([cfg], st, 1)
    assert st.acc[0, ACC.ENTERED] == 1
    assert sorted(st.x[0, st.active[0]])[0] == 50.0  # the newcomer, at the ramp stretch's start


def test_segment_layout_matches_the_packed_row():
    """The reference's own reading of road.segments (R.segment_layout, from docs/model.md) equals what
    microsim.geometry packs into the parameter row: each lane's intervals, inflow rate and entry point,
    the limit changes, the road's length, control range and slow segment."""
    r = np.random.default_rng(11)
    texts = [(scenarios.get(n).road.segments, scenarios.get(n)) for n in ("i210-network", "merge", "lane-drop")]
    for k in range(60):
        lanes = int(r.integers(2, 5))
        texts.append((None, segments_cfg(r, lanes, k, bool(k % 2))))
    for _, cfg in texts:
        text, row = cfg.road.segments, pack(cfg)
        want, geo = R.segment_layout(text), row[GEO:]
        assert want["lanes"] == cfg.road.lanes
        for l in range(geometry.MAX_LANES):
            c = l * geometry.GEO_LANE_COLS
            ivs = want["intervals"][l] if l < want["lanes"] else []
            assert geo[c + geometry.GEO_N] == len(ivs), (text, l)
            got = [(geo[c + geometry.GEO_IV + 2 * q], geo[c + geometry.GEO_IV + 2 * q + 1]) for q in range(len(ivs))]
            assert got == ivs, (text, l)
            if l >= want["lanes"]:  # beyond the road's lanes only the count is read
                continue
            ramp = [(s, q) for lane, s, q in want["ramps"] if lane == l]
            rate, start = ((cfg.inflow.rate, 0.0) if l in want["inflow_lanes"] else ramp[0][::-1] if ramp
                           else (0.0, np.inf))
            assert (geo[c + geometry.GEO_RATE], geo[c + geometry.GEO_START]) == (rate, start), (text, l)
        unused = geometry.MAX_LIMITS + 1 - len(want["limits"])
        changes = want["limits"][1:] + [(np.inf, want["limits"][0][1])] * unused
        for q, (x, v) in enumerate(changes, start=1):
            assert (row[INDEX[f"lim_x{q}"]], row[INDEX[f"lim_v{q}"]]) == (x, v), (text, q)
        assert row[INDEX["speed_limit"]] == want["limits"][0][1]
        assert row[INDEX["length"]] == want["length"] and row[INDEX["slow_start"]] == want["slow_start"]
        assert (row[INDEX["ctrl_start"]], row[INDEX["ctrl_end"]]) == (want["entry_end"], want["slow_start"])
        assert row[INDEX["geo"]] == 1.0


def test_a_ramp_into_a_lane_with_another_inflow_is_refused():
    """A lane has one queue of arrivals: a ramp may not feed a lane the main inflow or another ramp feeds."""
    geometry.parse("50:1:1:30,20:2:0:30:1800,40:1:1:30,100:2:0:30")  # lane 0: a ramp, no main inflow
    for text in ("50:2:0:30,40:1:1:30,40:2:0:30:900",                    # lane 0 has the main inflow
                 "50:1:1:30,20:2:0:30:900,40:1:1:30,20:2:0:30:900"):    # two ramps into lane 0
        with pytest.raises(ConfigError, match="one inflow"):
            geometry.parse(text)


def test_external_observes_the_controlled_avs_with_the_leaders_of_their_stretch():
    """Controller external on roads of segments: the caller sees the AVs inside the control range but those
    that must leave an ending lane (they drive as humans), each with its leader only within its interval."""
    from microsim import external
    r = np.random.default_rng(12)
    skipped = beyond = seen = 0
    for rep in range(30):  # until both kinds of AV have been seen (a few batches)
        if skipped > 0 and beyond > 0:
            break
        cfgs = [segments_cfg(r, 2 + rep % 3, b, True) for b in range(8)]
        # a short mandatory distance for some: AVs then see (or not) a leader beyond their lane's end
        cfgs = [replace(c, av=replace(c.av, controller="external", penetration=0.5),
                        lane_change=replace(c.lane_change, mandatory_distance=200.0 if b % 2 else 3.0))
                for b, c in enumerate(cfgs)]
        st = random_segments_state(cfgs, r)
        st.placed[:] = True  # no AV placement at the warm-up step: the AV flags are the random ones
        P = np.stack([pack(c) for c in cfgs])
        view = external.observe(Stepper(P, st), max_avs=st.x.shape[1])
        for b in range(len(cfgs)):
            p, ref = R._Par(P[b]), R.from_state(st, b)
            want = []
            for o in R.lane_orders(ref):
                for k, i in enumerate(o):
                    if not R.controlled(p, ref, i):
                        continue
                    E = R.stretch_of(p, ref, i)[1]
                    if R.must_change(p, ref.x[i], E):
                        skipped += 1
                        continue
                    ahead = o[k - 1] if k > 0 else None
                    beyond += ahead is not None and not ref.x[ahead] < E
                    ld = ahead if ahead is not None and ref.x[ahead] < E else None
                    want.append((i, ref.v[i]) + ((0.0, 0.0, 0.0) if ld is None else
                                                 (ref.v[ld], ref.x[ld] - cfgs[b].vehicle.length - ref.x[i], 1.0)))
            n = int(view.n[b])
            got = [(int(view.slot[b, m]),) + tuple(view.raw[b, m]) for m in range(n)]
            assert got == want, f"scenario {b} ({cfgs[b].road.segments})"
            seen += n
    assert skipped > 0 and beyond > 0 and seen > 0
