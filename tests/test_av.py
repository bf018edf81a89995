"""AVs: placement and share, where the expert acts, and the ring check of Stern et al. (2018)."""
import numpy as np
import pytest

from builders import compute_accelerations, highway_state
from controllers.follower_stopper import command_speed
from microsim import scenarios
from microsim.kernels.longitudinal import human_accel
from microsim.params import read
from microsim.simulate import simulate


def _i210(**ov):
    base = {"road.lanes": 3, "sim.warmup": 900, "sim.horizon": 0.4, "av.controller": "expert"}
    base.update(ov)
    return scenarios.get("i210", base)


@pytest.mark.parametrize("pen", [0.05, 0.1, 0.25])
def test_every_nth_vehicle_upstream_of_the_slow_segment_becomes_an_av(pen):
    cfg = _i210(**{"av.penetration": pen})
    st = simulate(cfg).state  # one step past the end of warm-up: placement has happened
    slow = cfg.road.slow_start
    for lane in range(cfg.road.lanes):
        idx = st.order[0, lane, :st.count[0, lane]]
        up = idx[st.x[0, idx] < slow]
        n_av = int(st.is_av[0, up].sum())
        assert abs(n_av - pen * len(up)) <= 1.5, (lane, n_av, len(up))
        # evenly spread: consecutive AVs are about 1/p vehicles apart
        pos = np.nonzero(st.is_av[0, up])[0]
        if len(pos) > 2:
            assert np.all(np.abs(np.diff(pos) - 1 / pen) <= 1.0)


def test_inflow_carries_the_av_share():
    cfg = _i210(**{"sim.horizon": 600, "av.penetration": 0.1})
    m = simulate(cfg).metrics[0]
    assert m["av_share"] == pytest.approx(0.1, abs=0.015)


def test_baseline_converts_no_vehicle():
    st = simulate(_i210(**{"av.controller": "idm"})).state
    assert not st.is_av.any()


def test_expert_acts_only_in_the_control_range():
    cfg = scenarios.get("i210", {"road.lanes": 1, "idm.noise": 0.0, "av.controller": "expert"})
    # AVs in the entry zone, in the section, and in the slow segment, each behind a leader 30 m ahead
    xs = [300.0, 1200.0, cfg.road.slow_start + 30.0]
    veh = []
    for x in xs:
        veh += [(0, x, 10.0, True), (0, x + 35.0, 8.0, False)]
    st, wk, P = highway_state(cfg, veh)
    p = compute_accelerations(st, wk, P, 1)
    for x in xs:
        i = int(np.nonzero(st.active[0] & (st.x[0] == x))[0][0])
        human = human_accel(p, x, 10.0, True, 8.0, 30.0)
        if cfg.road.entry_length <= x < cfg.road.slow_start:
            v_cmd = command_speed(30.0, 10.0, 8.0, cfg.road.end_speed, c=cfg.av.fs.c)
            expected = min(max((v_cmd - 10.0) / cfg.sim.dt, -1.0), 1.0)
            assert wk.a_cmd[0, i] == pytest.approx(min(expected, wk.cap[0, i]))
            assert wk.a_cmd[0, i] != pytest.approx(human)
        else:
            assert wk.a_cmd[0, i] == pytest.approx(human), f"outside the control range at {x} m the AV drives as a human"


def test_one_follower_stopper_removes_the_ring_waves():
    """Stern et al. (2018): one AV running a Follower Stopper near the equilibrium speed dissipates
    the waves of the 22-vehicle ring; speed variance drops by far more than half, fuel by up to 40 %."""
    base = simulate(scenarios.get("ring")).metrics[0]
    fs = simulate(scenarios.get("ring", {"av.controller": "fs", "av.penetration": 1 / 22, "av.u": 4.0,
                                         "av.fs.c": 0.0})).metrics[0]
    assert fs["av_share"] == pytest.approx(1 / 22)
    assert fs["speed_std"] < 0.5 * base["speed_std"]
    assert fs["mpg"] > 1.3 * base["mpg"]
    assert fs["collisions"] == 0
