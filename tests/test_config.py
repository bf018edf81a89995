"""Configs, presets and dotted overrides (microsim/config.py, microsim/scenarios.py), docs/architecture.md contracts."""
import dataclasses
import json

import pytest

from microsim.errors import ConfigError
from microsim import scenarios
from microsim.config import RingConfig, RoadConfig, ScenarioConfig, VehicleParams
from microsim.overrides import apply_overrides, from_dict, known_keys, parse_set_args, to_dict


@pytest.fixture
def ring():
    return scenarios.get("ring")


@pytest.fixture
def i210():
    return scenarios.get("i210")


# ---- presets --------------------------------------------------------------------------------

def test_preset_names():
    assert set(scenarios.names()) >= {"ring", "i210", "highway-1lane"}


@pytest.mark.parametrize("name", scenarios.names())
def test_every_preset_builds(name):
    cfg = scenarios.get(name)
    assert isinstance(cfg, ScenarioConfig)
    assert cfg.name == name
    assert scenarios.describe(name)
    assert cfg.capacity() > 0
    lo, hi = cfg.control_range()
    assert 0.0 <= lo < hi
    # every preset survives a rebuild from its own dict
    assert from_dict(to_dict(cfg)) == cfg


def test_ring_preset_matches_design(ring):
    # docs/architecture.md: ring = 22 vehicles, 260 m, single lane
    assert ring.is_ring
    assert (ring.ring.vehicles, ring.ring.length, ring.road.lanes) == (22, 260.0, 1)
    assert ring.capacity() == 22
    assert ring.control_range() == (0.0, 260.0)


def test_i210_preset_matches_reference(i210):
    # docs/model.md section 4: 5 lanes, ~600 m entry, 1609 m section, last 100 m slow, 30 m/s limit, depart 25.5 m/s
    r = i210.road
    assert not i210.is_ring
    assert (r.lanes, r.entry_length, r.section_length, r.slow_length, r.speed_limit) == (5, 600.0, 1609.0, 100.0, 30.0)
    assert 5.0 <= r.end_speed <= 7.0
    assert i210.inflow.depart_speed == 25.5
    assert (i210.sim.dt, i210.sim.warmup, i210.sim.horizon) == (0.4, 3600.0, 600.0)
    assert i210.control_range() == (600.0, 600.0 + 1609.0 - 100.0)
    assert r.length == 2209.0 and r.slow_start == 2109.0


def test_paper_defaults():
    cfg = ScenarioConfig()
    assert (cfg.idm.v0, cfg.idm.T, cfg.idm.a, cfg.idm.b, cfg.idm.delta, cfg.idm.s0) == (30.0, 1.0, 1.3, 2.0, 4.0, 2.0)
    assert cfg.vehicle.length == 5.0
    assert (cfg.vehicle.accel_min, cfg.vehicle.accel_max) == (-4.5, 2.6)
    assert cfg.av.penetration == 0.05 and cfg.av.fs.c == 0.001


def test_unknown_preset_raises():
    with pytest.raises(ConfigError, match="nope"):
        scenarios.get("nope")


def test_get_with_overrides_and_keywords():
    cfg = scenarios.get("i210", {"inflow.rate": 2000}, road__end_speed=6)
    assert cfg.inflow.rate == 2000.0 and cfg.road.end_speed == 6.0
    assert isinstance(cfg.inflow.rate, float) and isinstance(cfg.road.end_speed, float)


def test_grid_has_27_valid_cells(i210):
    cells = scenarios.grid(i210)
    assert len(cells) == 27
    assert {(c.inflow.rate, c.road.end_speed) for c in cells} == {
        (float(q), u) for q in range(1900, 2301, 50) for u in (5.0, 6.0, 7.0)}
    assert len({scenarios.cell_name(c) for c in cells}) == 27
    assert scenarios.cell_name(cells[0]) == "q1900_u5"


# ---- dotted overrides -----------------------------------------------------------------------

def test_design_keys_exist():
    keys = set(known_keys())
    for k in ("idm.a", "idm.v0", "idm.T", "idm.noise", "inflow.rate", "road.end_speed", "road.lanes",
              "ring.vehicles", "ring.length", "av.penetration", "sim.warmup", "sim.horizon", "sim.dt", "av.fs.c"):
        assert k in keys, k


def test_overrides_apply(i210):
    cfg = apply_overrides(i210, {"idm.a": "1.0", "road.lanes": "3", "av.fs.c": "0"})
    assert cfg.idm.a == 1.0 and type(cfg.idm.a) is float
    assert cfg.road.lanes == 3 and type(cfg.road.lanes) is int
    assert cfg.av.fs.c == 0.0
    # nothing else changed, and the input config is untouched (frozen, copy-on-write)
    assert dataclasses.replace(cfg, idm=i210.idm, road=i210.road, av=i210.av) == i210
    assert i210.idm.a == 1.3 and i210.road.lanes == 5


