"""Frozen, validated, composed scenario configs and dotted-path overrides (`--set idm.a=1.0`)."""
from dataclasses import dataclass, field, fields, is_dataclass, replace
import math

from controllers.follower_stopper import FollowerStopperParams
from controllers.idm import IDMParams
from controllers.validation import ConfigError, check_choice, check_range
from microsim.modes import Controller, Headways, LimitModel, RoadKind

ROAD_KINDS = RoadKind.names()
CONTROLLERS = Controller.names()
HEADWAYS = Headways.names()
ENERGY_SETUPS = ("rav4", "paper-code")
LIMIT_MODELS = LimitModel.names()
# a ring's initial bumper gaps must survive the rounding of its placement, (n - 1 - k) * spacing,
# which can cost more than an ulp (a spacing an ulp above the length started overlapped) [m]
RING_CLEARANCE = 1e-6


@dataclass(frozen=True)
class VehicleParams:
    length: float = 5.0            # vehicle length [m]
    accel_min: float = -4.5        # bound on commanded acceleration (SUMO vType decel) [m/s^2]
    accel_max: float = 2.6         # bound on commanded acceleration (SUMO vType accel) [m/s^2]
    emergency_decel: float = 9.0   # deceleration the safety bound assumes for leader and follower [m/s^2]

    def __post_init__(self):
        check_range("length", self.length, 0.0, 30.0, lo_open=True)
        check_range("accel_min", self.accel_min, -20.0, 0.0, hi_open=True)
        check_range("accel_max", self.accel_max, 0.0, 20.0, lo_open=True)
        check_range("emergency_decel", self.emergency_decel, 0.0, 50.0, lo_open=True)


@dataclass(frozen=True)
class RoadConfig:
    kind: str = "highway"          # "ring" or "highway"
    lanes: int = 5                 # number of lanes [-]
    speed_limit: float = 30.0      # speed limit of the road outside the slow segment [m/s]
    end_speed: float = 5.0         # speed limit of the slow downstream segment [m/s]
    entry_length: float = 600.0    # entry zone upstream of the studied section [m]
    section_length: float = 1609.0 # studied section, including the slow segment [m]
    slow_length: float = 100.0     # slow segment at the downstream end of the section [m]
    # How a posted limit acts (docs/model.md section 4): "cap" is the paper's system (Flow):
    # IDM keeps idm.v0 everywhere and a = min(a, (limit - v)/dt) after the noise, before the
    # vehicle bounds; "desired" is SUMO's native IDM, v0 = min(idm.v0, limit).
    limit_model: str = "cap"
    approach: bool = False         # anticipate the slow segment: never exceed sqrt(u^2 + 2 b d) at distance d before it (Flow had no such rule)

    def __post_init__(self):
        check_choice("kind", self.kind, ROAD_KINDS)
        check_choice("limit_model", self.limit_model, LIMIT_MODELS)
        check_range("lanes", self.lanes, 1, 16)
        check_range("speed_limit", self.speed_limit, 0.0, 100.0, lo_open=True)
        check_range("end_speed", self.end_speed, 0.0, self.speed_limit, lo_open=True)
        check_range("entry_length", self.entry_length, 0.0, 1e5)
        check_range("section_length", self.section_length, 1.0, 1e6)
        check_range("slow_length", self.slow_length, 0.0, self.section_length, hi_open=True)

    @property
    def length(self):
        """Total open-road length from the entry point to the exit [m]."""
        return self.entry_length + self.section_length

    @property
    def slow_start(self):
        """Position where the slow segment starts [m]."""
        return self.length - self.slow_length


@dataclass(frozen=True)
class RingConfig:
    vehicles: int = 22             # vehicles per lane [-]
    length: float = 260.0          # circumference [m]
    perturbation: float = 0.0      # initial displacement of each lane's rearmost vehicle, as a fraction of the spacing [-]

    def __post_init__(self):
        check_range("vehicles", self.vehicles, 1, 1_000_000)
        check_range("length", self.length, 1.0, 1e8)
        check_range("perturbation", self.perturbation, -0.9, 0.9)


@dataclass(frozen=True)
class LaneChangeParams:
    """MOBIL-like lane changes (Kesting, Treiber, Helbing 2007), docs/model.md section 3.

    `frequency` is how often a driver reconsiders its lane: each step a human evaluates MOBIL
    with probability min(1, frequency*dt), so 1/frequency is the mean time between two looks.
    """
    enabled: bool = True
    frequency: float = 1.0         # lane reconsiderations per second per driver [1/s]
    politeness: float = 0.2        # MOBIL p [-]
    threshold: float = 0.1         # MOBIL delta_a_th [m/s^2]
    safe_decel: float = 4.0        # MOBIL b_safe: largest deceleration imposed on the new follower [m/s^2]
    keep_right_bias: float = 0.2   # added to the threshold to the left, taken off it to the right [m/s^2]

    def __post_init__(self):
        check_range("frequency", self.frequency, 0.0, 100.0)
        check_range("politeness", self.politeness, 0.0, 1.0)
        check_range("threshold", self.threshold, 0.0, 10.0)
        check_range("safe_decel", self.safe_decel, 0.0, 20.0, lo_open=True)
        check_range("keep_right_bias", self.keep_right_bias, 0.0, 10.0)


