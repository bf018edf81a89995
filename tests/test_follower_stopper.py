"""Follower Stopper math (controllers/follower_stopper.py) against docs/model.md section 5."""
import math

import numpy as np

import pytest
from hypothesis import given, strategies as st

from controllers.follower_stopper import NO_LEADER_GAP, command_speed, fs_command_speed, track_speed
from microsim.config import FollowerStopperParams
from microsim.errors import ConfigError

P = FollowerStopperParams()

speeds = st.floats(0.0, 35.0, allow_nan=False)
desired = st.floats(0.0, 30.0, allow_nan=False)
gaps = st.floats(-5.0, 200.0, allow_nan=False)
gains = st.sampled_from([0.0, 0.001, 0.01])


def edges(v, v_lead, p=P):
    """(dx_1, dx_2, dx_3) from the formula: dx_k = dx_k0 + min(v_l - v, 0)^2 / (2 d_k)."""
    dv2 = min(v_lead - v, 0.0) ** 2
    return (p.dx10 + dv2 / (2 * p.d1), p.dx20 + dv2 / (2 * p.d2), p.dx30 + dv2 / (2 * p.d3))


def test_default_parameters():
    assert (P.dx10, P.dx20, P.dx30) == (4.5, 5.25, 6.0)
    assert (P.d1, P.d2, P.d3) == (1.5, 1.0, 0.5)
    assert (P.a_max, P.c) == (1.0, 0.001)
    assert NO_LEADER_GAP == 100.0


# ---- worked values --------------------------------------------------------------------------

def test_worked_values_closing_in():
    # v = 10, v_lead = 8, U = 10:  dv_minus = min(8 - 10, 0) = -2,  dv_minus^2 = 4
    #   dx_1 = 4.5 + 4/(2*1.5) = 4.5 + 4/3 = 35/6 = 5.8333...
    #   dx_2 = 5.25 + 4/(2*1.0) = 7.25
    #   dx_3 = 6.0 + 4/(2*0.5) = 10.0
    #   v_bar = min(max(8, 0), 10) = 8
    # gap = 5 <= dx_1                -> 0
    assert command_speed(5.0, 10.0, 8.0, 10.0) == 0.0
    # gap = 6 in band 2: 8 * (6 - 35/6) / (7.25 - 35/6) = 8 * (1/6) / (17/12) = 8 * 12/102 = 16/17
    assert command_speed(6.0, 10.0, 8.0, 10.0) == pytest.approx(16.0 / 17.0, abs=1e-12)
    # gap = 8 in band 3: 8 + (10 - 8) * (8 - 7.25) / (10 - 7.25) = 8 + 2 * 0.75/2.75 = 8 + 6/11
    assert command_speed(8.0, 10.0, 8.0, 10.0) == pytest.approx(8.0 + 6.0 / 11.0, abs=1e-12)
    # gap = 20 beyond dx_3, c = 0: U = 10;  c = 0.001: 10 + 0.001 * (20 - 10)^2 = 10.1
    assert command_speed(20.0, 10.0, 8.0, 10.0) == 10.0
    assert command_speed(20.0, 10.0, 8.0, 10.0, 0.001) == pytest.approx(10.1, abs=1e-12)


def test_worked_values_leader_faster():
    # v = 5, v_lead = 7, U = 10: dv_minus = 0, so dx = (4.5, 5.25, 6.0); v_bar = 7
    # gap = 5 in band 2: 7 * (5 - 4.5) / (5.25 - 4.5) = 7 * 0.5/0.75 = 14/3
    assert command_speed(5.0, 5.0, 7.0, 10.0) == pytest.approx(14.0 / 3.0, abs=1e-12)
    # gap = 5.5 in band 3: 7 + (10 - 7) * (5.5 - 5.25) / (6 - 5.25) = 7 + 3 * 1/3 = 8
    assert command_speed(5.5, 5.0, 7.0, 10.0) == pytest.approx(8.0, abs=1e-12)
    # no leader (h = 100, v_l = v): dv_minus = 0, gap recovery 10 + 0.001 * (100 - 6)^2 = 10 + 8.836 = 18.836
    assert command_speed(NO_LEADER_GAP, 5.0, 5.0, 10.0, 0.001) == pytest.approx(18.836, abs=1e-12)


