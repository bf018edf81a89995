"""Roads of segments (microsim/geometry.py, docs/model.md section 4 "Road geometry"): the parser and the
layout against hand-worked values, the packed columns the kernels read, and every refusal through the
command line (one line naming the key, the value and what is allowed; exit status 2)."""
import math

import pytest

from microsim import geometry, scenarios
from microsim.cli.main import main
from microsim.errors import ConfigError
from microsim.geometry import GEO_IV, GEO_LANE_COLS, GEO_N, GEO_RATE, GEO_START, Segment

INF = math.inf


# ---- the parser ------------------------------------------------------------------------------

def test_parse_reads_each_field():
    segs = geometry.parse(" 300:2:1:30 , 200.5:3:0:25:600,100:3:0:end")
    assert segs[0] == Segment(300.0, 2, 1, 30.0, 0.0)
    assert segs[1] == Segment(200.5, 3, 0, 25.0, 600.0)
    assert (segs[2].length, segs[2].lanes, segs[2].first, segs[2].ramp) == (100.0, 3, 0, 0.0)
    assert math.isnan(segs[2].limit)  # the slow segment: road.end_speed
    assert [s.last for s in segs] == [2, 2, 2]


def test_layout_of_a_hand_worked_road():
    """Lane 0 added on the right with a ramp at 300 m and dropped at 500 m; lane 3 added on the left at
    500 m and dropped at 700 m; the limit 25 m/s from 500 m; the last 100 m slow."""
    lay = geometry.layout(geometry.parse("300:2:1:30,200:3:0:30:600,200:3:1:25,150:2:1:25,100:2:1:end"))
    assert lay.length == 950.0 and lay.lanes == 4
    assert (lay.entry_end, lay.slow_start) == (300.0, 850.0)
    assert lay.intervals == (((300.0, 500.0),), ((0.0, INF),), ((0.0, INF),), ((500.0, 700.0),))
    assert lay.limits == ((0.0, 30.0), (500.0, 25.0))
    assert lay.inflow_lanes == (1, 2)
    assert lay.ramps == ((0, 300.0, 600.0),)


def test_a_lane_that_comes_and_goes_twice_has_three_intervals():
    lay = geometry.layout(geometry.parse("200:2:0:30,150:1:0:30,200:2:0:30,150:1:0:30,200:2:0:30"))
    assert lay.intervals == (((0.0, INF),), ((0.0, 200.0), (350.0, 550.0), (700.0, INF)))
    assert lay.slow_start == lay.length == 900.0  # no slow segment: the control range runs to the end


def test_i210_network_layout():
    """The authors' I-210 subnetwork: lane 0 only on the auxiliary stretches and the slow edge."""
    cfg = scenarios.get("i210-network")
    lay = cfg.road.layout()
    assert lay.lanes == cfg.road.lanes == 6
    assert lay.intervals[0] == (pytest.approx((1337.19, 1429.52)), pytest.approx((1680.46, 1772.75)),
                                pytest.approx((2366.97, INF)))
    assert lay.intervals[1:] == ((((0.0, INF),),) * 5)
    assert cfg.control_range() == pytest.approx((573.08, 2366.97))
    assert cfg.road.length == pytest.approx(2466.97)
    assert (cfg.road.entry_end, cfg.road.slow_start) == pytest.approx((573.08, 2366.97))
    assert lay.inflow_lanes == (1, 2, 3, 4, 5) and cfg.road.inflow_lanes == 5
    assert lay.ramps == ()  # no ramp traffic, as the authors ran it
    assert lay.limits == ((0.0, 30.0), (573.08, 29.06))


def test_merge_layout():
    """Flow's merge: the ramp's added lane 0 on [500.1, 600.1), fed at 100 veh/h."""
    cfg = scenarios.get("merge")
    lay = cfg.road.layout()
    assert lay.lanes == cfg.road.lanes == 2
    assert lay.intervals == ((pytest.approx((500.1, 600.1)),), ((0.0, INF),))
    assert cfg.control_range() == pytest.approx((500.1, 722.6))
    assert cfg.road.length == pytest.approx(722.6)
    assert lay.inflow_lanes == (1,) and cfg.road.inflow_lanes == 1
    assert lay.ramps == ((0, pytest.approx(500.1), 100.0),)


def test_lane_drop_layout():
    """Flow's bottleneck: the outer lanes 0 and 3 end at 550 m, lane 2 at 830 m, lane 1 runs through."""
    cfg = scenarios.get("lane-drop")
    lay = cfg.road.layout()
    assert lay.lanes == cfg.road.lanes == 4
    assert lay.intervals == (((0.0, 550.0),), ((0.0, INF),), ((0.0, 830.0),), ((0.0, 550.0),))
    assert cfg.control_range() == (550.0, 985.0)
    assert cfg.road.length == 985.0
    assert lay.inflow_lanes == (0, 1, 2, 3) and lay.ramps == ()
    assert lay.limits == ((0.0, 23.0),)


