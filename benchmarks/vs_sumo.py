"""The i210 scenario in SUMO (command-line binary, then libsumo stepped from Python) and in microsim, side by side.

    python -m benchmarks.vs_sumo [--out DIR] [--horizon S] [--warmup S] [--quick]

One run, one mode after the other, on the same machine:

1. SUMO's `sumo` binary on the scenario below, warm-up + horizon seconds of simulated time.
   Wall time is the whole process (it also loads the 2-edge network, a few ms); SUMO's own
   report of its simulation loop is in the JSON.
2. libsumo stepped from Python the way Flow drove SUMO: one `simulationStep()` per step, a
   simulation subscription to the departed and arrived vehicle ids, and every vehicle
   subscribed on departure to its speed, lane position, road id, lane index and leader
   (`subscribeLeader(id, 2000)`), its results read back one vehicle at a time every step
   (Flow's TraCIVehicle.update). The section statistics come from those readings. Wall time is
   the stepping loop; the part spent inside `simulationStep()` (SUMO's step plus evaluating the
   subscriptions, leader searches included) is reported too.
3. microsim: `simulate(cfg, threads=2, use_cache=False)`, then on 1 thread; the wall time is
   the warm-up loop plus the evaluation loop (`Result.warmup_wall_s + Result.wall_s`), best of
   --repeats, after an untimed pilot run. Behaviour comes from one more run that records every
   step of the evaluation window (the same numbers: results do not depend on threads), and from
   a run with the acceleration noise off (SUMO's IDM has none).

Each row also reports CPU seconds (child-process CPU for the binary, process CPU for the
others), which the other jobs on a shared machine disturb less than wall time.

The SUMO scenario is generated from the `i210` preset into a temporary directory: nodes at
0, road.slow_start and road.length on a straight line (netconvert, no internal links), edge
`main` (road.lanes lanes, road.speed_limit) and edge `slow` (road.end_speed); one <flow> per
lane, departLane fixed, departPos 0 (front bumper at 0, as microsim inserts), departSpeed =
inflow.depart_speed, deterministic `period` = 3600/inflow.rate with the lanes staggered as in
microsim (first arrival of lane l at headway*(l + 0.5)/lanes); vType IDM with a=accel,
b=decel, T=tau, s0=minGap, delta, length, maxSpeed=v0, speedFactor 1, speedDev 0,
emergencyDecel=vehicle.emergency_decel, stepping=sim.dt (one IDM evaluation per step, as
microsim; SUMO's default 0.25 s would take two sub-steps), collisionMinGapFactor 0 (only an
actual overlap is a collision, as in microsim), LC2013 with its defaults. SUMO runs with
--step-length sim.dt --step-method.ballistic, --time-to-teleport -1 (microsim never
teleports), --max-depart-delay (default 60 s) so that the insertion backlog stays bounded,
--no-warnings, --statistic-output and --duration-log.statistics; the binary run also writes
--summary-output (one line per step: vehicles running and waiting), the only per-step output,
from which its vehicle-updates are summed.

Vehicle-updates per second = sum over steps of the vehicles on the road / wall seconds
(docs/style.md). Behaviour is measured in the studied section before the slow segment (the control
range [road.entry_length, road.slow_start)) over the evaluation window (the `horizon` seconds
after `warmup`): mean and standard deviation of speed over vehicle-steps, the fraction of
vehicle-steps below 1 m/s and above 8 m/s ("stop-and-go" when both exceed 5 %), and the
outflow at the downstream end [veh/h/lane].

If the `eclipse-sumo` or `libsumo` packages are missing, that SUMO mode is skipped with a
printed message and a `skipped` entry (with the reason) in the JSON; microsim always runs.

Writes DIR/vs_sumo.json and DIR/vs_sumo.txt (default DIR: out/bench).
"""
import importlib
import math
import os
import resource
import shutil
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import load_average, machine_info
from benchmarks.report import finish, fmt_value, log
from benchmarks.timing import best_of
from microsim import scenarios
from microsim.accumulators import VEH_UPDATES
from microsim.config import ScenarioConfig
from microsim.simulate import set_threads, simulate
from microsim.output.table import render

PRESET = "i210"
MAX_DEPART_DELAY = 60.0   # [s] SUMO drops a vehicle that waited this long to enter; bounds the backlog
SLOW_SPEED = 1.0          # [m/s] a vehicle-step below this counts as stopped
FAST_SPEED = 8.0          # [m/s] a vehicle-step above this counts as moving freely
WAVE_SHARE = 0.05         # [-] stop-and-go when both shares exceed this
LEADER_RANGE = 2000.0     # [m] Flow's subscribeLeader distance
QUICK = dict(warmup=60.0, horizon=30.0, repeats=1)
FULL = dict(repeats=3)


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


