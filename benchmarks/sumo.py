"""What the SUMO benchmarks (benchmarks.vs_sumo, benchmarks.sumo_twin) say to SUMO: finding it,
writing the scenario files, its options and modes, starting libsumo, subscribing and reading back.

docs/benchmarks.md describes the scenario and SUMO's semantics.
"""
import contextlib
import importlib
import math
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import numpy as np

from microsim import geometry

MAX_DEPART_DELAY = 60.0   # [s] SUMO drops a vehicle that waited this long to enter; bounds the backlog
LEADER_RANGE = 2000.0     # [m] Flow's subscribeLeader distance
SPEED_MODE = 32           # [-] SUMO speed mode "all checks off": SUMO applies the commanded speed as given
LC_MODE_HUMAN = 1621      # [-] SUMO's default lane-change mode (LC2013 strategic/cooperative/speed gain/keep right)
LC_MODE_NONE = 0          # [-] no lane changes
LC_MODE_STRATEGIC = 513   # [-] strategic changes only (bits 0-1: 1), respecting others' gaps (bits 8-9: 2)
SLOW_DOWN_S = 1e-3        # [s] slowDown duration: shorter than a step, so the speed is reached within it
STATE_PRECISION = 12      # [digits] of positions and speeds in a saved state (SUMO's default is 2)
MAIN_EDGE = "main"        # edge id of the road before the slow segment
SLOW_EDGE = "slow"        # edge id of the slow segment
SEGMENT_EDGE = "seg{}"    # edge id of segment k of a road of segments (road.segments)
VTYPE = "human"           # vType id of every vehicle
SPEED_FACTOR_FLOW = "normc(1,0.1,0.2,2)"   # the authors' vType speedFactor (docs/flow_networks.json)
INSTALL_HINT = "pip install -e '.[bench]'"
SUMO_HINT = "pip install eclipse-sumo, or put SUMO's bin on PATH or set SUMO_HOME"
NETCONVERT_TIMEOUT_S = 300.0   # [s]
VERSION_TIMEOUT_S = 60.0       # [s] `sumo --version`
LENGTH_TOL = 1e-6              # [m] an edge netconvert built longer or shorter than this is an error
LOG_TAIL_LINES = 12            # [-] lines of SUMO's log kept in the JSON


# ---- finding SUMO --------------------------------------------------------------------------

@dataclass
class SumoTools:
    """Where SUMO's binaries and libsumo are, or why a mode cannot run."""
    sumo: str = None              # path of the sumo binary
    home: str = None              # SUMO_HOME (data and XML schemas) handed to SUMO
    netconvert: str = None        # path of netconvert
    libsumo: object = None        # the imported libsumo module
    versions: dict = field(default_factory=dict)
    cli_skip: str = None          # reason the binary run is skipped, or None
    lib_skip: str = None          # reason the libsumo run is skipped, or None


def _dist_version(name):
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _binary(name, home):
    if home:
        p = Path(home) / "bin" / name
        if p.is_file() and os.access(p, os.X_OK):
            return str(p)
    return shutil.which(name)


def _sumo_home():
    """The `sumo` package's SUMO_HOME (eclipse-sumo), else $SUMO_HOME."""
    try:
        return getattr(importlib.import_module("sumo"), "SUMO_HOME", None)
    except ImportError:
        return os.environ.get("SUMO_HOME")


def _check_binary(t):
    """Record `sumo --version`; a binary that does not run is dropped with the reason."""
    try:
        out = subprocess.run([t.sumo, "--version"], capture_output=True, text=True, timeout=VERSION_TIMEOUT_S).stdout
        t.versions["sumo_binary"] = out.splitlines()[0].strip() if out else None
    except (OSError, subprocess.SubprocessError) as e:
        t.versions["sumo_binary"] = None
        t.sumo = None
        t.cli_skip = f"the sumo binary did not run: {e}"


def _import_libsumo(t):
    try:
        t.libsumo = importlib.import_module("libsumo")
        t.versions["libsumo_api"] = list(t.libsumo.getVersion())
    except (ImportError, OSError) as e:  # OSError: a wheel whose shared libraries do not load
        t.libsumo = None
        t.lib_skip = f"libsumo is not installed ({e}; pip install libsumo)"


