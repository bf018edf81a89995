"""Named presets (docs/architecture.md) and the 27-cell grid of boundary conditions (docs/model.md section 4)."""
from dataclasses import replace

from microsim.errors import ConfigError
from microsim.config import InflowConfig, LaneChangeParams, RingConfig, RoadConfig, ScenarioConfig, SimConfig
from microsim.overrides import apply_overrides

GRID_INFLOWS = tuple(range(1900, 2301, 50))   # [veh/h/lane]
GRID_END_SPEEDS = (5.0, 6.0, 7.0)             # [m/s]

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