def find_sumo():
    """Locate sumo and netconvert (the `sumo` package's SUMO_HOME, else $SUMO_HOME, else PATH) and libsumo."""
    t = SumoTools()
    home = None
    try:
        sumo_pkg = importlib.import_module("sumo")
        home = getattr(sumo_pkg, "SUMO_HOME", None)
    except ImportError:
        home = os.environ.get("SUMO_HOME")
    t.home = home
    t.sumo, t.netconvert = _binary("sumo", home), _binary("netconvert", home)
    t.versions = {"eclipse-sumo": _dist_version("eclipse-sumo"), "libsumo": _dist_version("libsumo"),
                  "sumo_home": home}
    if t.sumo:
        try:
            out = subprocess.run([t.sumo, "--version"], capture_output=True, text=True, timeout=60).stdout
            t.versions["sumo_binary"] = out.splitlines()[0].strip() if out else None
        except (OSError, subprocess.SubprocessError) as e:
            t.versions["sumo_binary"] = None
            t.sumo = None
            t.cli_skip = f"the sumo binary did not run: {e}"
    hint = "pip install eclipse-sumo, or put SUMO's bin on PATH or set SUMO_HOME"
    missing = [n for n, p in (("sumo", t.sumo), ("netconvert", t.netconvert)) if p is None]
    no_net = f"SUMO is not installed: no netconvert to build the network ({hint})" if t.netconvert is None else None
    if missing and t.cli_skip is None:
        t.cli_skip = f"SUMO is not installed: no {' and no '.join(missing)} found ({hint})"
    try:
        t.libsumo = importlib.import_module("libsumo")
        t.versions["libsumo_api"] = list(t.libsumo.getVersion())
    except (ImportError, OSError) as e:  # OSError: a wheel whose shared libraries do not load
        t.libsumo = None
        t.lib_skip = f"libsumo is not installed ({e}; pip install libsumo)"
    if no_net:
        t.lib_skip = f"{t.lib_skip}; {no_net}" if t.lib_skip else no_net
    return t


# ---- the SUMO scenario ---------------------------------------------------------------------

def _env(tools):
    """The environment for SUMO's binaries: SUMO_HOME set, so that SUMO finds its schemas and does not warn."""
    env = dict(os.environ)
    if tools.home and not env.get("SUMO_HOME"):
        env["SUMO_HOME"] = str(tools.home)
    return env


def start_libsumo(tools, options):
    """libsumo.start(options), with SUMO_HOME set while SUMO reads it at start (as the binary gets it, _env)."""
    old_home = os.environ.get("SUMO_HOME")
    if tools.home and not old_home:
        os.environ["SUMO_HOME"] = str(tools.home)
    try:
        tools.libsumo.start(options)
    finally:
        if old_home is None:
            os.environ.pop("SUMO_HOME", None)


def _fmt(v):
    return f"{float(v):.10g}"


