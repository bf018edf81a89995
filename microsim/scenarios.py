"""Named presets (docs/architecture.md) and the 27-cell grid of boundary conditions (docs/model.md section 4)."""
from dataclasses import replace

from microsim.errors import ConfigError
from microsim.config import (AVConfig, IDMParams, InflowConfig, LaneChangeParams, RingConfig, RoadConfig,
                             ScenarioConfig, SimConfig)
from microsim.overrides import apply_overrides

GRID_INFLOWS = tuple(range(1900, 2301, 50))   # [veh/h/lane]
GRID_END_SPEEDS = (5.0, 6.0, 7.0)             # [m/s]

# Roads of segments, LENGTH:LANES:FIRST:LIMIT[:RAMP] (microsim/geometry.py), from Flow's network files
# (docs/flow_networks.json names each file and commit; docs/model.md section 4 draws them):
# - the authors' I-210 subnetwork (Flow's i210_with_ghost_cell_with_downstream.xml as il-traffic used it):
#   the ghost edge, then each edge with the junction after it, the through lanes 1..5 and lane 0 on the
#   on-ramp and off-ramp auxiliary edges and the slow edge (no ramp traffic, as the authors ran it)
I210_NETWORK = ("573.08:5:1:30,61.89:5:1:29.06,702.22:5:1:29.06,92.33:6:0:29.06,250.94:5:1:29.06,"
                "92.29:6:0:29.06,594.22:5:1:29.06,100:6:0:end")
# - Flow's merge (merge0: pre-merge 500 m, merge_length 100 m): the ramp's last 100 m run beside the
#   highway as an added right lane ending at the merge point (600.1 m), then the 122.5 m after it
MERGE = "500.1:1:1:30,100:2:0:30:100,122.5:1:1:30"
# - Flow's bottleneck (scaling 1): 4 lanes to 550 m, then 2 (the outer two end), then 1 from 830 m to 985 m
LANE_DROP = "550:4:0:23,280:2:1:23,155:1:1:23"

# duplicates: the presets are data of the same shape, spelled out so each reads as a whole
_PRESETS = {
    "ring": (
        "22 vehicles on a 260 m single-lane ring from rest (Sugiyama 2008; Stern 2018)",
        lambda: ScenarioConfig(
            name="ring",
            road=RoadConfig(kind="ring", lanes=1),
            ring=RingConfig(vehicles=22, length=260.0),
            lane_change=LaneChangeParams(enabled=False),
            sim=SimConfig(dt=0.4, warmup=300.0, horizon=600.0, record_every=0.4),
        ),
    ),
    "i210": (
        "5-lane highway, 600 m entry zone and the 1609 m section whose last 100 m are slow (the paper's I-210)",
        lambda: ScenarioConfig(
            name="i210",
            road=RoadConfig(kind="highway", lanes=5, end_speed=5.0),
            inflow=InflowConfig(rate=2100.0),
            sim=SimConfig(dt=0.4, warmup=3600.0, horizon=600.0, record_every=1.2),
        ),
    ),
    "i210-network": (
        "the authors' I-210 subnetwork (Flow's template): 5 lanes with 6-lane auxiliary stretches and the 6-lane slow edge",
        lambda: ScenarioConfig(
            name="i210-network",
            road=RoadConfig(kind="highway", lanes=6, end_speed=5.0, segments=I210_NETWORK),
            inflow=InflowConfig(rate=2100.0),
            sim=SimConfig(dt=0.4, warmup=3600.0, horizon=600.0, record_every=1.2),
        ),
    ),
    "merge": (
        "Flow's merge benchmark: one highway lane, an on-ramp's 100 m added lane joining it at 600 m",
        lambda: ScenarioConfig(
            name="merge",
            road=RoadConfig(kind="highway", lanes=2, segments=MERGE),
            idm=IDMParams(noise=0.2),
            inflow=InflowConfig(rate=2000.0, depart_speed=10.0, ramp_speed=7.5),
            av=AVConfig(penetration=0.1),
            sim=SimConfig(dt=0.5, warmup=300.0, horizon=750.0, record_every=1.0),
        ),
    ),
    "lane-drop": (
        "Flow's bottleneck: 4 lanes drop to 2 at 550 m and to 1 at 830 m, 23 m/s",
        lambda: ScenarioConfig(
            name="lane-drop",
            road=RoadConfig(kind="highway", lanes=4, speed_limit=23.0, segments=LANE_DROP),
            inflow=InflowConfig(rate=575.0, depart_speed=10.0),
            av=AVConfig(penetration=0.1),
            sim=SimConfig(dt=0.5, warmup=300.0, horizon=750.0, record_every=1.0),
        ),
    ),
    "highway-1lane": (
        "single-lane version of i210, for fast tests and smoke runs",
        lambda: ScenarioConfig(
            name="highway-1lane",
            road=RoadConfig(kind="highway", lanes=1, end_speed=5.0),
            inflow=InflowConfig(rate=2100.0),
            lane_change=LaneChangeParams(enabled=False),
            sim=SimConfig(dt=0.4, warmup=1800.0, horizon=600.0, record_every=2.0),
        ),
    ),
}


def names():
    return tuple(_PRESETS)


def describe(name):
    return _PRESETS[name][0]


def get(name, overrides=None, **kw):
    """The preset `name` with dotted overrides applied, e.g. get("i210", {"inflow.rate": 2000})."""
    if name not in _PRESETS:
        raise ConfigError(f"scenario={name!r} is not a preset; choose one of {', '.join(_PRESETS)}")
    cfg = _PRESETS[name][1]()
    ov = dict(overrides or {})
    ov.update({k.replace("__", "."): v for k, v in kw.items()})
    return apply_overrides(cfg, ov)


def grid(cfg):
    """The 27 (inflow, end speed) cells around cfg, inflow varying fastest within each end speed."""
    cells = []
    for u in GRID_END_SPEEDS:
        for q in GRID_INFLOWS:
            c = replace(cfg, road=replace(cfg.road, end_speed=u), inflow=replace(cfg.inflow, rate=float(q)))
            cells.append(c)
    return cells


def cell_name(cfg):
    return f"q{int(cfg.inflow.rate)}_u{cfg.road.end_speed:g}"
