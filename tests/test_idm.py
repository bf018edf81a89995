"""IDM math (controllers/idm.py) against docs/model.md section 1: hand-worked values and properties."""
import math

import pytest
from hypothesis import given, strategies as st

from controllers.idm import (GAP_FLOOR, desired_gap, equilibrium_gap, equilibrium_speed, free_term, idm_accel,
                             idm_free_accel)
from microsim.config import IDMParams
from microsim.errors import ConfigError

P = IDMParams()  # the paper's Table 1: v0 = 30, T = 1, a = 1.3, b = 2, delta = 4, s0 = 2


def accel(v, v_lead, gap, p=P):
    return idm_accel(float(v), float(v_lead), float(gap), p.v0, p.T, p.a, p.b, p.delta, p.s0)


speeds = st.floats(0.0, 40.0, allow_nan=False)
gaps = st.floats(0.0, 500.0, allow_nan=False)


# ---- hand-worked values ---------------------------------------------------------------------

def test_paper_parameters():
    assert (P.v0, P.T, P.a, P.b, P.delta, P.s0) == (30.0, 1.0, 1.3, 2.0, 4.0, 2.0)


def test_hand_value_closing_in():
    # v = 10, v_lead = 8, gap = 20:
    #   sqrt(a*b) = sqrt(2.6) = 1.6124515496597099;  2*sqrt(a*b) = 3.2249030993194199
    #   v*(v - v_lead) / (2*sqrt(a*b)) = 20 / 3.2249030993194199 = 6.2017367294604228
    #   s* = s0 + v*T + 6.2017367294604228 = 2 + 10 + 6.2017367294604228 = 18.201736729460423
    #   (s*/s)^2 = (18.201736729460423 / 20)^2 = 0.91008683647302114^2 = 0.82825804992147152
    #   (v/v0)^4 = (1/3)^4 = 1/81 = 0.012345679012345679
    #   a_idm = 1.3 * (1 - 0.012345679012345679 - 0.82825804992147152) = 1.3 * 0.15939627084618280
    #         = 0.20721515238603764
    assert accel(10.0, 8.0, 20.0) == pytest.approx(0.20721515238603764, abs=1e-12)
    assert desired_gap(10.0, 8.0, P.T, P.a, P.b, P.s0) == pytest.approx(18.201736729460423, abs=1e-12)


def test_hand_value_same_speed():
    # v = v_lead = 5, gap = 10: the dynamic term v*(v - v_lead)/(2 sqrt(ab)) is 0
    #   s* = 2 + 5*1 = 7;  (s*/s)^2 = 0.7^2 = 0.49;  (5/30)^4 = 1/1296 = 0.00077160493827160494
    #   a_idm = 1.3 * (1 - 0.00077160493827160494 - 0.49) = 1.3 * 0.50922839506172840 = 0.66199691358024691
    assert accel(5.0, 5.0, 10.0) == pytest.approx(0.66199691358024691, abs=1e-12)


def test_hand_value_leader_pulling_away():
    # v = 20, v_lead = 25, gap = 30:
    #   v*T + v*(v - v_lead)/(2 sqrt(ab)) = 20 + 20*(-5)/3.2249 = 20 - 31.0087 < 0  -> max(0, .) = 0
    #   s* = s0 = 2;  (s*/s)^2 = (2/30)^2 = 1/225;  (20/30)^4 = 16/81
    #   a_idm = 1.3 * (1 - 16/81 - 1/225) = 1.3 * (18225 - 3600 - 81)/18225 = 1.3 * 14544/18225
    #         = 1.0374320987654321
    assert accel(20.0, 25.0, 30.0) == pytest.approx(1.0374320987654321, abs=1e-12)
    assert desired_gap(20.0, 25.0, P.T, P.a, P.b, P.s0) == 2.0


def test_hand_value_standstill_at_jam_distance():
    # v = v_lead = 0, gap = s0 = 2: s* = 2, (s*/s)^2 = 1, a_idm = 1.3 * (1 - 0 - 1) = 0
    assert accel(0.0, 0.0, 2.0) == pytest.approx(0.0, abs=1e-12)


def test_hand_value_free_road():
    # no leader, v = 15: a * (1 - (15/30)^4) = 1.3 * (1 - 1/16) = 1.3 * 0.9375 = 1.21875
    assert idm_free_accel(15.0, P.v0, P.a, P.delta) == pytest.approx(1.21875, abs=1e-12)
    # v = v0: the free term is 1 and the free acceleration vanishes
    assert idm_free_accel(30.0, P.v0, P.a, P.delta) == pytest.approx(0.0, abs=1e-12)


def test_gap_floor_keeps_contact_finite():
    # at zero or negative gap the formula sees GAP_FLOOR and stays finite (a very hard brake)
    a0 = accel(10.0, 10.0, 0.0)
    assert math.isfinite(a0) and a0 < -1e3
    assert accel(10.0, 10.0, -3.0) == a0 == accel(10.0, 10.0, GAP_FLOOR)


# ---- properties -----------------------------------------------------------------------------