@dataclass(frozen=True)
class InflowConfig:
    rate: float = 2100.0           # demand per lane [veh/h/lane]
    depart_speed: float = 25.5     # speed at insertion (the original's) [m/s]
    headways: str = "deterministic"  # "deterministic" (SUMO-like, lanes staggered) or "poisson"

    def __post_init__(self):
        check_range("rate", self.rate, 0.0, 10000.0)
        check_range("depart_speed", self.depart_speed, 0.0, 100.0)
        check_choice("headways", self.headways, HEADWAYS)


@dataclass(frozen=True)
class AVConfig:
    penetration: float = 0.05      # share of AVs [-]; placed at the end of warm-up and in the inflow
    controller: str = "idm"        # "idm" = all-human baseline (no vehicle converted), "fs", "expert", "policy"
    u: float = 5.0                 # desired speed U of the "fs" controller [m/s] ("expert" uses road.end_speed)
    policy: str = ""               # policy file for controller "policy" (imitation.model export)
    fs: FollowerStopperParams = field(default_factory=FollowerStopperParams)

    def __post_init__(self):
        check_range("penetration", self.penetration, 0.0, 1.0)
        check_choice("controller", self.controller, CONTROLLERS)
        check_range("u", self.u, 0.0, 100.0)
        if self.controller == "policy" and not self.policy:
            raise ConfigError("policy='' must name a policy file when controller=policy", "policy")


@dataclass(frozen=True)
class ObsConfig:
    """AV observation history (docs/model.md section 6): the past `history` observations, one every `every` s."""
    history: int = 5               # N past observations in the policy input; 0 = current step only [-]
    every: float = 2.0             # sampling interval of the history [s]

    def __post_init__(self):
        check_range("history", self.history, 0, 100)
        check_range("every", self.every, 0.0, 600.0, lo_open=True)


@dataclass(frozen=True)
class SimConfig:
    dt: float = 0.4                # time step [s]
    warmup: float = 3600.0         # humans-only warm-up before the evaluation window [s]
    horizon: float = 600.0         # evaluation window after warm-up [s]
    seed: int = 0                  # random seed of the scenario [-]
    record_every: float = 0.0      # trajectory record interval in the evaluation window; 0 = no record [s]

    def __post_init__(self):
        check_range("dt", self.dt, 0.0, 5.0, lo_open=True)
        check_range("warmup", self.warmup, 0.0, 1e6)
        check_range("horizon", self.horizon, 0.0, 1e6, lo_open=True)
        check_range("seed", self.seed, 0, 2**63 - 1)
        check_range("record_every", self.record_every, 0.0, 1e6)

    @property
    def warmup_steps(self):
        return int(round(self.warmup / self.dt))

    @property
    def horizon_steps(self):
        return int(round(self.horizon / self.dt))


@dataclass(frozen=True)
class EnergyConfig:
    setup: str = "rav4"            # fleet set-up reported as `mpg`: "rav4" or "paper-code"

    def __post_init__(self):
        check_choice("setup", self.setup, ENERGY_SETUPS)


