"""Smoke test of benchmarks/sumo_twin.py: a --quick run writes every row it promises, with finite
metrics and the twin's physical checks met, on the straight road and on the roads of segments;
the SUMO scenario of a road of segments (one edge a segment, lanes connected by road index, the
lane ends, the on-ramp's flow) and the straight road's files as they were; without libsumo it
skips with the reason."""
import importlib.util
import json
import math
import sys

import numpy as np
import pytest

import xml.etree.ElementTree as ET

from benchmarks import sumo, sumo_twin
from microsim import scenarios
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
    for line in ("SUMO twin (LC2013", "SUMO twin checks", "Networks:"):
        assert line in text
    comparison, checks = [[line for line in table.splitlines() if line.startswith("i210 q")]
                          for table in text.split("\n\n")[1:3]]
    assert len([line for line in comparison if f" {TWIN} " in line]) == len(CELLS) * len(sumo_twin.METHODS)
    assert len(comparison) == len(want) and len(checks) == len(CELLS) * len(sumo_twin.METHODS)
    assert d["flags"] == ["--cells", ",".join(f"{q:g}:{u:g}" for q, u in CELLS)]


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


# ---- roads of segments ----------------------------------------------------------------------

NETWORKS = ("merge", "lane-drop")


def test_sumo_twin_networks_quick(tmp_path):
    """merge and lane-drop, two seeds, with and without the speed factor, beside microsim: every row,
    vehicles conserved, no collision, every commanded speed applied, and the networks summary."""
    reason = _libsumo_reason()
    if reason:
        pytest.skip(reason)
    out = tmp_path / "bench"
    flags = ["--preset", ",".join(NETWORKS), "--seeds", "0,1", "--speed-factor"]
    sumo_twin.main(["--quick", "--out", str(out), *flags])
    d = json.loads((out / "sumo_twin.json").read_text())
    assert d["flags"] == flags and d["presets"] == list(NETWORKS) and d["seeds"] == [0, 1]
    sims = (TWIN, sumo_twin.TWIN_SF, "microsim")   # no approach variant: these roads have no slow segment
    want = {(p, p, m, s, seed) for p in NETWORKS for m, _ in sumo_twin.METHODS for s in sims for seed in (0, 1)}
    got = {(r["preset"], r["cell"], r["method"], r["simulator"], r["seed"]) for r in d["rows"]}
    assert got == want, (got ^ want, d.get("microsim_errors"))
    for r in d["rows"]:
        assert r["conserved"] is True, r
        assert _finite(r["outflow_vph_per_lane"]) and r["outflow_vph_per_lane"] > 0, r
        assert _finite(r["lane_changes_per_km_h"]) and r["collisions"] == 0, r
        if r["simulator"] != "microsim":
            assert r["sumo_overrides"] == 0 and r["collisions_warmup"] == 0, r
            # the outer lanes of the lane drop end at 550 m: their vehicles change to go on
            assert r["preset"] != "lane-drop" or r["lane_changes"] > 0, r
    # each edge's lane use, the twin's every run and microsim's first seed, one row an edge and a column a lane
    for r in (r for r in d["rows"] if r["simulator"] != "microsim" or r["seed"] == 0):
        u, road = r["lane_use"], scenarios.get(r["preset"]).road
        assert u["edges"] == [e.id for e in sumo.road_edges(road)]
        assert np.shape(u["vehicles"]) == (len(u["edges"]), road.lanes) and sum(map(sum, u["vehicles"])) > 0
    assert {(e["preset"], e["method"]) for e in d["networks"]} == {(p, m) for p in NETWORKS
                                                                   for m, _ in sumo_twin.METHODS}
    for e in d["networks"]:
        assert set(e["stats"]) == set(sims) and e["seeds"] == [0, 1]
        for key in ("twin_vs_microsim", "speed_factor_vs_twin"):
            c = e[key]["outflow_vph_per_lane"]
            assert _finite(c["diff"]) and _finite(c["spread"]) and c["beyond"] is (abs(c["diff"]) > c["spread"] + 1e-6)
    text = (out / "sumo_twin.txt").read_text()
    assert "Networks:" in text and "Lane use, seed 0:" in text


def test_straight_road_files_are_as_before():
    """The straight road stays two edges, main and slow, with netconvert's own connections, and its
    routes file is byte for byte what the twin wrote before roads of segments."""
    cfg = scenarios.get("i210")
    edges = sumo.road_edges(cfg.road)
    assert [(e.id, e.start, e.end, e.limit, e.lanes, e.first) for e in edges] == [
        ("main", 0.0, 2109.0, 30.0, 5, 0), ("slow", 2109.0, 2209.0, 5.0, 5, 0)]
    flows = "".join(f'    <flow id="lane{l}" type="human" route="road" begin="{b}" end="4200" period="1.714285714" '
                    f'departLane="{l}" departPos="0" departSpeed="25.5"/>\n'
                    for l, b in enumerate(("0.1714285714", "0.5142857143", "0.8571428571", "1.2", "1.542857143")))
    assert sumo.routes_xml(cfg, edges, 4200.0) == (
        '<routes>\n    <vType id="human" vClass="passenger" carFollowModel="IDM" laneChangeModel="LC2013" '
        'accel="1.3" decel="2" emergencyDecel="9" tau="1" minGap="2" delta="4" stepping="0.4" length="5" '
        'maxSpeed="30" speedFactor="1" speedDev="0" sigma="0" collisionMinGapFactor="0"/>\n'
        '    <route id="road" edges="main slow"/>\n' + flows + "</routes>\n")
    assert 'speedFactor="normc(1,0.1,0.2,2)" sigma' in sumo.routes_xml(cfg, edges, 4200.0, sumo.SPEED_FACTOR_FLOW)