def sumo_scenario(cfg, folder, tools, max_depart_delay=MAX_DEPART_DELAY):
    """Write the preset as SUMO plain XML, build the net with netconvert; returns the files and edge offsets."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    r, veh, idm, inflow = cfg.road, cfg.vehicle, cfg.idm, cfg.inflow
    cuts = [("main", 0.0, r.slow_start, r.speed_limit)]
    if r.slow_length > 0.0:
        cuts.append(("slow", r.slow_start, r.length, r.end_speed))
    nodes = [0.0] + [c[2] for c in cuts]
    (folder / "road.nod.xml").write_text(
        "<nodes>\n" + "".join(f'    <node id="n{k}" x="{_fmt(x)}" y="0" type="priority"/>\n'
                              for k, x in enumerate(nodes)) + "</nodes>\n")
    (folder / "road.edg.xml").write_text(
        "<edges>\n" + "".join(
            f'    <edge id="{eid}" from="n{k}" to="n{k + 1}" numLanes="{r.lanes}" speed="{_fmt(v)}" '
            f'length="{_fmt(b - a)}" spreadType="center"/>\n' for k, (eid, a, b, v) in enumerate(cuts)) + "</edges>\n")
    net = folder / "road.net.xml"
    cmd = [tools.netconvert, "--node-files", str(folder / "road.nod.xml"), "--edge-files", str(folder / "road.edg.xml"),
           "--output-file", str(net), "--no-internal-links", "true", "--no-turnarounds", "true",
           "--offset.disable-normalization", "true", "--no-warnings", "true"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env(tools))
    if done.returncode != 0 or not net.exists():
        raise RuntimeError(f"netconvert failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    lengths = {e.get("id"): float(e.find("lane").get("length"))
               for e in ET.parse(net).getroot().iter("edge") if e.get("function") != "internal"}
    for eid, a, b, _ in cuts:
        if abs(lengths[eid] - (b - a)) > 1e-6:
            raise RuntimeError(f"netconvert made edge {eid} {lengths[eid]} m long, expected {b - a} m")
    end = cfg.sim.warmup + cfg.sim.horizon
    headway = 3600.0 / inflow.rate if inflow.rate > 0 else math.inf
    period = _fmt(headway) if inflow.headways == "deterministic" else f"exp({_fmt(inflow.rate / 3600.0)})"
    vtype = (f'    <vType id="human" vClass="passenger" carFollowModel="IDM" laneChangeModel="LC2013" '
             f'accel="{_fmt(idm.a)}" decel="{_fmt(idm.b)}" emergencyDecel="{_fmt(veh.emergency_decel)}" '
             f'tau="{_fmt(idm.T)}" minGap="{_fmt(idm.s0)}" delta="{_fmt(idm.delta)}" stepping="{_fmt(cfg.sim.dt)}" '
             f'length="{_fmt(veh.length)}" maxSpeed="{_fmt(idm.v0)}" speedFactor="1" speedDev="0" sigma="0" '
             f'collisionMinGapFactor="0"/>\n')
    flows = ""
    if inflow.rate > 0:
        for l in range(r.lanes):
            begin = headway * (l + 0.5) / r.lanes if inflow.headways == "deterministic" else 0.0
            flows += (f'    <flow id="lane{l}" type="human" route="road" begin="{_fmt(begin)}" end="{_fmt(end)}" '
                      f'period="{period}" departLane="{l}" departPos="0" departSpeed="{_fmt(inflow.depart_speed)}"/>\n')
    routes = folder / "road.rou.xml"
    routes.write_text("<routes>\n" + vtype + f'    <route id="road" edges="{" ".join(c[0] for c in cuts)}"/>\n'
                      + flows + "</routes>\n")
    offsets = {eid: a for eid, a, _, _ in cuts}
    return {"net": str(net), "routes": str(routes), "folder": str(folder), "offsets": offsets,
            "edges": [c[0] for c in cuts], "max_depart_delay": max_depart_delay, "end": end}


def sumo_options(cfg, scen, stats_file, seed=0):
    """Command-line options shared by the binary and libsumo runs."""
    return ["--net-file", scen["net"], "--route-files", scen["routes"],
            "--begin", "0", "--end", _fmt(scen["end"]),
            "--step-length", _fmt(cfg.sim.dt), "--step-method.ballistic", "true",
            "--time-to-teleport", "-1", "--max-depart-delay", _fmt(scen["max_depart_delay"]),
            "--seed", str(seed), "--no-step-log", "true", "--no-warnings", "true",
            "--duration-log.statistics", "true", "--statistic-output", str(stats_file)]


def parse_statistics(path):
    """SUMO's --statistic-output as a flat dict of the elements we use."""
    root = ET.parse(path).getroot()
    out = {}
    for tag in ("vehicles", "teleports", "safety", "vehicleTripStatistics", "performance"):
        el = root.find(tag)
        if el is not None:
            out[tag] = {k: _num(v) for k, v in el.attrib.items()}
    return out


def _num(v):
    try:
        f = float(v)
        return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f
    except ValueError:
        return v


def _unserved(stats):
    """Demand not on the road or through: waiting to enter plus dropped by --max-depart-delay."""
    v = stats.get("vehicles", {})
    loaded, inserted, waiting = v.get("loaded"), v.get("inserted"), v.get("waiting")
    if None in (loaded, inserted, waiting):
        return None, None
    return waiting, loaded - inserted - waiting


def _child_cpu():
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_sumo_cli(cfg, tools, scen):
    """The sumo binary, timed as a whole process; vehicle-updates from its per-step summary."""
    folder = Path(scen["folder"])
    stats, summary = folder / "cli_statistics.xml", folder / "cli_summary.xml"
    cmd = [tools.sumo] + sumo_options(cfg, scen, stats) + ["--summary-output", str(summary)]
    c0 = _child_cpu()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=_env(tools))
    wall = time.perf_counter() - t0
    cpu = _child_cpu() - c0
    if done.returncode != 0:
        raise RuntimeError(f"sumo exited with {done.returncode}: {(done.stderr or done.stdout).strip()[-2000:]}")
    st = parse_statistics(stats)
    running, waiting = [], []
    for _, el in ET.iterparse(summary):
        if el.tag == "step":
            running.append(int(el.get("running")))
            waiting.append(int(el.get("waiting")))
            el.clear()
    running = np.array(running)
    steps = len(running)
    w_steps = cfg.sim.warmup_steps
    pending, discarded = _unserved(st)
    perf = st.get("performance", {})
    return {
        "mode": "sumo binary",
        "threads": 1,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps": steps,
        "vehicle_updates": int(running.sum()),
        "vups": running.sum() / wall if wall > 0 else float("nan"),
        "sumo_reported": {"duration_s": perf.get("clockDuration"), "ups": perf.get("vehicleUpdatesPerSecond")},
        "vehicles_final": int(running[-1]) if steps else 0,
        "vehicles_waiting": pending,
        "vehicles_discarded": discarded,
        "vehicles_end_of_warmup": int(running[w_steps - 1]) if 0 < w_steps <= steps else None,
        "vehicles_mean": float(running.mean()) if steps else 0.0,
        "statistics": st,
        "stderr": done.stderr.strip()[-2000:] or None,
        "command": " ".join(Path(cmd[0]).name if i == 0 else c for i, c in enumerate(cmd)),
    }