def find_sumo():
    """Locate sumo and netconvert (the `sumo` package's SUMO_HOME, else $SUMO_HOME, else PATH) and libsumo."""
    home = _sumo_home()
    t = SumoTools(home=home, sumo=_binary("sumo", home), netconvert=_binary("netconvert", home))
    t.versions = {"eclipse-sumo": _dist_version("eclipse-sumo"), "libsumo": _dist_version("libsumo"),
                  "sumo_home": home}
    if t.sumo:
        _check_binary(t)
    missing = [n for n, p in (("sumo", t.sumo), ("netconvert", t.netconvert)) if p is None]
    if missing and t.cli_skip is None:
        t.cli_skip = f"SUMO is not installed: no {' and no '.join(missing)} found ({SUMO_HINT})"
    _import_libsumo(t)
    if t.netconvert is None:
        no_net = f"SUMO is not installed: no netconvert to build the network ({SUMO_HINT})"
        t.lib_skip = f"{t.lib_skip}; {no_net}" if t.lib_skip else no_net
    return t


def sumo_env(tools):
    """The environment for SUMO's binaries: SUMO_HOME set, so that SUMO finds its schemas and does not warn."""
    env = dict(os.environ)
    if tools.home and not env.get("SUMO_HOME"):
        env["SUMO_HOME"] = str(tools.home)
    return env


# ---- the scenario files --------------------------------------------------------------------

class Scenario(NamedTuple):
    """The files of one SUMO scenario and what reading SUMO's positions back needs."""
    net: str                  # the network file
    routes: str               # the routes file (vType and flows)
    folder: str               # where every file of the run goes
    edges: list               # edge ids, upstream first
    offsets: dict             # edge id -> position of its start on the road [m]
    limits: dict              # edge id -> speed limit [m/s]
    max_depart_delay: float   # SUMO's --max-depart-delay [s]
    end: float                # end of the run: warm-up + horizon [s]
    first: dict = None        # edge id -> the road's index of the edge's SUMO lane 0 [-]
    lane_ends: dict = None    # edge id -> per SUMO lane, where its lane ends, +inf if it runs to the road's end [m]
    slow: str = None          # edge id of the slow segment, None without one


class Edge(NamedTuple):
    """One SUMO edge: a segment of the road (the straight road: `main` and `slow`)."""
    id: str
    start: float    # [m]
    end: float      # [m]
    limit: float    # speed limit [m/s]
    lanes: int      # [-]
    first: int      # the road's index of the edge's SUMO lane 0 (its rightmost) [-]
    ramp: float     # on-ramp inflow into SUMO lane 0 at the edge's start [veh/h], 0 without a ramp

    @property
    def last(self):
        return self.first + self.lanes - 1


def _fmt(v):
    return f"{float(v):.10g}"


def road_edges(road):
    """The Edges of the road: one per segment of road.segments (ids seg0, seg1, ...; positions the
    running sums of the lengths, as geometry.layout), else `main` and the slow segment's `slow`."""
    if not road.segments:
        edges = [Edge(MAIN_EDGE, 0.0, road.slow_start, road.speed_limit, road.lanes, 0, 0.0)]
        if road.slow_length > 0.0:
            edges.append(Edge(SLOW_EDGE, road.slow_start, road.length, road.end_speed, road.lanes, 0, 0.0))
        return edges
    edges, start = [], 0.0
    for k, s in enumerate(geometry.parse(road.segments)):
        end = start + s.length
        limit = road.end_speed if s.limit != s.limit else s.limit   # nan: the slow segment
        edges.append(Edge(SEGMENT_EDGE.format(k), start, end, limit, s.lanes, s.first, s.ramp))
        start = end
    return edges


def lane_links(edges):
    """(from edge, its SUMO lane, to edge, its SUMO lane) of every lane that goes on from one edge to
    the next: the same road index on both. A lane that ends has none; an added lane none from behind."""
    return [(a.id, l - a.first, b.id, l - b.first) for a, b in zip(edges, edges[1:])
            for l in range(max(a.first, b.first), min(a.last, b.last) + 1)]


