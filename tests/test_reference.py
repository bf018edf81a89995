"""The numba step kernel against the slow numpy reference (microsim/reference.py) on random small states.

Each case builds a batch of random scenarios (random positions with positive gaps, random
speeds, random AV flags, slots scattered over the capacity), steps the kernel one step at a
time, and steps the reference from its own copy of each row. After every step everything the
step writes is compared: positions, speeds, metric accelerations, lanes, masks, free stack,
random streams, queues, AV credits and every accumulator; the kernel's lane lists are also
checked against the reference's from-scratch sort.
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
