"""Fuel-rate fits and mpg (microsim/energy.py, microsim/metrics.py) against docs/model.md sections 7 and 8."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from microsim import energy
from microsim.energy import MODELS, fuel_rate, mpg

V1, V2, SEDAN = "rav4_2019_v1", "rav4_2019_v2", "midsize_sedan_v1"
BETA0_V1 = 0.19446296304000468   # RAV4 v1 floor, at all speeds [g/s]
BETA0_V2 = 0.013111753095302022  # RAV4 v2 floor, only when v <= 5.98 m/s [g/s]


def test_model_names():
    assert MODELS == (V1, V2, SEDAN)


# ---- hand-computed points -------------------------------------------------------------------
#   f = C0 + C1 v + C2 v^2 + C3 v^3 + p0 a + p1 a v + p2 a v^2 + q0 a+^2 + q1 a+^2 v   (C2 = q0 = 0 in all three)

def test_rav4_v1_hand_values():
    # v = 10, a = 1:
    #   C0            = 0.2451048741649357
    #   C1 v   = 0.0038917402957447927 * 10   = 0.038917402957447927
    #   C3 v^3 = 3.300502213720286e-05 * 1000 = 0.03300502213720286
    #   p0 a          = 0.014702037699569862
    #   p1 a v = 0.05120281741913924 * 10     = 0.5120281741913924
    #   p2 a v^2 = 0.0018737840688257043 * 100 = 0.18737840688257043
    #   q1 a+^2 v = 0.018538661491841867 * 10 = 0.18538661491841867
    #   sum = 1.2165225329515379 (above the floor 0.1945)
    assert fuel_rate(V1, 10.0, 1.0) == pytest.approx(1.2165225329515379, abs=1e-12)
    # v = 25, a = 0: 0.2451048741649357 + 0.0972935073936198 + 3.300502213720286e-05 * 15625 (= 0.5157034708937947)
    #   = 0.8581018524523502
    assert fuel_rate(V1, 25.0, 0.0) == pytest.approx(0.8581018524523502, abs=1e-12)
    # v = 0, a = 0: C0 = 0.2451048741649357 > beta0, so no floor
    assert fuel_rate(V1, 0.0, 0.0) == pytest.approx(0.2451048741649357, abs=1e-12)


def test_rav4_v2_hand_values():
    # v = 10, a = 1:
    #   C0 = 0.14631964767035743;  C1 v = 0.12179045946260292;  C3 v^3 = 0.027432588728174234
    #   p0 a = 0.04553801347643801;  p1 a v = 0.47436831067050676;  p2 a v^2 = 0.18022443124799303
    #   q1 a+^2 v = 0.2609037187916979
    #   sum = 1.2565771700477701
    assert fuel_rate(V2, 10.0, 1.0) == pytest.approx(1.2565771700477701, abs=1e-12)
    # v = 15, a = 0.5:
    #   0.14631964767035743 + 0.012179045946260292*15 (0.18268568919390438) + 2.7432588728174234e-05*3375
    #   (0.092584986957588) + 0.5*0.04553801347643801 (0.022769006738219005) + 0.5*15*0.047436831067050676
    #   (0.3557762330028801) + 0.5*225*0.0018022443124799303 (0.20275248515399216)
    #   + 0.25*15*0.02609037187916979 (0.09783889454688671)  = 1.1007269432638278
    assert fuel_rate(V2, 15.0, 0.5) == pytest.approx(1.1007269432638278, abs=1e-12)
    # v = 25, a = 0: 0.14631964767035743 + 0.3044761486565073 + 0.42863419887772242 = 0.8794299952045872
    assert fuel_rate(V2, 25.0, 0.0) == pytest.approx(0.8794299952045872, abs=1e-12)


def test_midsize_sedan_hand_values():
    # v = 10, a = 1:
    #   C0 = 0.26765108208781063;  C1 v = 0.12474568173697364;  C3 v^3 = 0.02863176152397707
    #   p0 a = 0.024237042640865628;  p1 a v = 0.6237034371868556;  p2 a v^2 = 0.19643226534758955
    #   q1 a+^2 v = 0.1889090942571041
    #   sum = 1.4543103647811764
    assert fuel_rate(SEDAN, 10.0, 1.0) == pytest.approx(1.4543103647811764, abs=1e-12)
    # v = 15, a = 0.5: 0.26765108208781063 + 0.18711852260546047 + 0.09663219514342261 + 0.012118521320432814
    #   + 0.4677775778901417 + 0.22098629851603824 + 0.07084091034641403 = 1.3231251079097204
    assert fuel_rate(SEDAN, 15.0, 0.5) == pytest.approx(1.3231251079097204, abs=1e-12)


def test_rav4_v2_fuel_cut_when_braking_at_speed():
    # v = 20, a = -3: 0.14631964767035743 + 0.24358091892520584 + 0.21946070982539387
    #   - 3*(0.04553801347643801 + 0.9487366213410135 + 0.7208977249919721) = 0.60936 - 5.14552 = -4.5361558
    #   v > 5.98: no floor, the rate is clipped at 0 (fuel cut)
    assert fuel_rate(V2, 20.0, -3.0) == 0.0
    assert fuel_rate(V2, 5.99, -4.5) == 0.0
    # v = 5, a = -3: 0.14631964767035743 + 0.06089522973130146 + 0.0034290735910217792
    #   - 3*(0.04553801347643801 + 0.23718415533525338 + 0.04505610781199826) = 0.21064 - 0.98333 = -0.7726909
    #   v <= 5.98: the floor beta0 applies
    assert fuel_rate(V2, 5.0, -3.0) == BETA0_V2
    assert fuel_rate(V2, 5.98, -4.5) == BETA0_V2
    assert fuel_rate(V2, 0.0, -4.5) == BETA0_V2


def test_rav4_v1_floor_at_all_speeds():
    # v = 20, a = -3: 0.2451048741649357 + 0.07783480591489586 + 0.26404017709762284
    #   - 3*(0.014702037699569862 + 1.0240563483827848 + 0.7495136275302817) = -4.7778362 -> beta0
    for v in (0.0, 5.0, 5.98, 6.0, 20.0, 35.0):
        assert fuel_rate(V1, v, -4.5) == BETA0_V1
    assert fuel_rate(V1, 20.0, -3.0) == BETA0_V1


def test_midsize_sedan_floor_is_zero():
    # v = 20, a = -3: -5.4259224 -> 0 ; v = 5, a = -3: -0.8219876 -> 0
    assert fuel_rate(SEDAN, 20.0, -3.0) == 0.0
    assert fuel_rate(SEDAN, 5.0, -3.0) == 0.0


def test_floor_does_not_raise_positive_rates():
    # the floors are lower bounds, never added on top
    assert fuel_rate(V2, 3.0, 0.0) == pytest.approx(0.14631964767035743 + 0.036537137838780876
                                                   + 2.7432588728174234e-05 * 27, abs=1e-12)


# ---- array handling and errors --------------------------------------------------------------

def test_scalar_inputs_give_float():
    assert type(fuel_rate(V2, 10.0, 0.0)) is float
    assert type(fuel_rate(V2, 10, 0)) is float
    assert type(fuel_rate(V2, np.float64(10.0), np.float32(0.0))) is float


@pytest.mark.parametrize("model", MODELS)
def test_array_inputs_broadcast(model):
    v = np.array([0.0, 4.0, 5.98, 6.0, 12.0, 30.0])
    a = np.array([-4.5, -1.0, 0.0, 0.7, 2.6])
    out = fuel_rate(model, v[:, None], a[None, :])
    assert out.shape == (6, 5)
    want = np.array([[fuel_rate(model, float(vi), float(ai)) for ai in a] for vi in v])
    np.testing.assert_array_equal(out, want)
    # scalar with array, both ways round
    np.testing.assert_array_equal(fuel_rate(model, v, 0.5), want_col(model, v, 0.5))
    np.testing.assert_array_equal(fuel_rate(model, 12.0, a), out[4])
    # non-contiguous views and lists
    np.testing.assert_array_equal(fuel_rate(model, v[::2], a[:3]), np.diag(out[::2, :3]))
    np.testing.assert_array_equal(fuel_rate(model, list(v), 0.5), want_col(model, v, 0.5))


def want_col(model, v, a):
    return np.array([fuel_rate(model, float(x), a) for x in v])


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        fuel_rate(V2, np.zeros(3), np.zeros(4))


def test_unknown_model_raises():
    with pytest.raises(ValueError, match="prius"):
        fuel_rate("prius", 10.0, 0.0)


def test_input_arrays_untouched():
    v = np.array([10.0, 20.0])
    a = np.array([-5.0, 1.0])
    fuel_rate(V2, v, a)
    np.testing.assert_array_equal(v, [10.0, 20.0])
    np.testing.assert_array_equal(a, [-5.0, 1.0])


# ---- properties -----------------------------------------------------------------------------

@given(model=st.sampled_from(MODELS), v=st.floats(0.0, 40.0), a1=st.floats(-4.5, 3.0), a2=st.floats(-4.5, 3.0))
def test_finite_and_non_decreasing_in_acceleration(model, v, a1, a2):
    lo, hi = min(a1, a2), max(a1, a2)
    f_lo, f_hi = fuel_rate(model, v, lo), fuel_rate(model, v, hi)
    assert math.isfinite(f_lo) and math.isfinite(f_hi)
    assert 0.0 <= f_lo <= f_hi


@given(model=st.sampled_from(MODELS), v1=st.floats(0.0, 40.0), v2=st.floats(0.0, 40.0))
def test_cruise_rate_increasing_in_speed(model, v1, v2):
    lo, hi = min(v1, v2), max(v1, v2)
    assert fuel_rate(model, lo, 0.0) <= fuel_rate(model, hi, 0.0)


# ---- mpg ------------------------------------------------------------------------------------

@pytest.mark.parametrize("v", [20.0, 22.5, 25.0, 27.5, 30.0])
def test_rav4_v2_steady_speed_mpg_in_published_range(v):
    # docs/model.md section 8: a RAV4-class car at a steady 20..30 m/s comes out at roughly 40..60 mpg
    T = 100.0
    grams = fuel_rate(V2, v, 0.0) * T
    m = mpg(v * T, grams, "rav4")
    assert 40.0 <= m <= 60.0
    assert mpg(v * T, grams, "rav4") == pytest.approx(m, rel=1e-15)


def test_constant_speed_trajectory_mpg_by_hand():
    # 600 s at 25 m/s, RAV4 v2, gasoline factor 1.268 gal/h per g/s:
    #   distance = 25 * 600 = 15000 m = 15000 / 1609.344 mi = 9.32056788356 mi
    #   fuel rate f(25, 0) = 0.8794299952045872 g/s -> * 600 s = 527.657997122752 g
    #   gallons = 527.657997122752 * 1.268 / 3600 = 0.185852872320 gal
    #   mpg = 9.32056788356 / 0.185852872320 = 50.1502493193
    v, T = 25.0, 600.0
    f = fuel_rate(V2, v, 0.0)
    assert f == pytest.approx(0.8794299952045872, abs=1e-12)
    hand = v * 3600.0 / (1609.344 * 1.268 * 0.8794299952045872)
    assert hand == pytest.approx(9.32056788356 / 0.185852872320, rel=1e-11)
    assert hand == pytest.approx(50.1502493193, abs=1e-9)
    assert mpg(v * T, f * T, "rav4") == pytest.approx(hand, rel=1e-12)
    assert mpg(v * T, f * T, "rav4") == pytest.approx(hand, rel=1e-12)
    # the same trajectory summed step by step (dt = 0.4) gives the same number
    steps = int(T / 0.4)
    dist = sum(v * 0.4 for _ in range(steps))
    fuel = sum(fuel_rate(V2, v, 0.0) * 0.4 for _ in range(steps))
    assert mpg(dist, fuel, "rav4") == pytest.approx(hand, rel=1e-12)


def test_paper_code_setup_uses_diesel_factor():
    # same trajectory, factor 1.119: mpg scales by 1.268/1.119
    d, g = 15000.0, 527.657997122752
    assert mpg(d, g, "paper-code") == pytest.approx(mpg(d, g, "rav4") * 1.268 / 1.119, rel=1e-12)
    assert energy.gallons(3600.0, "rav4") == pytest.approx(1.268, rel=1e-15)
    assert energy.gallons(3600.0, "paper-code") == pytest.approx(1.119, rel=1e-15)


def test_mpg_without_fuel_is_nan():
    assert math.isnan(mpg(1000.0, 0.0, "rav4"))
    assert math.isnan(mpg(1000.0, 0.0))


def test_setups_name_their_models():
    assert energy.SETUPS["rav4"][:2] == (energy.RAV4_V2, energy.RAV4_V2)
    assert energy.SETUPS["paper-code"][:2] == (energy.MIDSIZE_SEDAN_V1, energy.RAV4_V1)
    models, gal_per_g = energy.setup_arrays()
    assert models.shape == (len(energy.SETUP_NAMES), 2)
    np.testing.assert_allclose(gal_per_g, [energy.SETUPS[n][2] / 3600.0 for n in energy.SETUP_NAMES], rtol=1e-15)