@given(v=speeds, v_lead=speeds, g1=gaps, g2=gaps)
def test_non_decreasing_in_gap(v, v_lead, g1, g2):
    lo, hi = min(g1, g2), max(g1, g2)
    assert accel(v, v_lead, lo) <= accel(v, v_lead, hi)


@given(v=speeds, l1=speeds, l2=speeds, gap=gaps)
def test_non_decreasing_in_leader_speed(v, l1, l2, gap):
    lo, hi = min(l1, l2), max(l1, l2)
    assert accel(v, lo, gap) <= accel(v, hi, gap)


@given(v=speeds, v_lead=speeds, gap=gaps)
def test_finite_and_bounded_by_a(v, v_lead, gap):
    x = accel(v, v_lead, gap)
    assert math.isfinite(x)
    assert x <= P.a


@given(v=st.floats(0.0, 30.0, exclude_min=True, exclude_max=True))
def test_zero_at_equilibrium_gap(v):
    s_e = equilibrium_gap(v, P)
    assert accel(v, v, s_e) == pytest.approx(0.0, abs=1e-9)


@given(v=st.floats(0.5, 29.5),
       a=st.floats(0.3, 3.0), T=st.floats(0.5, 2.5), s0=st.floats(0.0, 5.0),
       delta=st.sampled_from([1.0, 2.0, 4.0, 6.0]))
def test_zero_at_equilibrium_gap_other_params(v, a, T, s0, delta):
    p = IDMParams(a=a, T=T, s0=s0, delta=delta)
    assert accel(v, v, equilibrium_gap(v, p), p) == pytest.approx(0.0, abs=1e-9)


@given(v=st.floats(0.0, 29.0))
def test_equilibrium_gap_is_increasing_and_above_jam_distance(v):
    s_e = equilibrium_gap(v, P)
    assert s_e >= P.s0 + v * P.T
    assert equilibrium_gap(v + 0.5, P) > s_e


@given(v=st.floats(0.0, 29.0))
def test_equilibrium_speed_inverts_equilibrium_gap(v):
    assert equilibrium_speed(equilibrium_gap(v, P), P) == pytest.approx(v, abs=1e-9)


@given(gap=st.floats(2.0, 300.0))
def test_equilibrium_gap_inverts_equilibrium_speed(gap):
    assert equilibrium_gap(equilibrium_speed(gap, P), P) == pytest.approx(gap, rel=1e-9)


def test_equilibrium_speed_edges():
    assert equilibrium_speed(0.0, P) == 0.0
    assert equilibrium_speed(P.s0, P) == 0.0
    # s_e(v) -> inf as v -> v0: a huge gap gives a speed just below v0
    assert 29.0 < equilibrium_speed(1e6, P) < P.v0
    # hand value: s_e(15) = (2 + 15) / sqrt(1 - (1/2)^4) = 17 / sqrt(0.9375) = 17.557524... m
    assert equilibrium_gap(15.0, P) == pytest.approx(17.0 / math.sqrt(0.9375), abs=1e-12)
    assert equilibrium_speed(17.0 / math.sqrt(0.9375), P) == pytest.approx(15.0, abs=1e-9)


@given(v=st.floats(0.0, 60.0), v0=st.floats(1.0, 50.0))
def test_free_term_delta_4_is_fourth_power(v, v0):
    assert free_term(v, v0, 4.0) == pytest.approx((v / v0) ** 4, rel=1e-14, abs=1e-300)


@given(v=st.floats(0.0, 60.0), v0=st.floats(1.0, 50.0),
       delta=st.floats(0.1, 20.0).filter(lambda d: d != 4.0))
def test_free_term_other_deltas_use_pow(v, v0, delta):
    assert free_term(v, v0, delta) == pytest.approx((v / v0) ** delta, rel=1e-14, abs=1e-300)


def test_free_term_integer_like_deltas():
    # delta = 1, 2 are the pow path too, and give r, r^2
    assert free_term(15.0, 30.0, 1.0) == pytest.approx(0.5, abs=1e-15)
    assert free_term(15.0, 30.0, 2.0) == pytest.approx(0.25, abs=1e-15)
    assert free_term(15.0, 30.0, 4.0) == 0.0625


# ---- parameter validation -------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("v0", 0.0), ("T", -1.0), ("T", 0.0), ("a", 0.0), ("b", -2.0),
                                          ("delta", 0.0), ("s0", -0.1), ("noise", -0.3), ("a", float("nan"))])
def test_params_reject_bad_values(field, value):
    """The parameter class names its own field; a scenario config adds the path the user typed."""
    from microsim import scenarios
    from microsim.overrides import apply_overrides
    with pytest.raises(ConfigError, match=rf"^{field}="):
        IDMParams(**{field: value})
    with pytest.raises(ConfigError, match=rf"^idm\.{field}="):
        apply_overrides(scenarios.get("ring"), {f"idm.{field}": value})


def test_params_accept_zero_noise_and_zero_jam_distance():
    p = IDMParams(noise=0.0, s0=0.0)
    assert (p.noise, p.s0) == (0.0, 0.0)
    assert equilibrium_gap(0.0, p) == 0.0