def test_worked_value_leader_faster_than_u():
    # v = 4, v_lead = 12, U = 6: v_bar = min(12, 6) = 6, dx = (4.5, 5.25, 6.0)
    # gap = 4.8 in band 2: 6 * (4.8 - 4.5) / 0.75 = 6 * 0.4 = 2.4;  band 3 is flat at U = 6
    assert command_speed(4.8, 4.0, 12.0, 6.0) == pytest.approx(2.4, abs=1e-12)
    assert command_speed(5.6, 4.0, 12.0, 6.0) == pytest.approx(6.0, abs=1e-12)


def test_worked_values_track_speed():
    dt = 0.4
    # v_cmd = 8 + 6/11 = 8.5454..., v = 10: (8.5454 - 10)/0.4 = -3.636 -> clipped to -a_max = -1
    assert track_speed(8.0 + 6.0 / 11.0, 10.0, dt, P.a_max) == -1.0
    # v_cmd = 10.1, v = 10: 0.1/0.4 = 0.25, inside the bounds
    assert track_speed(10.1, 10.0, dt, P.a_max) == pytest.approx(0.25, abs=1e-12)
    # v_cmd = 18.836, v = 5: 13.836/0.4 = 34.59 -> clipped to +1
    assert track_speed(18.836, 5.0, dt, P.a_max) == 1.0


def test_command_speed_accepts_ints_and_matches_kernel():
    p = P
    got = command_speed(8, 10, 8, 10, 0)
    want = fs_command_speed(8.0, 10.0, 8.0, 10.0, 0.0, p.dx10, p.dx20, p.dx30, p.d1, p.d2, p.d3)
    assert isinstance(got, float) and got == want


# ---- properties -----------------------------------------------------------------------------

@given(v=speeds, v_lead=speeds, u=desired, c=gains)
def test_continuous_at_band_edges(v, v_lead, u, c):
    # largest slope near an edge: band 2 v_bar/(dx2 - dx1), band 3 (U - v_bar)/(dx3 - dx2); both gaps >= 0.75 m
    slope = u / 0.75 + 1.0
    for edge in edges(v, v_lead):
        eps = 1e-9 * max(1.0, edge)
        below = command_speed(edge - eps, v, v_lead, u, c)
        at = command_speed(edge, v, v_lead, u, c)
        above = command_speed(edge + eps, v, v_lead, u, c)
        tol = 4 * slope * eps + 1e-12
        assert abs(above - below) <= tol
        assert abs(at - below) <= tol and abs(above - at) <= tol


@given(v=speeds, v_lead=speeds, u=desired)
def test_edge_values(v, v_lead, u):
    dx1, dx2, dx3 = edges(v, v_lead)
    v_bar = min(max(v_lead, 0.0), u)
    assert dx1 < dx2 < dx3
    assert command_speed(dx1, v, v_lead, u) == 0.0
    assert command_speed(dx2, v, v_lead, u) == pytest.approx(v_bar, abs=1e-12)
    assert command_speed(dx3, v, v_lead, u) == pytest.approx(u, abs=1e-12)


@given(gap=gaps, v=speeds, v_lead=speeds, u=desired)
def test_in_zero_u_without_gap_recovery(gap, v, v_lead, u):
    x = command_speed(gap, v, v_lead, u, 0.0)
    assert -1e-12 <= x <= u + 1e-12


@given(g1=gaps, g2=gaps, v=speeds, v_lead=speeds, u=desired, c=gains)
def test_non_decreasing_in_gap(g1, g2, v, v_lead, u, c):
    lo, hi = min(g1, g2), max(g1, g2)
    # 1e-12: v_bar + (U - v_bar)*1 may round one ulp above U at dx_3
    assert command_speed(lo, v, v_lead, u, c) <= command_speed(hi, v, v_lead, u, c) + 1e-12