def test_the_straight_road_is_every_lane_from_end_to_end():
    cfg = scenarios.get("i210")
    lay = cfg.road.layout()
    assert lay.intervals == (((0.0, INF),),) * 5
    assert (lay.length, lay.entry_end, lay.slow_start) == (2209.0, 600.0, 2109.0)
    assert lay.inflow_lanes == tuple(range(5)) and lay.ramps == ()


# ---- what the kernels read --------------------------------------------------------------------

def test_pack_of_the_straight_road_is_every_lane_from_the_entry():
    """The straight road packs as geometry.uniform: one interval [0, inf) a lane, all fed from x = 0
    (a layout of bare (S, E) pairs instead of tuples of them once made every straight road fail)."""
    cfg = scenarios.get("i210")
    assert (geometry.pack(cfg.road.layout(), cfg.inflow.rate) == geometry.uniform(5, cfg.inflow.rate)).all()


def _lane_cols(row, l):
    c = l * GEO_LANE_COLS
    n = int(row[c + GEO_N])
    return n, row[c + GEO_RATE], row[c + GEO_START], [tuple(row[c + GEO_IV + 2 * j:c + GEO_IV + 2 * j + 2])
                                                      for j in range(n)]


def test_pack_writes_each_lanes_intervals_inflow_and_entry():
    cfg = scenarios.get("merge")
    row = geometry.pack(cfg.road.layout(), cfg.inflow.rate)
    assert row.shape == (geometry.GEO_COLS,)
    n, rate, start, ivs = _lane_cols(row, 0)
    assert (n, rate, start) == (1, 100.0, pytest.approx(500.1))  # the ramp's own rate, from its start
    assert ivs == [(pytest.approx(500.1), pytest.approx(600.1))]
    assert _lane_cols(row, 1) == (1, 2000.0, 0.0, [(0.0, INF)])  # the main inflow from x = 0
    for l in range(2, geometry.MAX_LANES):  # lanes the road does not have: nothing, and nobody enters
        assert _lane_cols(row, l)[:2] == (0, 0.0)


def test_pack_of_a_lane_with_three_intervals_and_no_inflow():
    lay = geometry.layout(geometry.parse("200:2:0:30,150:1:0:30,200:2:0:30,150:1:0:30,200:2:0:30"))
    row = geometry.pack(lay, 1800.0)
    assert _lane_cols(row, 1) == (3, 1800.0, 0.0, [(0.0, 200.0), (350.0, 550.0), (700.0, INF)])
    lay = geometry.layout(geometry.parse("300:1:1:30,300:2:0:30"))  # lane 0 starts at 300 m without a ramp
    n, rate, start, ivs = _lane_cols(geometry.pack(lay, 1800.0), 0)
    assert (n, rate, start, ivs) == (1, 0.0, INF, [(300.0, INF)])


# ---- refusals, through `microsim run PRESET --set ...` ----------------------------------------

@pytest.fixture
def refusal(tmp_path, capsys):
    """The one stderr line of a command line given bad input, after checking exit status 2, no
    traceback and nothing written to its --out folder."""
    def check(argv):
        out = tmp_path / "o"
        rc = main([*argv, "--out", str(out)])
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert rc == 2, err
        assert len(lines) == 1 and "Traceback" not in err, err
        assert not out.exists()
        return lines[0]
    return check


SEG = "road.segments"
SIX_STRETCHES = ",".join(["50:2:0:30", "50:1:1:30"] * 4 + ["50:2:0:30"])  # lane 0 five times