def test_overrides_from_set_args(ring):
    cfg = apply_overrides(ring, parse_set_args(["idm.noise=0", "ring.vehicles=20", "ring.length = 250",
                                                "lane_change.enabled=false", "av.controller=fs"]))
    assert (cfg.idm.noise, cfg.ring.vehicles, cfg.ring.length) == (0.0, 20, 250.0)
    assert cfg.lane_change.enabled is False and cfg.av.controller == "fs"


def test_plain_python_values_are_accepted(i210):
    cfg = apply_overrides(i210, {"idm.a": 1, "road.lanes": 2, "inflow.rate": 1950, "lane_change.enabled": 0})
    assert cfg.idm.a == 1.0 and type(cfg.idm.a) is float
    assert cfg.road.lanes == 2 and cfg.inflow.rate == 1950.0
    assert cfg.lane_change.enabled is False


@pytest.mark.parametrize("key", ["idm.foo", "foo", "road.lanes.x", "av.fs.c2", "av.fs.c.d", "idm."])
def test_unknown_key_raises_naming_it(i210, key):
    with pytest.raises(ConfigError) as e:
        apply_overrides(i210, {key: "1"})
    assert repr(key) in str(e.value)
    assert "\n" not in str(e.value)


def test_group_key_raises(i210):
    with pytest.raises(ConfigError, match="'idm' is a group"):
        apply_overrides(i210, {"idm": "1"})


@pytest.mark.parametrize("key, value", [("idm.a", "abc"), ("road.lanes", "3.5"), ("road.lanes", "three"),
                                        ("ring.vehicles", "22.0"), ("lane_change.enabled", "maybe"),
                                        ("sim.seed", "x")])
def test_wrong_type_raises_naming_key_and_value(i210, key, value):
    with pytest.raises(ConfigError) as e:
        apply_overrides(i210, {key: value})
    msg = str(e.value)
    assert key in msg and value in msg and "\n" not in msg


@pytest.mark.parametrize("key, value, shown", [
    ("idm.T", "-1", "-1"), ("idm.a", "0", "0"), ("idm.a", "nan", "nan"), ("idm.v0", "inf", "inf"),
    ("road.end_speed", "50", "50"), ("road.lanes", "0", "0"), ("av.penetration", "1.5", "1.5"),
    ("sim.dt", "0", "0"), ("sim.seed", "-1", "-1"), ("av.fs.c", "-0.1", "-0.1"), ("inflow.rate", "-5", "-5"),
])
def test_out_of_range_raises_naming_key_value_and_range(i210, key, value, shown):
    with pytest.raises(ConfigError) as e:
        apply_overrides(i210, {key: value})
    msg = str(e.value)
    assert key in msg and shown in msg and "allowed" in msg and "\n" not in msg


def test_end_speed_above_speed_limit_names_the_limit(i210):
    with pytest.raises(ConfigError, match=r"road\.end_speed=50.*30"):
        apply_overrides(i210, {"road.end_speed": "50"})
    # the same end speed is fine once the limit allows it
    assert apply_overrides(i210, {"road.speed_limit": "60", "road.end_speed": "50"}).road.end_speed == 50.0


@pytest.mark.parametrize("key, value", [("road.kind", "circle"), ("av.controller", "pid"),
                                        ("inflow.headways", "random"), ("energy.setup", "prius")])
def test_bad_choice_raises(i210, key, value):
    with pytest.raises(ConfigError, match=rf"{key}='{value}'.*choose one of"):
        apply_overrides(i210, {key: value})


def test_ring_too_short_raises(ring):
    with pytest.raises(ConfigError, match=r"ring\.length=100.*ring\.vehicles=22"):
        apply_overrides(ring, {"ring.length": "100"})
    # spacing exactly one vehicle length is still too short
    with pytest.raises(ConfigError, match="too short"):
        ScenarioConfig(road=RoadConfig(kind="ring", lanes=1), ring=RingConfig(vehicles=22, length=110.0))
    with pytest.raises(ConfigError, match="too short"):
        ScenarioConfig(road=RoadConfig(kind="ring", lanes=1), ring=RingConfig(vehicles=10, length=100.0),
                       vehicle=VehicleParams(length=10.0))
    ScenarioConfig(road=RoadConfig(kind="ring", lanes=1), ring=RingConfig(vehicles=22, length=111.0))


def test_ring_length_is_not_checked_on_open_roads(i210):
    # ring.* only matters on rings; a highway with a meaningless ring section is still valid
    assert apply_overrides(i210, {"ring.length": "50"}).ring.length == 50.0


# ---- parse_set_args -------------------------------------------------------------------------

def test_parse_set_args():
    assert parse_set_args(["idm.a=1.0", " road.lanes = 3 ", "name=a=b"]) == {
        "idm.a": "1.0", "road.lanes": "3", "name": "a=b"}
    assert parse_set_args(None) == {} and parse_set_args([]) == {}