class SectionStats:
    """Online sums over the vehicle-steps of the section in the evaluation window."""

    def __init__(self):
        self.n = 0
        self.s_v = 0.0
        self.s_v2 = 0.0
        self.n_slow = 0
        self.n_fast = 0

    def add(self, v):
        v = np.asarray(v, dtype=np.float64)
        self.n += v.size
        self.s_v += float(v.sum())
        self.s_v2 += float((v * v).sum())
        self.n_slow += int((v < SLOW_SPEED).sum())
        self.n_fast += int((v > FAST_SPEED).sum())

    def summary(self):
        n = self.n
        mean = self.s_v / n if n else float("nan")
        var = max(self.s_v2 / n - mean * mean, 0.0) if n else float("nan")
        slow = self.n_slow / n if n else float("nan")
        fast = self.n_fast / n if n else float("nan")
        return {"mean_speed": mean, "speed_std": math.sqrt(var), "vehicle_steps_section": n,
                "share_below_1ms": slow, "share_above_8ms": fast,
                "stop_and_go": bool(n and slow > WAVE_SHARE and fast > WAVE_SHARE)}


def run_libsumo(cfg, tools, scen):
    """libsumo stepped from Python with Flow's per-step subscriptions; section statistics from them."""
    ls = tools.libsumo
    folder = Path(scen["folder"])
    stats = folder / "lib_statistics.xml"
    offsets = scen["offsets"]
    x0, x1 = cfg.road.entry_length, cfg.road.slow_start
    w, H = cfg.sim.warmup_steps, cfg.sim.horizon_steps
    var_ids = (ls.VAR_LANE_INDEX, ls.VAR_LANEPOSITION, ls.VAR_ROAD_ID, ls.VAR_SPEED)
    t_load = time.perf_counter()
    start_libsumo(tools, [tools.sumo or "sumo"] + sumo_options(cfg, scen, stats))
    load_s = time.perf_counter() - t_load
    sec = SectionStats()
    ids, lane_of = set(), {}
    updates, exits, lane_changes, collisions, step_s = 0, 0, 0, 0, 0.0
    on_road_warm = None
    try:
        ls.simulation.subscribe((ls.VAR_DEPARTED_VEHICLES_IDS, ls.VAR_ARRIVED_VEHICLES_IDS))
        c0 = time.process_time()
        t0 = time.perf_counter()
        for k in range(1, w + H + 1):
            ts = time.perf_counter()
            ls.simulationStep()
            step_s += time.perf_counter() - ts
            sim = ls.simulation.getSubscriptionResults()
            for vid in sim[ls.VAR_DEPARTED_VEHICLES_IDS]:
                ls.vehicle.subscribe(vid, var_ids)
                ls.vehicle.subscribeLeader(vid, LEADER_RANGE)
                ids.add(vid)
            arrived = sim[ls.VAR_ARRIVED_VEHICLES_IDS]
            for vid in arrived:
                ids.discard(vid)
                lane_of.pop(vid, None)
            # one read per vehicle, as Flow's TraCIVehicle.update did
            obs = {vid: ls.vehicle.getSubscriptionResults(vid) for vid in ids}
            updates += len(obs)
            collisions += ls.simulation.getCollidingVehiclesNumber()
            if k == w:
                on_road_warm = len(obs)
            if k > w:
                exits += len(arrived)
            if w <= k < w + H:
                v = [o[ls.VAR_SPEED] for o in obs.values()
                     if x0 <= offsets.get(o[ls.VAR_ROAD_ID], -1e9) + o[ls.VAR_LANEPOSITION] < x1]
                sec.add(v)
                for vid, o in obs.items():
                    lane = o[ls.VAR_LANE_INDEX]
                    if lane_of.get(vid, lane) != lane:
                        lane_changes += 1
                    lane_of[vid] = lane
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        pending = len(ls.simulation.getPendingVehicles())
        on_road = ls.vehicle.getIDCount()
    finally:
        ls.close()
    st = parse_statistics(stats)
    _, discarded = _unserved(st)
    return {
        "mode": "libsumo (Flow-style)",
        "threads": 1,
        "wall_s": wall,
        "cpu_s": cpu,
        "simulation_step_s": step_s,
        "load_s": load_s,
        "steps": w + H,
        "vehicle_updates": updates,
        "vups": updates / wall if wall > 0 else float("nan"),
        "vups_step_only": updates / step_s if step_s > 0 else float("nan"),
        "vehicles_final": on_road,
        "vehicles_waiting": pending,
        "vehicles_discarded": discarded,
        "vehicles_end_of_warmup": on_road_warm,
        "vehicles_mean": updates / (w + H),
        "outflow_vph_per_lane": exits / cfg.sim.horizon * 3600.0 / cfg.road.lanes,
        "lane_changes": lane_changes,
        "collisions": collisions,
        **sec.summary(),
        "statistics": st,
        "queries_per_step": "simulation subscription (departed, arrived ids); per vehicle: subscribe(lane index, "
                            f"lane position, road id, speed) + subscribeLeader({LEADER_RANGE:g}) on departure, "
                            "getSubscriptionResults(id) for every vehicle every step",
    }