def test_segments_become_edges_connected_by_road_index():
    """i210-network: eight edges at the segments' running sums; a lane keeps its road index across
    edges (SUMO's index is the road's minus the edge's first), lane 0 of the auxiliary edges ends
    with them, and the 6-lane slow edge's lane 0 starts unconnected."""
    road = scenarios.get("i210-network").road
    edges = sumo.road_edges(road)
    lay = road.layout()
    assert [e.id for e in edges] == [f"seg{k}" for k in range(8)]
    assert edges[0].start == 0.0 and edges[-1].end == lay.length
    assert all(a.end == b.start for a, b in zip(edges, edges[1:]))
    assert [e.first for e in edges] == [1, 1, 1, 0, 1, 0, 1, 0] and [e.lanes for e in edges] == [5, 5, 5, 6, 5, 6, 5, 6]
    assert edges[-1].limit == road.end_speed and edges[0].limit == 30.0 and edges[1].limit == 29.06
    links = sumo.lane_links(edges)
    # into an auxiliary edge: the road's lanes 1..5 are SUMO's 0..4 before and 1..5 on it; its lane 0 gets none
    assert [(i, j) for a, i, b, j in links if (a, b) == ("seg2", "seg3")] == [(k, k + 1) for k in range(5)]
    assert [(i, j) for a, i, b, j in links if (a, b) == ("seg3", "seg4")] == [(k + 1, k) for k in range(5)]
    ends = sumo.lane_ends(road, edges)
    assert ends["seg3"][0] == edges[3].end and ends["seg5"][0] == edges[5].end
    assert all(e == math.inf for k in ("seg0", "seg7") for e in ends[k])
    # lane drop: lanes 0 and 3 end at 550 m, lane 2 at 830 m; merge: the ramp's lane ends at the merge point
    drop = scenarios.get("lane-drop").road
    assert sumo.lane_ends(drop, sumo.road_edges(drop))["seg0"] == (550.0, math.inf, 830.0, 550.0)
    merge = scenarios.get("merge")
    medges = sumo.road_edges(merge.road)
    assert [e.ramp for e in medges] == [0.0, 100.0, 0.0]
    routes = sumo.routes_xml(merge, medges, 1050.0)
    assert '<route id="ramp1" edges="seg1 seg2"/>' in routes
    assert ('<flow id="ramp1" type="human" route="ramp1" begin="18" end="1050" period="36" departLane="0" '
            'departPos="0" departSpeed="7.5"/>') in routes
    assert '<flow id="lane1" type="human" route="road" begin="0.9" end="1050" period="1.8" departLane="0"' in routes


def test_netconvert_builds_exactly_the_connections(tmp_path):
    reason = _libsumo_reason()
    if reason:
        pytest.skip(reason)
    cfg = scenarios.get("lane-drop")
    scen = sumo.sumo_scenario(cfg, tmp_path, sumo.find_sumo())
    built = {(c.get("from"), int(c.get("fromLane")), c.get("to"), int(c.get("toLane")))
             for c in ET.parse(scen.net).getroot().iter("connection")}
    assert built == {("seg0", 1, "seg1", 0), ("seg0", 2, "seg1", 1), ("seg1", 0, "seg2", 0)}
    assert scen.first == {"seg0": 0, "seg1": 1, "seg2": 1} and scen.slow is None


def test_no_lane_change_is_refused_where_lanes_end(capsys):
    with pytest.raises(SystemExit) as e:
        sumo_twin.main(["--quick", "--preset", "merge", "--no-lane-change"])
    assert e.value.code == 2 and "merge" in capsys.readouterr().err


def test_plan_flags_round_trip():
    flags = ["--preset", "i210-network,lane-drop", "--cells", "2100:5", "--seeds", "0,1", "--speed-factor"]
    ap = sumo_twin._parser()
    plan = sumo_twin.make_plan(ap.parse_args(flags), ap)
    assert plan.flags() == flags
    cases = plan.cases()
    assert [(c.preset, c.name, c.warmup, c.horizon) for c in cases] == [
        ("i210-network", "q2100 u5", 3600.0, sumo_twin.DEFAULT_HORIZON), ("lane-drop", "lane-drop", 300.0, 750.0)]
