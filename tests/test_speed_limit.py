"""The slow segment's semantics (docs/model.md section 4) and the paper's metric definitions (section 7).

`road.limit_model = cap` (the paper's system): IDM keeps v0 everywhere and the posted limit caps
the acceleration after the noise, so the slow segment discharges the IDM equilibrium flow at
the end speed. `desired` (SUMO's native IDM): v0 = min(v0, limit), which discharges less.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as hst

from builders import highway_state
from controllers.idm import equilibrium_gap
from microsim.config import IDMParams
from microsim import scenarios
from microsim.energy import METERS_PER_MILE, fuel_rate, gallons
from microsim.metrics import scenario_metrics
from microsim.simulate import Stepper, simulate

END_SPEEDS = (5.0, 6.0, 7.0)                    # [m/s]
DESIRED_OUTFLOW = (1130.0, 1260.0, 1373.0)      # [veh/h/lane] measured under "desired" before this change
SLOW_START = 2109.0                             # [m] i210 geometry: 600 m entry + 1609 m section - 100 m

RAW_GRID = 2.0**-27  # [m/s^2] the largest rounding of one raw command in the metric sums


def _equilibrium_flow(u):
    """v / (s_e(v) + length) at v = u [veh/h]."""
    return 3600.0 * u / (equilibrium_gap(u, IDMParams()) + 5.0)


def test_equilibrium_flows_are_the_documented_ones():
    assert [round(_equilibrium_flow(u)) for u in END_SPEEDS] == [1500, 1661, 1798]


def _noise_free_highway(model):
    return [scenarios.get("highway-1lane", {"road.end_speed": u, "road.limit_model": model, "idm.noise": 0.0,
                                            "sim.warmup": 1800.0, "sim.horizon": 600.0}) for u in END_SPEEDS]


def test_cap_discharges_the_equilibrium_flow_and_the_queue_runs_at_the_end_speed():
    ms = simulate(_noise_free_highway("cap"), threads=1).metrics
    for u, m in zip(END_SPEEDS, ms):
        print(f"cap, u={u:g}: outflow {m['outflow_vph_per_lane']:.0f}, approach speed {m['approach_speed']:.2f}")
        assert m["outflow_vph_per_lane"] == pytest.approx(_equilibrium_flow(u), rel=0.03)
        assert m["approach_speed"] == pytest.approx(u, rel=0.10)
        assert m["vehicles_waiting"] > 0, "the demand of 2100 veh/h exceeds the capacity, so a queue must form"
        assert m["collisions"] == 0


def test_desired_discharges_less():
    ms = simulate(_noise_free_highway("desired"), threads=1).metrics
    for q, m in zip(DESIRED_OUTFLOW, ms):
        print(f"desired: outflow {m['outflow_vph_per_lane']:.0f} (expected {q:g})")
        assert m["outflow_vph_per_lane"] == pytest.approx(q, rel=0.03)


def _one_step(cfg, vehicles, steps=1):
    st, _, P = highway_state(cfg, vehicles)
    st.step[:] = cfg.sim.warmup_steps  # inside the evaluation window
    Stepper(P, st).step(steps)
    return st


@settings(max_examples=30)
@given(seed=hst.integers(0, 2**31 - 1), u=hst.floats(4.0, 8.0), noise=hst.sampled_from([0.3, 3.0]))
def test_the_cap_holds_on_the_slow_segment_whatever_the_noise(seed, u, noise):
    """A vehicle on the slow segment at or below the limit never ends a step above it; one above
    it brakes as hard as the vehicle bounds allow (the approach rule is off, as in Flow)."""
    cfg = scenarios.get("highway-1lane", {"road.end_speed": u, "idm.noise": noise, "road.approach": False,
                                          "sim.warmup": 0.0})
    r = np.random.default_rng(seed)
    xs = SLOW_START + 95.0 - 9.0 * np.arange(8) - r.uniform(0, 2, 8)  # spaced at least 7 m apart, front first
    v0 = r.uniform(0.0, 2.0 * u, 8)
    st = _one_step(cfg, [(0, float(x), float(v), False) for x, v in zip(xs, v0)])
    v1 = st.v[0, :8]
    bound = np.maximum(u, v0 + cfg.vehicle.accel_min * cfg.sim.dt)
    assert np.all(v1 <= bound + 1e-9), (v0, v1, u)


def test_without_the_cap_noise_pushes_vehicles_above_the_limit():
    """The property above is not vacuous: under "desired" the same noise does push vehicles above the limit."""
    cfg = scenarios.get("highway-1lane", {"road.end_speed": 5.0, "idm.noise": 3.0, "road.approach": False,
                                          "road.limit_model": "desired", "sim.warmup": 0.0})
    xs = SLOW_START + 95.0 - 19.0 * np.arange(5)  # gaps of 14 m: IDM brakes only gently at 5 m/s
    st = _one_step(cfg, [(0, float(x), 5.0, False) for x in xs])
    assert (st.v[0, :5] > 5.0 + 1e-6).any()


def _idm_raw(v, v_lead, gap, p=IDMParams()):
    """IDM written out by hand: a [1 - (v/v0)^4 - (s*/s)^2]."""
    s_star = p.s0 + max(0.0, v * p.T + v * (v - v_lead) / (2.0 * math.sqrt(p.a * p.b)))
    return p.a * (1.0 - (v / p.v0) ** 4 - (s_star / gap) ** 2)


def test_paper_accel_is_the_step_mean_of_raw_commands_before_the_bounds():
    """Two humans in the control range: the follower's raw IDM is below the -4.5 bound; the
    paper's |accel| reads it before the bound, ours after."""
    cfg = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0})
    lead, follow = (0, 1000.0, 10.0, False), (0, 983.0, 15.0, False)  # a 12 m gap: no safety bound
    st = _one_step(cfg, [lead, follow])
    a_lead = _idm_raw(10.0, 0.0, 1e9)  # no leader: the free-road term
    a_follow = _idm_raw(15.0, 10.0, 1000.0 - 5.0 - 983.0)
    assert a_follow < -4.5
    m = scenario_metrics(st.acc[0], cfg, 2, 0)
    # each |raw| is summed on a grid of 2^-26 m/s^2 (docs/model.md section 7): within 2^-27 of it
    assert m["accel_abs_mean_paper"] == pytest.approx((abs(a_lead) + abs(a_follow)) / 2.0, rel=1e-12, abs=RAW_GRID)
    assert m["safety_interventions"] == 0
    assert m["accel_abs_mean"] == pytest.approx((abs(a_lead) + 4.5) / 2.0, rel=1e-12, abs=2.0**-33)  # a 2^-32 grid


