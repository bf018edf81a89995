"""Smoke test of benchmarks/sumo_twin.py: a --quick run writes every row it promises, with finite
metrics and the twin's physical checks met; without libsumo it skips with the reason."""
import importlib.util
import json
import math
import sys

import numpy as np
import pytest

from benchmarks import sumo, sumo_twin
from microsim.config import FollowerStopperParams
from microsim.params import APPROACH_ZONE

pytestmark = pytest.mark.slow  # make test-fast skips this file

TWIN = "SUMO twin"
FINITE_KEYS = ("outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed", "accel_abs_mean_paper",
               "accel_abs_mean", "mpg", "lane_changes_per_vkm", "distance_m")
COUNT_KEYS = ("vehicles_final", "vehicles_waiting")


def _libsumo_reason():
    """None when libsumo and netconvert are usable, else why not."""
    if importlib.util.find_spec("libsumo") is None:
        return f"libsumo is not installed ({sumo.INSTALL_HINT})"
    return sumo.find_sumo().lib_skip


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSIM_CACHE", str(tmp_path / "cache"))


def _finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# two cells, so that the second libsumo session starts after the first closed (libsumo keeps
# the last results of the vehicles of a closed session)
CELLS = ((1000.0, 5.0), (1200.0, 6.0))


def test_sumo_twin_quick(tmp_path):
    reason = _libsumo_reason()
    if reason:
        print(f"sumo_twin needs SUMO: {reason}")
        pytest.skip(reason)
    out = tmp_path / "bench"
    sumo_twin.main(["--quick", "--out", str(out), "--cells", ",".join(f"{q:g}:{u:g}" for q, u in CELLS)])
    d = json.loads((out / "sumo_twin.json").read_text())
    text = (out / "sumo_twin.txt").read_text()
    assert d["benchmark"] == "sumo_twin" and d["quick"] is True and "skipped" not in d
    assert d["warmup_s"] == sumo_twin.QUICK["warmup"] and d["horizon_s"] == sumo_twin.QUICK["horizon"]
    labels = [TWIN] + [label for label, _ in sumo_twin.microsim_variants(True)]
    want = {(f"q{q:g} u{u:g}", m, s) for q, u in CELLS for m, _ in sumo_twin.METHODS for s in labels}
    got = {(r["cell"], r["method"], r["simulator"]) for r in d["rows"]}
    assert got == want and len(d["rows"]) == len(want)
    # the settings report the model's own constants
    fs, st = FollowerStopperParams(), d["settings"]
    assert (st["fs_gap_recovery"], st["fs_amax"], st["approach_zone_m"]) == (fs.c, fs.a_max, APPROACH_ZONE)
    for r in d["rows"]:
        for k in FINITE_KEYS + COUNT_KEYS:
            assert _finite(r[k]), (r["simulator"], r["method"], k, r[k])
        assert r["outflow_vph_per_lane"] > 0 and r["mean_speed"] > 0 and r["vehicles_final"] > 0
    for r in (r for r in d["rows"] if r["simulator"] == TWIN):
        # SUMO applied every commanded speed (speed mode 32 imposes nothing of its own), nobody
        # collided, and no vehicle on the slow edge ran above max(end speed, v - 4.5 dt)
        assert r["sumo_overrides"] == 0 and r["slow_limit_violations"] == 0, r
        assert r["collisions"] == 0 and r["collisions_warmup"] == 0, r
        assert _finite(r["mpg_segments"]) and r["mpg_segments_recorded"] > 0
        if r["method"] == "expert":
            assert r["avs_placed"] > 0 and 0.0 < r["av_share"] < 0.2
        else:
            assert r["avs_total"] == 0 and r["av_share"] == 0.0
    for line in ("SUMO twin (LC2013", "SUMO twin checks"):
        assert line in text
    body = [line for line in text.splitlines() if line.startswith("q")]
    assert len([line for line in body if f" {TWIN} " in line]) == len(CELLS) * len(sumo_twin.METHODS)
    assert len(body) == len(want) + len(CELLS) * len(sumo_twin.METHODS)   # comparison rows, then check rows


def test_sumo_twin_reports_missing_sumo(tmp_path, monkeypatch, capsys):
    """With libsumo hidden, the twin prints what to install, writes the skip reason and returns."""
    monkeypatch.setitem(sys.modules, "libsumo", None)   # `import libsumo` now raises ImportError
    out = tmp_path / "bench"
    d = sumo_twin.main(["--quick", "--out", str(out)])
    printed = capsys.readouterr().out
    saved = json.loads((out / "sumo_twin.json").read_text())
    assert saved["skipped"] == d["skipped"] and "libsumo" in saved["skipped"]
    assert sumo.INSTALL_HINT in saved["skipped"]
    assert printed.count("SKIPPED sumo_twin") == 1 and sumo.INSTALL_HINT in printed
    assert "rows" not in saved


def test_failsafes_follow_flow_order():
    """obey_speed_limit, then safe_velocity, then the clip: each bites where it should."""
    drv = sumo_twin.Driving.of(sumo_twin.twin_config(2100, 5, 0, 10, 0))
    v = np.array([20.0, 4.0, 10.0, 10.0])
    limit = np.array([5.0, 5.0, 30.0, 30.0])
    has = np.array([False, False, True, True])
    gap = np.array([0.0, 0.0, 1.0, 200.0])
    v_lead = np.array([0.0, 0.0, 0.0, 10.0])
    v_safe = sumo_twin.safe_speed(v, has, gap, v_lead, drv.dt, drv.b_safe)
    acc, capped = sumo_twin.failsafes(np.array([1.0, 4.0, 1.0, 1.0]), v, limit, v_safe, drv)
    # over the limit: capped toward it at once, within the clip
    assert acc[0] == drv.a_min
    assert acc[1] == pytest.approx((5.0 - 4.0) / drv.dt)
    # 1 m behind a stopped leader at 10 m/s: the safe velocity asks for more than the clip gives
    assert capped[2] and acc[2] == drv.a_min
    # far behind: nothing bites
    assert not capped[3] and acc[3] == 1.0
    # the bound is the stop that fits: (v + v')dt/2 + v'^2/(2 b) + v' dt/2 = h + v_l^2/(2 b)
    vs = sumo_twin.safe_speed(np.array([10.0]), np.array([True]), np.array([30.0]), np.array([8.0]), drv.dt,
                              drv.b_safe)[0]
    b, dt = drv.b_safe, drv.dt
    assert (10.0 + vs) * dt / 2 + vs * vs / (2 * b) + vs * dt / 2 == pytest.approx(30.0 + 64.0 / (2 * b))


def test_stop_in_steps_fits_the_bound():
    """A stop from v in steps of dt at b (the last one partial, moving v dt/2 as SUMO's ballistic
    update does) never runs further than the v^2/(2b) + v dt/2 that safe_velocity allows for."""
    drv = sumo_twin.Driving.of(sumo_twin.twin_config(2100, 5, 0, 10, 0))
    b, dt = drv.b_safe, drv.dt
    for v in np.linspace(0.01, 30.0, 3000):
        dist, u = 0.0, v
        while u > 0.0:
            un = max(0.0, u - b * dt)
            dist += 0.5 * (u + un) * dt
            u = un
        assert dist <= v * v / (2 * b) + v * dt / 2 + 1e-12, v


def test_parse_cells():
    assert sumo_twin.parse_cells("2100:5, 1950:6.5") == ((2100.0, 5.0), (1950.0, 6.5))
    with pytest.raises(Exception, match="INFLOW:END_SPEED"):
        sumo_twin.parse_cells("2100")