# (preset, --set items, the key the line names, the value as shown, what the line says is allowed)
REFUSALS = [
    ("i210", [f"{SEG}=0:5:0:30"], SEG, "'0:5:0:30'", "(0, 1e6] m"),
    ("i210", [f"{SEG}=600:5:0:30,-10:5:0:30"], SEG, "-10", "(0, 1e6] m"),
    ("i210", [f"{SEG}=600:1:16:30"], SEG, "FIRST 16", "lanes 0..15"),
    ("i210", [f"{SEG}=600:17:0:30"], SEG, "LANES 17", "lanes 0..15"),
    ("i210", [f"{SEG}=600:0:0:30"], SEG, "LANES 0", "at least one"),
    ("i210", [f"{SEG}=600:2:-1:30"], SEG, "FIRST -1", "lanes 0..15"),
    ("i210", [f"{SEG}=300:2:0:30,300:3:2:30"], SEG, "'300:2:0:30,300:3:2:30'", "share at least one"),
    ("i210", [f"{SEG}=300:5:0:30,300:5:0:30:500"], SEG, "RAMP on segment 1", "adds no lane on its right"),
    ("i210", [f"{SEG}=300:4:1:30,300:4:0:30,300:5:0:30:500"], SEG, "RAMP on segment 2", "adds no lane"),
    ("i210", [f"{SEG}=300:5:0:30:500"], SEG, "RAMP on segment 0", "inflow.rate"),
    ("i210", [f"{SEG}=300:5:0:30,300:4:1:30,300:5:0:30:500"], SEG, "into lane 0", "a lane takes one inflow"),
    ("i210", [f"{SEG}=300:4:1:30,300:5:0:30:500,300:4:1:30,300:5:0:30:500"], SEG, "RAMP on segment 3 into lane 0",
     "a lane takes one inflow"),
    ("i210", [f"{SEG}=300:5:0:end,300:5:0:30"], SEG, "'end' on segment 0", "only the last segment"),
    ("i210", [f"{SEG}=100:5:0:30,100:5:0:25,100:5:0:20,100:5:0:15,100:5:0:10"], SEG, "4 times", "at most 3"),
    ("i210", [f"{SEG}=100:5:0:end"], SEG, "'100:5:0:end'", "only the slow segment"),
    ("i210", [f"{SEG}=100:5:0"], SEG, "3 fields", "4 or 5"),
    ("i210", [f"{SEG}=abc:5:0:30"], SEG, "'abc'", "not a number"),
    ("i210", [f"{SEG}=300:2.5:0:30"], SEG, "'2.5'", "whole number"),
    ("i210", [f"{SEG}=300:5:0:300"], SEG, "LIMIT 300", "(0, 100]"),
    ("i210", [f"{SEG}=300:4:1:30,300:5:0:30:-5"], SEG, "RAMP -5", "[0, 10000]"),
    ("i210", [f"{SEG}={SIX_STRETCHES}"], SEG, "lane 0 5 separate stretches", "at most 4"),
    ("i210", [f"{SEG}=300:4:0:30"], "road.lanes", "road.lanes=5", "allowed: 4"),
    ("lane-drop", ["road.lanes=3"], "road.lanes", "road.lanes=3", "allowed: 4"),
    ("lane-drop", ["road.entry_length=500"], "road.entry_length", "road.entry_length=500.0", "the default 600"),
    ("lane-drop", ["road.section_length=1000"], "road.section_length", "=1000.0", "the default 1609"),
    ("lane-drop", ["road.slow_length=50"], "road.slow_length", "=50.0", "the default 100"),
    ("lane-drop", ["road.speed_limit=30"], "road.speed_limit", "=30.0", "allowed: 23"),
    ("lane-drop", ["road.end_speed=23.5"], "road.end_speed", "=23.5", "(0, 23]"),
    ("ring", [f"{SEG}=600:1:0:30"], SEG, "'600:1:0:30'", "kind='ring': ''"),
    ("merge", ["vehicle.length=10", f"{SEG}=500:1:1:30,8:2:0:30:100,100:1:1:30"], SEG, "on-ramp at 500 m",
     "longer than vehicle.length=10"),
]


@pytest.mark.parametrize("preset,sets,key,value,allowed", REFUSALS, ids=[f"{k}-{r[0]}" for k, r in enumerate(REFUSALS)])
def test_a_bad_geometry_is_refused_in_one_line_naming_key_value_and_what_is_allowed(refusal, preset, sets, key,
                                                                                      value, allowed):
    argv = ["run", preset]
    for item in sets:
        argv += ["--set", item]
    line = refusal(argv)
    assert line.startswith(f"microsim: error: {key}="), line  # the dotted key, once (never road.road.segments)
    assert value in line and allowed in line, line
    assert "road.road" not in line


def test_the_refusals_are_config_errors_naming_the_key():
    with pytest.raises(ConfigError) as e:
        scenarios.get("i210", {SEG: "0:5:0:30"})
    assert e.value.key == SEG and str(e.value).startswith(f"{SEG}='0:5:0:30' ")


@pytest.mark.parametrize("preset,segments,lanes", [
    ("i210", "300:2:1:30,200:3:0:30:600,300:2:1:30", 3),   # a lane added on the right with an on-ramp
    ("i210", "300:3:0:30,400:2:0:30,100:2:0:end", 3),      # dropped on the left, a slow end
    ("lane-drop", "300:4:0:23,300:2:1:23", 4),               # dropped on both sides
    ("i210", "200:2:0:30,150:1:0:30,200:2:0:30,150:1:0:30,200:2:0:30", 2),  # comes and goes twice
])
def test_good_geometries_build(preset, segments, lanes):
    cfg = scenarios.get(preset, {SEG: segments, "road.lanes": lanes})
    assert cfg.road.lanes == lanes and cfg.capacity() > 0
    lo, hi = cfg.control_range()
    assert 0.0 < lo < hi <= cfg.road.length