def test_paper_accel_averages_per_step_means_not_vehicle_steps():
    """Steps weigh equally whatever their vehicle count: one vehicle leaves the control range after step 1."""
    cfg = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0, "road.approach": False})
    far = (0, SLOW_START - 1.0, 8.0, False)   # leaves the control range in the first step
    alone = (0, 1000.0, 10.0, False)          # its follower sees it 1100 m ahead: practically free
    st = _one_step(cfg, [far, alone], steps=2)
    m = scenario_metrics(st.acc[0], cfg, 2, 0)
    a_far = _idm_raw(8.0, 0.0, 1e9)
    a1 = _idm_raw(10.0, 8.0, SLOW_START - 1.0 - 5.0 - 1000.0)
    v2 = 10.0 + min(a1, 2.6) * 0.4
    x_far = SLOW_START - 1.0 + 8.0 * 0.4 + 0.5 * a_far * 0.16
    x2 = 1000.0 + 10.0 * 0.4 + 0.5 * a1 * 0.16
    a2 = _idm_raw(v2, 8.0 + a_far * 0.4, x_far - 5.0 - x2)
    want = ((abs(a_far) + abs(a1)) / 2.0 + abs(a2)) / 2.0
    assert m["vehicle_steps_control_range"] == 3
    assert m["accel_abs_mean_paper"] == pytest.approx(want, rel=1e-9, abs=RAW_GRID)


def test_segment_mpg_by_hand():
    """One free vehicle at v0 = 30 m/s (a = 0) covers 12 m a step: a 50 m segment closes after 5 steps
    (60 m) and records 50 m / (1609.344 m/mile * (1e-6 + gallons of those 5 steps)); the network mpg
    divides the whole distance by the whole fuel instead."""
    cfg = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0, "sim.horizon": 0.4})
    st = _one_step(cfg, [(0, 700.0, 30.0, False)], steps=12)  # 2 segments closed, 24 m of a third left open
    m = scenario_metrics(st.acc[0], cfg, 1, 0)
    grams = 5 * 0.4 * fuel_rate("rav4_2019_v2", 30.0, 0.0)
    seg = 50.0 / (METERS_PER_MILE * (1e-6 + gallons(grams, "rav4")))
    assert m["mpg_segments_recorded"] == 2
    assert m["mpg_segments"] == pytest.approx(seg, rel=1e-12)
    network = (12 * 12.0 / METERS_PER_MILE) / gallons(12 * 0.4 * fuel_rate("rav4_2019_v2", 30.0, 0.0), "rav4")
    # fuel rates and distances are summed on a grid of 2^-32 of their units: 1e-10 of 0.5 g/s or 12 m
    assert m["mpg"] == pytest.approx(network, rel=1e-9)
    assert m["mpg"] > m["mpg_segments"]  # 60 m of fuel per 50 m recorded
    grams_p = 5 * 0.4 * fuel_rate("midsize_sedan_v1", 30.0, 0.0)
    seg_p = 50.0 / (METERS_PER_MILE * (1e-6 + gallons(grams_p, "paper-code")))
    assert m["mpg_segments_by_setup"]["paper-code"] == pytest.approx(seg_p, rel=1e-12)


def test_segment_mpg_keeps_only_the_second_half_and_values_below_100():
    """Records in the first half of the window are dropped; a coasting vehicle burning almost nothing
    records more than 100 mpg, which the authors' filter drops."""
    cfg = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0, "sim.horizon": 4.0})  # half: step 5
    st = _one_step(cfg, [(0, 700.0, 30.0, False)], steps=10)
    assert scenario_metrics(st.acc[0], cfg, 1, 0)["mpg_segments_recorded"] == 1  # the step-5 record is early
    slow = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0, "sim.horizon": 0.4,
                                           "idm.v0": 10.0})
    # 30 m/s with v0 = 10: IDM brakes at the -4.5 bound, where the v2 fit cuts fuel to its floor
    st = _one_step(slow, [(0, 700.0, 30.0, False)], steps=6)  # 51 m by step 5
    m = scenario_metrics(st.acc[0], slow, 1, 0)
    assert m["mpg_segments_recorded"] == 0 and math.isnan(m["mpg_segments"])


def test_an_open_segment_is_dropped_when_the_vehicle_leaves_the_control_range():
    cfg = scenarios.get("highway-1lane", {"idm.noise": 0.0, "sim.warmup": 0.0, "sim.horizon": 0.4,
                                          "road.approach": False})
    st = _one_step(cfg, [(0, SLOW_START - 40.0, 30.0, False)], steps=6)  # 4 steps (48 m) in range, then out
    assert scenario_metrics(st.acc[0], cfg, 1, 0)["mpg_segments_recorded"] == 0
