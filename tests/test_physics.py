"""Physical facts the simulator must reproduce (docs/model.md sections 1, 4 and 8)."""
import numpy as np
import pytest

from controllers.idm import equilibrium_gap, equilibrium_speed
from microsim.config import IDMParams
from microsim import scenarios
from microsim.simulate import simulate


def test_noise_free_ring_settles_at_the_equilibrium_speed():
    cfg = scenarios.get("ring", {"idm.noise": 0, "sim.warmup": 600, "sim.horizon": 60})
    m = simulate(cfg).metrics[0]
    gap = cfg.ring.length / cfg.ring.vehicles - cfg.vehicle.length
    v_e = equilibrium_speed(gap, cfg.idm)
    # the ring starts at rest with uniform spacing, so it relaxes to the uniform equilibrium
    assert m["mean_speed"] == pytest.approx(v_e, abs=1e-6)
    assert m["speed_std"] < 1e-4
    assert equilibrium_gap(m["mean_speed"], cfg.idm) == pytest.approx(gap, rel=1e-6)


@pytest.mark.parametrize("vehicles,length", [(10, 200.0), (40, 600.0)])
def test_noise_free_ring_equilibrium_other_densities(vehicles, length):
    # unstable densities need a long time for rounding noise to grow; stable ones settle
    cfg = scenarios.get("ring", {"idm.noise": 0, "ring.vehicles": vehicles, "ring.length": length,
                                 "sim.warmup": 900, "sim.horizon": 60})
    m = simulate(cfg).metrics[0]
    v_e = equilibrium_speed(length / vehicles - 5.0, IDMParams())
    assert m["mean_speed"] == pytest.approx(v_e, rel=1e-4)


def test_paper_ring_develops_stop_and_go_waves():
    cfg = scenarios.get("ring")  # 22 vehicles, 260 m, noise 0.3
    res = simulate(cfg, record=True)
    m = res.metrics[0]
    tr = res.trajectories[0]
    v = tr.v[tr.lane >= 0]
    assert m["speed_std"] > 2.0
    assert v.min() < 0.5, "waves should bring vehicles to a near or full stop"
    assert v.max() > 8.0
    assert m["collisions"] == 0


def _speed_profile(x, v, length, bins):
    """Speed along a ring on a regular grid, by periodic linear interpolation between vehicles."""
    order = np.argsort(x)
    xs, vs = x[order], v[order]
    xs = np.concatenate([xs[-1:] - length, xs, xs[:1] + length])
    vs = np.concatenate([vs[-1:], vs, vs[:1]])
    return np.interp(np.arange(bins) * length / bins, xs, vs)


def test_stop_and_go_waves_travel_upstream_on_the_ring():
    cfg = scenarios.get("ring")
    tr = simulate(cfg, record=True).trajectories[0]
    L, bins, lag = cfg.ring.length, 260, 25  # 1 m bins; lag of 25 frames = 10 s
    prof = np.array([_speed_profile(tr.x[f], tr.v[f], L, bins) for f in range(len(tr.t))])
    prof -= prof.mean(axis=1, keepdims=True)
    # circular cross-correlation of each profile with the one 10 s later, averaged over the window
    spec = np.fft.rfft(prof[:-lag], axis=1).conj() * np.fft.rfft(prof[lag:], axis=1)
    corr = np.fft.irfft(spec.mean(axis=0), n=bins)
    shift = int(np.argmax(corr))
    shift = shift - bins if shift > bins // 2 else shift
    speed = shift * (L / bins) / (lag * (tr.t[1] - tr.t[0]))
    print(f"ring wave speed {speed:.2f} m/s")
    assert -7.0 < speed < -2.5, f"waves should travel upstream at about 10-25 km/h, got {speed * 3.6:.1f} km/h"


def _highway(u, rate=2100.0, lanes=1, warmup=1200.0):
    return scenarios.get("highway-1lane", {"road.end_speed": u, "inflow.rate": rate, "road.lanes": lanes,
                                           "sim.warmup": warmup, "sim.horizon": 600.0})


def test_queue_builds_and_outflow_settles_at_the_slow_segment_capacity():
    res = simulate([_highway(5.0, 2100.0), _highway(5.0, 2500.0)])
    a, b = res.metrics
    idm = IDMParams()
    q_max = 3600.0 * 5.0 / (equilibrium_gap(5.0, idm) + 5.0)  # equilibrium flow at the end speed [veh/h]
    for m in (a, b):
        assert m["vehicles_waiting"] > 0, "demand above capacity must queue upstream of the entry"
        assert 0.6 * q_max < m["outflow_vph_per_lane"] < q_max
        assert m["outflow_vph_per_lane"] < 2100.0
    # saturated: more demand does not give more outflow
    assert b["outflow_vph_per_lane"] == pytest.approx(a["outflow_vph_per_lane"], rel=0.05)


def test_higher_end_speed_gives_higher_outflow():
    ms = simulate([_highway(u) for u in (5.0, 6.0, 7.0)]).metrics
    q = [m["outflow_vph_per_lane"] for m in ms]
    assert q[0] < q[1] < q[2]


def test_baseline_i210_shows_stop_and_go_waves_in_the_section():
    res = simulate(scenarios.get("i210"), record=True)
    m = res.metrics[0]
    tr = res.trajectories[0]
    sel = (tr.lane >= 0) & (tr.x >= 600.0) & (tr.x < 2109.0)
    v = tr.v[sel]
    assert m["collisions"] == 0
    assert m["speed_std"] > 2.0
    assert (v < 1.0).mean() > 0.05, "stopped phases"
    assert (v > 8.0).mean() > 0.05, "and the moving phases between them"
    assert m["vehicles_final"] > 500 and m["vehicles_waiting"] > 0