# ---- microsim ------------------------------------------------------------------------------

def microsim_config(warmup, horizon, overrides=None):
    """The preset under SUMO's own IDM semantics (v0 = min(v0, limit), no anticipation), which is the
    model the SUMO modes here run; benchmarks.sumo_twin compares the paper's semantics instead."""
    ov = {"sim.warmup": float(warmup), "sim.horizon": float(horizon), "sim.record_every": 0.0,
          "road.limit_model": "desired", "road.approach": False}
    ov.update(overrides or {})
    return scenarios.get(PRESET, ov)


def run_microsim(cfg, threads, repeats):
    """Best of `repeats` uncached runs on `threads` threads (after an untimed pilot)."""
    simulate(microsim_config(cfg.sim.dt * 5, cfg.sim.dt * 5), threads=threads, use_cache=False)

    def once():
        c0 = time.process_time()
        res = simulate(cfg, threads=threads, use_cache=False)
        return res, time.process_time() - c0

    wall = lambda run: run[0].warmup_wall_s + run[0].wall_s   # the warm-up loop and the evaluation loop
    (best, _), runs = best_of(repeats, once, wall)
    row = _microsim_row(cfg, best, [wall(run) for run in runs], set_threads(threads))
    row["cpu_s"] = min(cpu for _, cpu in runs)
    row["cpu_note"] = "process CPU time of the whole simulate() call (all numba threads, set-up included)"
    return row


def _microsim_row(cfg, res, walls, threads):
    m = res.metrics[0]
    updates = int(res.state.acc[0, VEH_UPDATES])   # whole run: warm-up and evaluation window
    wall = min(walls)
    steps = cfg.sim.warmup_steps + cfg.sim.horizon_steps
    return {
        "mode": f"microsim, {threads} thread{'s' if threads > 1 else ''}",
        "threads": threads,
        "wall_s": wall,
        "wall_s_all": walls,
        "warmup_wall_s": res.warmup_wall_s,
        "eval_wall_s": res.wall_s,
        "compile_s": res.compile_s,
        "steps": steps,
        "vehicle_updates": updates,
        "vups": updates / wall if wall > 0 else float("nan"),
        "vehicles_final": m["vehicles_final"],
        "vehicles_waiting": m["vehicles_waiting"],
        "vehicles_discarded": 0,
        "vehicles_mean": updates / steps,
        "outflow_vph_per_lane": m["outflow_vph_per_lane"],
        "mean_speed": m["mean_speed"],
        "speed_std": m["speed_std"],
        "lane_changes": m["lane_changes"],
        "collisions": m["collisions"],
        "safety_interventions": m["safety_interventions"],
        "vehicles_entered": m["vehicles_entered"],
        "vehicles_exited": m["vehicles_exited"],
    }


def microsim_behaviour(cfg, threads, label):
    """One run recording every step of the evaluation window: the section shares below 1 and above 8 m/s."""
    rec_cfg = replace(cfg, sim=replace(cfg.sim, record_every=cfg.sim.dt))
    res = simulate(rec_cfg, threads=threads, use_cache=False, record=True)
    row = _microsim_row(rec_cfg, res, [res.warmup_wall_s + res.wall_s], set_threads(threads))
    row["mode"] = label
    row["timing_note"] = "recorded every step; wall time includes the record"
    tr = res.trajectories[0]
    on = (tr.lane >= 0) & (tr.x >= cfg.road.entry_length) & (tr.x < cfg.road.slow_start)
    sec = SectionStats()
    sec.add(tr.v[on])
    row.update(sec.summary())
    row["vehicles_end_of_warmup"] = int((tr.lane[0] >= 0).sum()) if len(tr.t) else None
    # the recorded frames are the states the accumulators saw: the two means must agree
    row["mean_speed_accumulators"] = res.metrics[0]["mean_speed"]
    return row


# ---- tables --------------------------------------------------------------------------------