@pytest.mark.parametrize("item", ["idm.a", "idm.a 1.0", ""])
def test_parse_set_args_missing_equals(item):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_set_args([item])


# ---- to_dict / from_dict --------------------------------------------------------------------

def test_to_dict_is_plain_and_complete(i210):
    d = to_dict(i210)
    assert d["idm"]["a"] == 1.3 and d["road"]["lanes"] == 5 and d["av"]["fs"]["c"] == 0.001
    flat = []

    def walk(x, prefix=""):
        for k, v in x.items():
            if isinstance(v, dict):
                walk(v, prefix + k + ".")
            else:
                flat.append(prefix + k)
    walk(d)
    assert sorted(flat) == sorted(known_keys())


@pytest.mark.parametrize("name", scenarios.names())
def test_dict_round_trip_through_json(name):
    cfg = apply_overrides(scenarios.get(name), {"idm.a": "1.1", "sim.seed": "7", "av.fs.c": "0",
                                               "lane_change.frequency": "0.5"})
    back = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg
    assert to_dict(back) == to_dict(cfg)
    # rebuilding onto a different base gives the same config: every field is in the dict
    assert from_dict(to_dict(cfg), base=scenarios.get("i210")) == cfg


def test_from_dict_rejects_unknown_and_bad_values():
    d = to_dict(ScenarioConfig())
    d["idm"]["zeta"] = 1.0
    with pytest.raises(ConfigError, match="idm.zeta"):
        from_dict(d)
    d = to_dict(ScenarioConfig())
    d["idm"]["T"] = -1.0
    with pytest.raises(ConfigError, match=r"idm\.T=-1"):
        from_dict(d)


# ---- regressions of bugs found in review ---------------------------------------------------

def test_override_order_does_not_matter_ring(ring):
    a = apply_overrides(ring, {"ring.length": "1000", "ring.vehicles": "100"})
    b = apply_overrides(ring, {"ring.vehicles": "100", "ring.length": "1000"})
    assert a == b


def test_override_order_does_not_matter_road(i210):
    cfg = apply_overrides(i210, {"road.speed_limit": "4", "road.end_speed": "3"})
    assert (cfg.road.speed_limit, cfg.road.end_speed) == (4.0, 3.0)


def test_override_order_does_not_matter_fs_bands(i210):
    cfg = apply_overrides(i210, {"av.fs.dx10": "10", "av.fs.dx20": "11", "av.fs.dx30": "12"})
    assert (cfg.av.fs.dx10, cfg.av.fs.dx20, cfg.av.fs.dx30) == (10.0, 11.0, 12.0)


def test_from_dict_round_trip_of_a_valid_ring():
    cfg = apply_overrides(scenarios.get("ring"), {"ring.length": "1000", "ring.vehicles": "100"})
    assert from_dict(to_dict(cfg)) == cfg


def test_bool_rejected_for_int_field(i210):
    with pytest.raises(ConfigError, match="road.lanes"):
        apply_overrides(i210, {"road.lanes": True})


def test_bool_rejected_for_float_field(i210):
    with pytest.raises(ConfigError, match="idm.a"):
        apply_overrides(i210, {"idm.a": True})


def test_a_segments_error_names_the_dotted_key_once(i210):
    # geometry's messages name road.segments; RoadConfig names its field, the scenario adds "road."
    with pytest.raises(ConfigError) as e:
        apply_overrides(i210, {"road.segments": "0:5:0:30"})
    assert str(e.value).startswith("road.segments='0:5:0:30' has segment 0 of LENGTH 0 m")
    assert "road.road" not in str(e.value)
    assert e.value.key == "road.segments"
    with pytest.raises(ConfigError) as e:
        RoadConfig(segments="0:5:0:30")
    assert str(e.value).startswith("segments='0:5:0:30' ") and e.value.key == "segments"


@pytest.mark.parametrize("name", ["i210-network", "merge", "lane-drop"])
def test_segment_presets_keep_the_straight_roads_lengths_at_their_defaults(name):
    cfg = scenarios.get(name)
    r = cfg.road
    assert r.segments and r.lanes == r.layout().lanes and r.speed_limit == r.layout().limits[0][1]
    assert (r.entry_length, r.section_length, r.slow_length) == (600.0, 1609.0, 100.0)  # unused, kept
    # the road made straight again is a valid road of the same lanes
    straight = apply_overrides(cfg, {"road.segments": ""})
    assert straight.road.length == 2209.0 and straight.road.lanes == r.lanes


@pytest.mark.parametrize("every", ["0.15", "1e-12"])
def test_history_interval_must_be_a_whole_number_of_steps(i210, every):
    # 1e-12 s is within rounding of 0 steps, which would make the kernel's push test divide by zero
    with pytest.raises(ConfigError, match=rf"obs\.every={every}.*whole number \(at least 1\)"):
        apply_overrides(i210, {"obs.every": every})