@dataclass(frozen=True)
class ScenarioConfig:
    name: str = "custom"
    road: RoadConfig = field(default_factory=RoadConfig)
    ring: RingConfig = field(default_factory=RingConfig)
    idm: IDMParams = field(default_factory=IDMParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    lane_change: LaneChangeParams = field(default_factory=LaneChangeParams)
    inflow: InflowConfig = field(default_factory=InflowConfig)
    av: AVConfig = field(default_factory=AVConfig)
    obs: ObsConfig = field(default_factory=ObsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)

    def __post_init__(self):
        every = self.obs.every / self.sim.dt
        if abs(every - round(every)) > 1e-9 or round(every) < 1:
            raise ConfigError(f"obs.every={self.obs.every:g} must be a whole number (at least 1) of "
                              f"sim.dt={self.sim.dt:g} s steps", "obs.every")
        if self.road.kind == "ring":
            spacing = self.ring.length / self.ring.vehicles
            if spacing - self.vehicle.length < RING_CLEARANCE:
                raise ConfigError(
                    f"ring.length={self.ring.length!r} is too short for ring.vehicles={self.ring.vehicles}: "
                    f"spacing must exceed vehicle.length={self.vehicle.length:g} m by {RING_CLEARANCE:g} m",
                    "ring.length")
            limit = 1.0 - (self.vehicle.length + RING_CLEARANCE) / spacing
            if abs(self.ring.perturbation) >= limit:
                raise ConfigError(f"ring.perturbation={self.ring.perturbation:g} would overlap a neighbour at this "
                                  f"density; allowed (-{limit:.3g}, {limit:.3g})", "ring.perturbation")

    @property
    def is_ring(self):
        return self.road.kind == "ring"

    def capacity(self):
        """Vehicle slots per scenario: more than can fit bumper to bumper, so slots never run out."""
        if self.is_ring:
            return self.ring.vehicles * self.road.lanes
        return int(math.ceil(self.road.length / self.vehicle.length) + 1) * self.road.lanes

    def control_range(self):
        """[start, end) positions where AVs use their controller and metrics are taken [m]."""
        if self.is_ring:
            return 0.0, self.ring.length
        return self.road.entry_length, self.road.slow_start

    def with_controller(self, controller, policy=""):
        """The same scenario with its AVs run by `controller` ("idm" is the all-human baseline); a
        policy file only for the "policy" controller."""
        return replace(self, av=replace(self.av, controller=controller, policy=policy if controller == "policy" else ""))


# ---- dotted-path access ---------------------------------------------------------------------

def to_dict(cfg):
    """Nested plain dict of every resolved value."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if is_dataclass(v) else v
    return out


def from_dict(d, base=None):
    """Rebuild a ScenarioConfig from `to_dict` output (unknown keys are errors)."""
    flat = dict(_flatten(d))
    return apply_overrides(base or ScenarioConfig(), flat)


def _flatten(d, prefix=""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _flatten(v, key + ".")
        else:
            yield key, v


def known_keys(cfg=None, prefix=""):
    """Every dotted key of the config tree."""
    cfg = cfg or ScenarioConfig()
    keys = []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            keys += known_keys(v, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def _parse(key, raw, typ):
    if not isinstance(raw, str):
        if isinstance(raw, bool):
            if typ is bool:
                return raw
        elif typ is bool and isinstance(raw, int) and raw in (0, 1):
            return bool(raw)
        elif typ is float and isinstance(raw, (int, float)):
            return float(raw)
        elif typ is int and isinstance(raw, int):
            return raw
        elif typ is str and isinstance(raw, str):
            return raw
        raise ConfigError(f"{key}={raw!r} is not a valid {typ.__name__}")
    try:
        if typ is bool:
            low = raw.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        return str(raw)
    except ValueError:
        raise ConfigError(f"{key}={raw!r} is not a valid {typ.__name__}") from None


def apply_overrides(cfg, overrides):
    """Return cfg with every dotted KEY=VALUE applied at once, then validated.

    All keys are set before any config is rebuilt, so the order of the overrides never matters
    (`ring.vehicles=100` with `ring.length=1000` works either way). Unknown keys and bad values
    raise ConfigError."""
    tree = _tree(cfg)
    for key, raw in overrides.items():
        node, typ = tree, type(cfg)
        parts = key.split(".")
        for depth, part in enumerate(parts):
            names = {f.name: f for f in fields(typ)}
            if part not in names:
                where = ".".join(parts[:depth])
                raise ConfigError(f"unknown key {key!r}; known keys{' under ' + where if where else ''}: "
                                  f"{', '.join(sorted(names))}")
            ftype = names[part].type
            last = depth == len(parts) - 1
            if is_dataclass(ftype):
                if last:
                    raise ConfigError(f"{key!r} is a group; set one of its fields, e.g. {key}.{fields(ftype)[0].name}")
                node, typ = node[part], ftype
            elif not last:
                raise ConfigError(f"unknown key {key!r}; {'.'.join(parts[:depth + 1])} has no sub-keys")
            else:
                node[part] = _parse(key, raw, ftype)
    return _build(type(cfg), tree)


def _tree(obj):
    return {f.name: (_tree(getattr(obj, f.name)) if is_dataclass(getattr(obj, f.name)) else getattr(obj, f.name))
            for f in fields(obj)}


def _build(cls, tree):
    kw = {}
    for f in fields(cls):
        if is_dataclass(f.type):
            try:
                kw[f.name] = _build(f.type, tree[f.name])
            except ConfigError as e:
                raise e.within(f.name) from None
        else:
            kw[f.name] = tree[f.name]
    return cls(**kw)


def parse_set_args(items):
    """['idm.a=1.0', ...] -> {'idm.a': '1.0', ...}."""
    out = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r} must have the form KEY=VALUE, e.g. idm.a=1.0")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out