def speed_table(rows):
    body = []
    for r in rows:
        body.append([r["mode"], fmt_value(r.get("threads", 1)), r["steps"], fmt_value(r["vehicles_mean"], 0),
                     f"{r['vehicle_updates'] / 1e6:.2f}", fmt_value(r["wall_s"], 2),
                     fmt_value(r.get("cpu_s"), 2), f"{r['vups'] / 1e6:.3f}"])
    return render(["mode", "threads", "steps", "veh on road (mean)", "Mveh-updates", "wall s", "cpu s", "Mvups"],
                  body, title="Speed: warm-up + horizon, vehicle-updates per second (Mvups) = veh-updates / wall s")


def ratio_table(sumo_rows, ms_rows):
    body = []
    for m in ms_rows:
        for s in sumo_rows:
            body.append([f"{m['mode']} vs {s['mode']}", f"{m['vups'] / s['vups']:.1f}x",
                         f"{s['wall_s'] / m['wall_s']:.1f}x"])
    return render(["comparison", "vups ratio", "wall-time ratio"], body,
                  title="Speed ratios (microsim over SUMO; > 1: microsim faster)")


# (header, row key, decimals) of the behaviour table
BEHAVIOUR_COLUMNS = (("on road @warm-up", "vehicles_end_of_warmup", 2), ("on road end", "vehicles_final", 2),
                     ("waiting end", "vehicles_waiting", 2), ("dropped", "vehicles_discarded", 2),
                     ("unserved", "unserved", 2), ("outflow vph/lane", "outflow_vph_per_lane", 0),
                     ("mean v", "mean_speed", 2), ("std v", "speed_std", 2), ("v<1", "share_below_1ms", 3),
                     ("v>8", "share_above_8ms", 3), ("stop&go", "stop_and_go", 2), ("lane chg", "lane_changes", 2),
                     ("collis.", "collisions", 2))


def behaviour_table(rows, cfg):
    body = []
    for r in rows:
        waiting, dropped = r.get("vehicles_waiting"), r.get("vehicles_discarded")
        r = {**r, "unserved": waiting + dropped if waiting is not None and dropped is not None else None}
        body.append([r["mode"]] + [fmt_value(r.get(k), d) for _, k, d in BEHAVIOUR_COLUMNS])
    return render(["mode"] + [c[0] for c in BEHAVIOUR_COLUMNS], body,
                  title=(f"Behaviour: section [{cfg.road.entry_length:g}, {cfg.road.slow_start:g}) m over the "
                         f"{cfg.sim.horizon:g} s after {cfg.sim.warmup:g} s (speeds m/s; v<1, v>8: shares of "
                         "vehicle-steps; waiting: microsim queue, SUMO insertion backlog; dropped: SUMO "
                         "--max-depart-delay; unserved = waiting + dropped)"))


# ---- the plan ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Plan:
    """What one run measures, from the command line."""
    cfg: ScenarioConfig       # microsim's config of every run; SUMO's scenario is generated from it
    quick: bool               # the smoke-test sizes (QUICK)
    repeats: int              # timed microsim runs per thread count, best reported [-]
    sumo_repeats: int         # runs of each SUMO mode, best reported [-]
    max_depart_delay: float   # SUMO's --max-depart-delay [s]
    out: Path                 # output directory
    keep: bool                # keep the generated SUMO files in out/vs_sumo_scenario