def lane_ends(road, edges):
    """edge id -> per SUMO lane, the end E of its road lane's interval (docs/model.md section 4) [m]."""
    lay = road.layout()
    out = {}
    for e in edges:
        ends = []
        for l in range(e.first, e.last + 1):
            iv = [E for S, E in lay.intervals[l] if S <= e.start < E]
            ends.append(iv[0] if iv else math.inf)
        out[e.id] = tuple(ends)
    return out


def _write_network(folder, edges, tools, links=None):
    """Nodes and edges as plain XML (and, with links, the lane-to-lane connections), then netconvert;
    checks the edges' lengths and that the connections are exactly `links`. Returns the net file."""
    nodes = [0.0] + [e.end for e in edges]
    (folder / "road.nod.xml").write_text(
        "<nodes>\n" + "".join(f'    <node id="n{k}" x="{_fmt(x)}" y="0" type="priority"/>\n'
                              for k, x in enumerate(nodes)) + "</nodes>\n")
    (folder / "road.edg.xml").write_text(
        "<edges>\n" + "".join(
            f'    <edge id="{e.id}" from="n{k}" to="n{k + 1}" numLanes="{e.lanes}" speed="{_fmt(e.limit)}" '
            f'length="{_fmt(e.end - e.start)}" spreadType="center"/>\n' for k, e in enumerate(edges)) + "</edges>\n")
    net = folder / "road.net.xml"
    cmd = [tools.netconvert, "--node-files", str(folder / "road.nod.xml"), "--edge-files", str(folder / "road.edg.xml"),
           "--output-file", str(net), "--no-internal-links", "true", "--no-turnarounds", "true",
           "--offset.disable-normalization", "true", "--no-warnings", "true"]
    if links is not None:
        (folder / "road.con.xml").write_text(
            "<connections>\n" + "".join(f'    <connection from="{a}" to="{b}" fromLane="{i}" toLane="{j}"/>\n'
                                        for a, i, b, j in links) + "</connections>\n")
        cmd += ["--connection-files", str(folder / "road.con.xml")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=NETCONVERT_TIMEOUT_S, env=sumo_env(tools))
    if done.returncode != 0 or not net.exists():
        raise RuntimeError(f"netconvert failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    root = ET.parse(net).getroot()
    lengths = {e.get("id"): float(e.find("lane").get("length"))
               for e in root.iter("edge") if e.get("function") != "internal"}
    for e in edges:
        if abs(lengths[e.id] - (e.end - e.start)) > LENGTH_TOL:
            raise RuntimeError(f"netconvert made edge {e.id} {lengths[e.id]} m long, expected {e.end - e.start} m")
    if links is not None:
        built = sorted((c.get("from"), int(c.get("fromLane")), c.get("to"), int(c.get("toLane")))
                       for c in root.iter("connection") if not c.get("from").startswith(":"))
        if built != sorted(links):
            raise RuntimeError(f"netconvert connected the lanes {built}, expected {sorted(links)}")
    return net


def _vtype(cfg, speed_factor=None):
    """The IDM vType of every vehicle (docs/benchmarks.md); speed_factor a SUMO distribution such as
    SPEED_FACTOR_FLOW instead of every vehicle's factor 1."""
    idm, veh = cfg.idm, cfg.vehicle
    factor = 'speedFactor="1" speedDev="0"' if speed_factor is None else f'speedFactor="{speed_factor}"'
    return (f'    <vType id="{VTYPE}" vClass="passenger" carFollowModel="IDM" laneChangeModel="LC2013" '
            f'accel="{_fmt(idm.a)}" decel="{_fmt(idm.b)}" emergencyDecel="{_fmt(veh.emergency_decel)}" '
            f'tau="{_fmt(idm.T)}" minGap="{_fmt(idm.s0)}" delta="{_fmt(idm.delta)}" stepping="{_fmt(cfg.sim.dt)}" '
            f'length="{_fmt(veh.length)}" maxSpeed="{_fmt(idm.v0)}" {factor} sigma="0" '
            f'collisionMinGapFactor="0"/>\n')


def _period(rate, headways):
    """SUMO's flow period: the headway [s], or exponential headways at rate [veh/h]."""
    return _fmt(3600.0 / rate) if headways == "deterministic" else f"exp({_fmt(rate / 3600.0)})"


def _flows(cfg, end, edges):
    """One <flow> per lane of the first edge, the lanes staggered as microsim's deterministic inflow,
    then one per on-ramp on its edge's SUMO lane 0 (route ramp<k>), half a headway in."""
    inflow = cfg.inflow
    deterministic = inflow.headways == "deterministic"
    out = ""
    e0 = edges[0]
    if inflow.rate > 0:
        headway = 3600.0 / inflow.rate   # [s]
        for k in range(e0.lanes):
            l = e0.first + k
            begin = headway * (k + 0.5) / e0.lanes if deterministic else 0.0
            out += (f'    <flow id="lane{l}" type="{VTYPE}" route="road" begin="{_fmt(begin)}" end="{_fmt(end)}" '
                    f'period="{_period(inflow.rate, inflow.headways)}" departLane="{k}" departPos="0" '
                    f'departSpeed="{_fmt(inflow.depart_speed)}"/>\n')
    for k, e in enumerate(edges):
        if e.ramp > 0:
            begin = 0.5 * 3600.0 / e.ramp if deterministic else 0.0
            out += (f'    <flow id="ramp{k}" type="{VTYPE}" route="ramp{k}" begin="{_fmt(begin)}" end="{_fmt(end)}" '
                    f'period="{_period(e.ramp, inflow.headways)}" departLane="0" departPos="0" '
                    f'departSpeed="{_fmt(inflow.ramp_speed)}"/>\n')
    return out


def _routes(edges):
    """The route of the main inflow, then one per on-ramp from its edge on."""
    ids = [e.id for e in edges]
    out = f'    <route id="road" edges="{" ".join(ids)}"/>\n'
    out += "".join(f'    <route id="ramp{k}" edges="{" ".join(ids[k:])}"/>\n'
                   for k, e in enumerate(edges) if e.ramp > 0)
    return out


def routes_xml(cfg, edges, end, speed_factor=None):
    """The routes file: the vType, the routes and the flows, to `end` [s]."""
    return "<routes>\n" + _vtype(cfg, speed_factor) + _routes(edges) + _flows(cfg, end, edges) + "</routes>\n"


def sumo_scenario(cfg, folder, tools, max_depart_delay=MAX_DEPART_DELAY, speed_factor=None):
    """Write the preset as SUMO plain XML and build the net with netconvert: a Scenario. A road of
    segments has one edge per segment, its lanes connected by road index (docs/benchmarks.md)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    edges = road_edges(cfg.road)
    net = _write_network(folder, edges, tools, lane_links(edges) if cfg.road.segments else None)
    end = cfg.sim.warmup + cfg.sim.horizon
    routes = folder / "road.rou.xml"
    routes.write_text(routes_xml(cfg, edges, end, speed_factor))
    slow = edges[-1].id if cfg.road.slow_start < cfg.road.length else None
    return Scenario(net=str(net), routes=str(routes), folder=str(folder), edges=[e.id for e in edges],
                    offsets={e.id: e.start for e in edges}, limits={e.id: e.limit for e in edges},
                    max_depart_delay=max_depart_delay, end=end, first={e.id: e.first for e in edges},
                    lane_ends=lane_ends(cfg.road, edges), slow=slow)


# ---- options, and what SUMO writes ---------------------------------------------------------

def sumo_options(cfg, scen, stats_file, seed=0, state=None):
    """Command-line options shared by the binary and libsumo runs; with a saved state, the run starts
    from it (--load-state, --begin at its time cfg.sim.warmup)."""
    begin = ["--begin", "0"] if state is None else ["--begin", _fmt(cfg.sim.warmup), "--load-state", str(state)]
    return ["--net-file", scen.net, "--route-files", scen.routes,
            *begin, "--end", _fmt(scen.end),
            "--step-length", _fmt(cfg.sim.dt), "--step-method.ballistic", "true",
            "--time-to-teleport", "-1", "--max-depart-delay", _fmt(scen.max_depart_delay),
            "--seed", str(seed), "--no-step-log", "true", "--no-warnings", "true",
            "--duration-log.statistics", "true", "--statistic-output", str(stats_file)]


def state_options():
    """Options of a saveState that a loadState continues exactly: full precision, the RNG states kept."""
    return ["--save-state.precision", str(STATE_PRECISION), "--save-state.rng", "true"]


def _num(v):
    try:
        f = float(v)
        return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f
    except ValueError:
        return v


def parse_statistics(path):
    """SUMO's --statistic-output as a flat dict of the elements we use."""
    root = ET.parse(path).getroot()
    out = {}
    for tag in ("vehicles", "teleports", "safety", "vehicleTripStatistics", "performance"):
        el = root.find(tag)
        if el is not None:
            out[tag] = {k: _num(v) for k, v in el.attrib.items()}
    return out


def unserved(stats):
    """(waiting to enter, dropped by --max-depart-delay) from parse_statistics; (None, None) without the counts."""
    v = stats.get("vehicles", {})
    loaded, inserted, waiting = v.get("loaded"), v.get("inserted"), v.get("waiting")
    if None in (loaded, inserted, waiting):
        return None, None
    return waiting, loaded - inserted - waiting


def read_summary(path):
    """The vehicles running in each step, from SUMO's --summary-output [-]."""
    running = []
    for _, el in ET.iterparse(path):
        if el.tag == "step":
            running.append(int(el.get("running")))
            el.clear()
    return np.array(running, np.int64)


def log_tail(path, lines=LOG_TAIL_LINES):
    """The last lines of a log that quiet_stdout wrote."""
    return Path(path).read_text(errors="replace").strip().splitlines()[-lines:]


# ---- libsumo -------------------------------------------------------------------------------

def start_libsumo(tools, options):
    """libsumo.start(sumo + options), with SUMO_HOME set while SUMO reads it at start (as sumo_env)."""
    old_home = os.environ.get("SUMO_HOME")
    if tools.home and not old_home:
        os.environ["SUMO_HOME"] = str(tools.home)
    try:
        tools.libsumo.start([tools.sumo or "sumo"] + options)
    finally:
        if old_home is None:
            os.environ.pop("SUMO_HOME", None)


@contextlib.contextmanager
def quiet_stdout(log_path):
    """Send what SUMO's C++ side prints (start banner, end-of-run report) to log_path, not the terminal."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(log_path, "ab") as f:
        os.dup2(f.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)


def subscribe_departures(ls):
    """Subscribe to the ids of the vehicles that depart and arrive in each step."""
    ls.simulation.subscribe((ls.VAR_DEPARTED_VEHICLES_IDS, ls.VAR_ARRIVED_VEHICLES_IDS))


def departures(ls):
    """(departed ids, arrived ids) of the last step, from subscribe_departures."""
    sim = ls.simulation.getSubscriptionResults()
    return sim[ls.VAR_DEPARTED_VEHICLES_IDS], sim[ls.VAR_ARRIVED_VEHICLES_IDS]


def subscribe_vehicle(ls, vid):
    """Flow's per-vehicle subscription: lane index, lane position, road id, speed, and the leader
    within LEADER_RANGE."""
    ls.vehicle.subscribe(vid, (ls.VAR_LANE_INDEX, ls.VAR_LANEPOSITION, ls.VAR_ROAD_ID, ls.VAR_SPEED))
    ls.vehicle.subscribeLeader(vid, LEADER_RANGE)


def control_vehicle(ls, vid, lc_mode):
    """Subscribe a vehicle and hand its speed to Python (SPEED_MODE); its lane changes by lc_mode."""
    subscribe_vehicle(ls, vid)
    ls.vehicle.setSpeedMode(vid, SPEED_MODE)
    ls.vehicle.setLaneChangeMode(vid, lc_mode)


def on_road(ls):
    """(vehicles on the road, vehicles waiting to enter)."""
    return ls.vehicle.getIDCount(), len(ls.simulation.getPendingVehicles())


# ---- reading every vehicle at once ---------------------------------------------------------

class Fleet(NamedTuple):
    """The vehicles on the road at one reading, in SUMO's getIDList order."""
    ids: list               # vehicle ids
    index: dict             # id -> row
    v: np.ndarray           # speed [m/s]
    x: np.ndarray           # front bumper position from the road's start [m]
    lane: np.ndarray        # the road's lane index (SUMO's index on the edge + the edge's first) [-]
    limit: np.ndarray       # speed limit of the vehicle's edge [m/s]
    on_slow: np.ndarray     # on the slow edge [-]
    has_leader: np.ndarray  # a leader within LEADER_RANGE [-]
    gap: np.ndarray         # bumper-to-bumper gap to the leader, 0 without one [m]
    v_lead: np.ndarray      # leader's speed, 0 without one [m/s]
    lane_end: np.ndarray    # where the vehicle's lane ends, +inf if it runs to the road's end [m]


def _subscribed(ls, offsets):
    """(id, subscription results) of every vehicle on the road; each must be subscribed and on an edge of the road.

    The vehicles are SUMO's getIDList: libsumo keeps the last results of vehicles that are gone
    (arrived, or of the run before a loadState or the session before a start) among the fresh ones."""
    res = ls.vehicle.getAllSubscriptionResults()
    try:
        on = [(vid, res[vid]) for vid in ls.vehicle.getIDList()]
    except KeyError as e:
        raise RuntimeError(f"vehicle {e} is on the road but not subscribed; every vehicle is subscribed "
                           "on departure and after loadState") from None
    road = ls.VAR_ROAD_ID
    off = [vid for vid, o in on if o[road] not in offsets]
    if off:   # teleporting (SUMO's collision action) or on an internal edge, which this network has not
        raise RuntimeError(f"vehicles {off[:5]} are off the road's edges {sorted(offsets)} "
                           f"(roads {sorted({o[road] for _, o in on if o[road] not in offsets})})")
    return on


def _leaders(ls, obs, index, v, min_gap):
    """(has a leader, bumper-to-bumper gap [m], leader's speed [m/s]); SUMO's leader distance leaves out minGap."""
    n = len(obs)
    leaders = [o[ls.VAR_LEADER] for o in obs]   # (id, gap - minGap), ("", -1) without a leader
    try:
        li = np.fromiter((index[l[0]] if l and l[0] else -1 for l in leaders), np.int64, n)
    except KeyError as e:
        raise RuntimeError(f"SUMO reports leader {e} that is not subscribed; every vehicle is subscribed "
                           "on departure and after loadState") from None
    has = li >= 0
    gap = np.where(has, np.fromiter((l[1] if l and l[0] else 0.0 for l in leaders), np.float64, n) + min_gap, 0.0)
    v_lead = np.where(has, v[np.maximum(li, 0)] if n else v, 0.0)
    return has, gap, v_lead


def read_fleet(ls, scen, min_gap):
    """The state of every vehicle on the road, from one getAllSubscriptionResults call."""
    on = _subscribed(ls, scen.offsets)
    ids = [vid for vid, _ in on]
    obs = [o for _, o in on]
    n = len(ids)
    roads = [o[ls.VAR_ROAD_ID] for o in obs]
    v = np.fromiter((o[ls.VAR_SPEED] for o in obs), np.float64, n)
    x = (np.fromiter((o[ls.VAR_LANEPOSITION] for o in obs), np.float64, n)
         + np.fromiter((scen.offsets[r] for r in roads), np.float64, n))
    limit = np.fromiter((scen.limits[r] for r in roads), np.float64, n)
    on_slow = np.fromiter((r == scen.slow for r in roads), bool, n)
    sumo_lane = [o[ls.VAR_LANE_INDEX] for o in obs]
    first, ends = scen.first or {}, scen.lane_ends or {}
    lane = np.fromiter((j + first.get(r, 0) for j, r in zip(sumo_lane, roads)), np.int64, n)
    lane_end = np.fromiter((ends[r][j] if r in ends else math.inf for j, r in zip(sumo_lane, roads)), np.float64, n)
    index = {vid: j for j, vid in enumerate(ids)}
    has, gap, v_lead = _leaders(ls, obs, index, v, min_gap)
    return Fleet(ids, index, v, x, lane, limit, on_slow, has, gap, v_lead, lane_end)