@given(v=speeds, v_lead=speeds, u=desired, c=gains, frac=st.floats(0.0, 1.0), below=st.floats(0.0, 50.0))
def test_zero_inside_dx1(v, v_lead, u, c, frac, below):
    dx1 = edges(v, v_lead)[0]
    assert command_speed(dx1 * frac, v, v_lead, u, c) == 0.0
    assert command_speed(-below, v, v_lead, u, c) == 0.0


@given(v=speeds, v_lead=speeds, u=desired, c=st.floats(0.0, 0.01), extra=st.floats(1e-6, 200.0))
def test_gap_recovery_beyond_dx3(v, v_lead, u, c, extra):
    dx3 = edges(v, v_lead)[2]
    h = dx3 + extra
    assert command_speed(h, v, v_lead, u, c) == pytest.approx(u + c * (h - dx3) ** 2, rel=1e-12, abs=1e-12)


@given(v_cmd=st.floats(-10.0, 60.0), v=speeds, dt=st.floats(0.05, 2.0), a_max=st.floats(0.1, 5.0))
def test_track_speed_respects_a_max(v_cmd, v, dt, a_max):
    a = track_speed(v_cmd, v, dt, a_max)
    assert -a_max <= a <= a_max
    raw = (v_cmd - v) / dt
    if abs(raw) <= a_max:
        assert a == raw
    else:
        assert a == math.copysign(a_max, raw)


# ---- parameter validation -------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("dx10", -1.0), ("dx30", 150.0), ("d1", 0.0), ("d2", -1.0),
                                          ("d3", 25.0), ("a_max", 0.0), ("c", -0.001), ("c", 2.0),
                                          ("c", float("nan"))])
def test_params_reject_bad_values(field, value):
    """The parameter class names its own field; a scenario config adds the path the user typed."""
    from microsim import scenarios
    from microsim.overrides import apply_overrides
    with pytest.raises(ConfigError, match=rf"^{field}="):
        FollowerStopperParams(**{field: value})
    with pytest.raises(ConfigError, match=rf"^av\.fs\.{field}="):
        apply_overrides(scenarios.get("i210"), {f"av.fs.{field}": value})


@pytest.mark.parametrize("bands", [(6.0, 5.25, 6.0), (4.5, 4.5, 6.0), (4.5, 7.0, 6.0)])
def test_params_reject_unordered_bands(bands):
    dx10, dx20, dx30 = bands
    with pytest.raises(ConfigError, match=r"dx\d0=.*dx10 < dx20 < dx30"):
        FollowerStopperParams(dx10=dx10, dx20=dx20, dx30=dx30)


def test_unordered_band_error_names_the_dotted_key():
    from microsim import scenarios
    from microsim.overrides import apply_overrides
    with pytest.raises(ConfigError, match=r"^dx10=6.0 breaks"):
        FollowerStopperParams(dx10=6.0)
    with pytest.raises(ConfigError, match=r"^av\.fs\.dx10=6.0 breaks"):
        apply_overrides(scenarios.get("i210"), {"av.fs.dx10": 6.0})


def test_params_accept_original_controller():
    assert FollowerStopperParams(c=0.0).c == 0.0


def test_gap_recovery_closes_the_gap_the_original_keeps():
    """Paper Figure 3: after an error opens a gap, c = 0 keeps it and c = 0.001 closes it."""
    from imitation.gap_recovery import run

    t, gap0, *_ = run(0.0)
    t, gap1, *_ = run(0.001)
    opened = gap0.max()
    assert opened > 30.0
    assert gap0[-1] == pytest.approx(opened, abs=0.5)
    assert gap1[-1] < gap0[0] + 0.25 * (opened - gap0[0])
    assert np.all(np.diff(gap1[t > 60.0]) <= 1e-9), "recovery is monotone once the error is over"


def test_gap_recovery_cli_writes_the_figure(tmp_path):
    from imitation.cli import main

    assert main(["gap-recovery", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "gap_recovery.png").stat().st_size > 10_000