def _parser():
    ap = parser(__doc__.splitlines()[0], threads=False,
                quick_help=(f"tiny run for the smoke test (warm-up {QUICK['warmup']:g} s, "
                            f"horizon {QUICK['horizon']:g} s)"),
                repeats_help="timed microsim runs, best reported (default 3, quick 1)")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up [s] (default: the preset's)")
    ap.add_argument("--horizon", type=float, default=None,
                    help="evaluation window after warm-up [s] (default: the preset's)")
    ap.add_argument("--sumo-repeats", type=int, default=1, help="runs of each SUMO mode, best reported (default 1)")
    ap.add_argument("--max-depart-delay", type=float, default=MAX_DEPART_DELAY,
                    help=f"SUMO's --max-depart-delay [s] (default {MAX_DEPART_DELAY:g})")
    ap.add_argument("--keep", action="store_true", help="keep the generated SUMO files in DIR/vs_sumo_scenario")
    return ap


def make_plan(args):
    """The Plan of a parsed command line: the QUICK or FULL sizes, --warmup and --horizon over the preset's."""
    sizes = QUICK if args.quick else FULL
    base = scenarios.get(PRESET)
    warmup = args.warmup if args.warmup is not None else sizes.get("warmup", base.sim.warmup)
    horizon = args.horizon if args.horizon is not None else sizes.get("horizon", base.sim.horizon)
    return Plan(cfg=microsim_config(warmup, horizon), quick=args.quick, repeats=args.repeats or sizes["repeats"],
                sumo_repeats=args.sumo_repeats, max_depart_delay=args.max_depart_delay, out=Path(args.out),
                keep=args.keep)


# ---- the runs ------------------------------------------------------------------------------

class SumoRuns(NamedTuple):
    """What the SUMO modes left: their rows and why any did not run."""
    rows: list        # one row per mode that ran, the binary's first
    scenario: dict    # the generated scenario for the JSON (edges, offsets, routes XML), None if not built
    skipped: list     # {"mode", "reason"} of every mode that did not run
    errors: list      # {"mode", "error"} of every failure


def sumo_modes(plan, tools):
    """The sumo binary, then libsumo, each the best of plan.sumo_repeats runs. A mode that cannot run
    is skipped with the reason, and a failing one is reported and skipped: microsim still runs."""
    cfg = plan.cfg
    rows, scenario, skipped, errors = [], None, [], []

    def skip(mode, reason):
        log(f"SKIPPED {mode}: {reason}")
        skipped.append({"mode": mode, "reason": reason})

    if tools.cli_skip and tools.lib_skip:
        skip("sumo binary", tools.cli_skip)
        skip("libsumo", tools.lib_skip)
        return SumoRuns(rows, scenario, skipped, errors)
    folder = plan.out / "vs_sumo_scenario" if plan.keep else Path(tempfile.mkdtemp(prefix="vs_sumo_"))
    try:
        scen = sumo_scenario(cfg, folder, tools, plan.max_depart_delay)
        scenario = {k: scen[k] for k in ("edges", "offsets", "max_depart_delay", "end")}
        scenario["routes_xml"] = Path(scen["routes"]).read_text()
        for mode, why, run in (("sumo binary", tools.cli_skip, run_sumo_cli), ("libsumo", tools.lib_skip, run_libsumo)):
            if why:
                skip(mode, why)
                continue
            log(f"running {mode} ({cfg.sim.warmup:g} + {cfg.sim.horizon:g} s) ...")
            try:
                row, tries = best_of(plan.sumo_repeats, lambda: run(cfg, tools, scen), wall=lambda r: r["wall_s"])
            except Exception as e:  # report and go on: the other modes still run
                err = f"{type(e).__name__}: {e}"
                log(f"ERROR in {mode}: {err}")
                errors.append({"mode": mode, "error": err})
                skipped.append({"mode": mode, "reason": f"failed: {err}"})
                continue
            row["wall_s_all"] = [r["wall_s"] for r in tries]
            log(f"  {row['wall_s']:.1f} s, {row['vups'] / 1e6:.3f} Mvups")
            rows.append(row)
    except Exception as e:
        err = f"{type(e).__name__}: {e}"
        log(f"ERROR building the SUMO scenario: {err}")
        errors.append({"mode": "scenario", "error": err})
        for mode in ("sumo binary", "libsumo"):
            skipped.append({"mode": mode, "reason": f"scenario failed: {err}"})
    finally:
        if not plan.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return SumoRuns(rows, scenario, skipped, errors)


def microsim_modes(cfg, repeats):
    """(timed rows: best of `repeats` on 2 threads, then 1; behaviour rows: recorded runs as
    configured and with idm.noise=0, as SUMO's IDM has no noise)."""
    log(f"running microsim ({cfg.sim.warmup:g} + {cfg.sim.horizon:g} s) on 2 threads, then 1 ...")
    timed = [run_microsim(cfg, t, repeats) for t in (2, 1)]
    quiet = microsim_config(cfg.sim.warmup, cfg.sim.horizon, {"idm.noise": 0.0})
    behaviour = [microsim_behaviour(cfg, 2, "microsim (idm.noise=%g)" % cfg.idm.noise),
                 microsim_behaviour(quiet, 2, "microsim (idm.noise=0)")]
    for r in timed:
        log(f"  {r['mode']}: {r['wall_s']:.2f} s, {r['vups'] / 1e6:.2f} Mvups")
    return timed, behaviour


# ---- the report ----------------------------------------------------------------------------

def _sumo_pair(sumo_rows):
    """(the binary's row, libsumo's row), None for a mode that did not run."""
    cli = next((r for r in sumo_rows if r["mode"] == "sumo binary"), None)
    lib = next((r for r in sumo_rows if r["mode"].startswith("libsumo")), None)
    return cli, lib


def results(plan, tools, sumo, ms_rows, behaviour, load_start):
    """The JSON: the settings, every mode's rows, the speed ratios, the machine (load at load_start)."""
    cfg = plan.cfg
    data = {"benchmark": "vs_sumo", "quick": plan.quick, "scenario": PRESET,
            "warmup_s": cfg.sim.warmup, "horizon_s": cfg.sim.horizon, "dt_s": cfg.sim.dt,
            "versions": tools.versions,
            "units": {"wall_s": "s", "vups": "vehicle-updates per second", "speeds": "m/s",
                      "outflow_vph_per_lane": "veh/h/lane", "shares": "fraction of section vehicle-steps"},
            "settings": {"max_depart_delay_s": plan.max_depart_delay, "repeats_microsim": plan.repeats,
                         "section_m": [cfg.road.entry_length, cfg.road.slow_start],
                         "slow_speed_ms": SLOW_SPEED, "fast_speed_ms": FAST_SPEED, "stop_and_go_share": WAVE_SHARE},
            "skipped": sumo.skipped, "errors": sumo.errors}
    if sumo.scenario is not None:
        data["sumo_scenario"] = sumo.scenario
    data["sumo"] = sumo.rows
    cli, lib = _sumo_pair(sumo.rows)
    if cli and lib:
        # the binary and libsumo run the same deterministic simulation; their counts must agree
        data["sumo_cli_matches_libsumo"] = (cli["vehicle_updates"] == lib["vehicle_updates"]
                                            and cli["statistics"].get("vehicles") == lib["statistics"].get("vehicles"))
    data["microsim"] = ms_rows
    data["microsim_behaviour"] = behaviour
    data["ratios"] = [{"microsim": m["mode"], "sumo": s["mode"], "vups_ratio": m["vups"] / s["vups"],
                       "wall_ratio": s["wall_s"] / m["wall_s"]} for m in ms_rows for s in sumo.rows]
    threads = sorted({r["threads"] for r in ms_rows})
    data["machine"] = {**machine_info(threads, load=load_start), "microsim_threads": threads}
    return data


def tables(data, cfg):
    """Speed, the speed ratios when SUMO ran, behaviour (SUMO's from libsumo, else from the binary)."""
    sumo_rows, ms_rows = data["sumo"], data["microsim"]
    cli, lib = _sumo_pair(sumo_rows)
    out = [speed_table(sumo_rows + ms_rows)]
    if sumo_rows:
        out.append(ratio_table(sumo_rows, ms_rows))
    sumo_behaviour = lib or cli
    out.append(behaviour_table(([sumo_behaviour] if sumo_behaviour else []) + data["microsim_behaviour"], cfg))
    return out


def notes(data):
    """The lines under the tables: where SUMO's behaviour comes from, its own timings, what was skipped."""
    cli, lib = _sumo_pair(data["sumo"])
    out = []
    if lib:
        match = data.get("sumo_cli_matches_libsumo")
        out.append("SUMO behaviour from the libsumo run"
                   + (" (the binary run is the same simulation: identical vehicle counts)" if match else "")
                   + (" -- WARNING: the binary and libsumo runs disagree on vehicle counts" if match is False else ""))
        out.append(f"libsumo: {lib['simulation_step_s']:.2f} s of its wall time inside simulationStep() "
                   f"({lib['vups_step_only'] / 1e6:.3f} Mvups; SUMO's step plus evaluating the subscriptions, "
                   "leader search included), the rest reading the results in Python")
    if data["microsim"] and data["microsim"][0]["threads"] > 1:
        out.append("microsim parallelises over the batch only (prange); this benchmark's batch of 1 runs on one "
                   "thread whatever the thread count")
    if cli and cli.get("sumo_reported"):
        rep = cli["sumo_reported"]
        out.append(f"sumo binary's own report: simulation loop {rep['duration_s']} s, "
                   f"{(rep['ups'] or 0) / 1e6:.3f} Mvups (wall s above: the whole process)")
    for s in data["skipped"]:
        out.append(f"SKIPPED {s['mode']}: {s['reason']}")
    return out


def _header(machine, tools):
    return (f"{machine['cpu_model']} | {machine['logical_cores']} logical cores | python {machine['python']} | "
            f"numba {machine['numba']} (max threads {machine['numba_num_threads_max']}, "
            f"measured {machine['microsim_threads']}) | "
            f"SUMO binary: {(tools.versions.get('sumo_binary') or '?') if tools.sumo else 'not found'} | "
            f"libsumo: {tools.versions['libsumo_api'][1] if tools.libsumo else 'not found'} | "
            f"load {machine['load_average_1_5_15min']}")


# ---- main ----------------------------------------------------------------------------------

def main(argv=None):
    t_start, load_start = time.perf_counter(), load_average()
    plan = make_plan(_parser().parse_args(argv))
    tools = find_sumo()
    sumo = sumo_modes(plan, tools)
    ms_rows, behaviour = microsim_modes(plan.cfg, plan.repeats)
    data = results(plan, tools, sumo, ms_rows, behaviour, load_start)
    finish(plan.out, "vs_sumo", data, tables(data, plan.cfg), t_start, notes=notes(data),
           header=_header(data["machine"], tools))
    return data


if __name__ == "__main__":
    main()
