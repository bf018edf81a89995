"""The i210 scenario in SUMO (command-line binary, then libsumo stepped from Python) and in microsim, side by side.

    python -m benchmarks.vs_sumo [--out DIR] [--horizon S] [--warmup S] [--quick] [--repeats N]
                                 [--sumo-repeats N] [--max-depart-delay S] [--keep]

A speed race under SUMO's own IDM semantics, with the section's behaviour beside it; SUMO is
reached through benchmarks/sumo.py. docs/benchmarks.md describes the modes, the scenario and
the measures. Writes DIR/vs_sumo.json and DIR/vs_sumo.txt (default DIR: out/bench).
"""
import math
import resource
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from benchmarks import sumo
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
SLOW_SPEED = 1.0          # [m/s] a vehicle-step below this counts as stopped
FAST_SPEED = 8.0          # [m/s] a vehicle-step above this counts as moving freely
WAVE_SHARE = 0.05         # [-] stop-and-go when both shares exceed this
QUICK = dict(warmup=60.0, horizon=30.0, repeats=1)   # [s], [s], [-]
FULL = dict(repeats=3)                               # [-]
SUMO_MODES = ("sumo binary", "libsumo")
LIBSUMO_QUERIES = ("simulation subscription (departed, arrived ids); per vehicle: subscribe(lane index, "
                   f"lane position, road id, speed) + subscribeLeader({sumo.LEADER_RANGE:g}) on departure, "
                   "getSubscriptionResults(id) for every vehicle every step")


def _per_s(count, seconds):
    """count / seconds, NaN for no time [1/s]."""
    return count / seconds if seconds > 0 else float("nan")


# ---- the sumo binary -----------------------------------------------------------------------

def _child_cpu():
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_sumo_cli(cfg, tools, scen):
    """The sumo binary, timed as a whole process; vehicle-updates from its per-step summary."""
    folder = Path(scen.folder)
    stats, summary = folder / "cli_statistics.xml", folder / "cli_summary.xml"
    cmd = [tools.sumo] + sumo.sumo_options(cfg, scen, stats) + ["--summary-output", str(summary)]
    c0 = _child_cpu()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=sumo.sumo_env(tools))
    wall = time.perf_counter() - t0
    cpu = _child_cpu() - c0
    if done.returncode != 0:
        raise RuntimeError(f"sumo exited with {done.returncode}: {(done.stderr or done.stdout).strip()[-2000:]}")
    st = sumo.parse_statistics(stats)
    running = sumo.read_summary(summary)
    steps = len(running)
    w_steps = cfg.sim.warmup_steps
    pending, discarded = sumo.unserved(st)
    perf = st.get("performance", {})
    return {
        "mode": "sumo binary",
        "threads": 1,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps": steps,
        "vehicle_updates": int(running.sum()),
        "vups": _per_s(running.sum(), wall),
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


# ---- libsumo, stepped as Flow did ----------------------------------------------------------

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


@dataclass
class FlowLoop:
    """What the Flow-style stepping loop of run_libsumo counts."""
    sec: SectionStats = field(default_factory=SectionStats)   # the section's speeds in the window
    ids: set = field(default_factory=set)                     # the vehicles on the road
    lane_of: dict = field(default_factory=dict)               # id -> lane index at its last window reading
    updates: int = 0            # vehicles read back, summed over steps [-]
    exits: int = 0              # arrivals after the warm-up [-]
    lane_changes: int = 0       # changes of lane index in the window [-]
    collisions: int = 0         # SUMO's colliding vehicles, summed over steps [-]
    step_s: float = 0.0         # wall time inside simulationStep() [s]
    on_road_warm: int = None    # vehicles read back at the end of the warm-up [-]

    def step(self, ls):
        """One simulationStep(), timed; new vehicles subscribed, arrived ones forgotten. Returns the arrived ids."""
        ts = time.perf_counter()
        ls.simulationStep()
        self.step_s += time.perf_counter() - ts
        departed, arrived = sumo.departures(ls)
        for vid in departed:
            sumo.subscribe_vehicle(ls, vid)
            self.ids.add(vid)
        for vid in arrived:
            self.ids.discard(vid)
            self.lane_of.pop(vid, None)
        return arrived

    def window(self, ls, obs, offsets, x0, x1):
        """The section's speeds and the lane changes of one reading in the evaluation window."""
        self.sec.add([o[ls.VAR_SPEED] for o in obs.values()
                      if x0 <= offsets.get(o[ls.VAR_ROAD_ID], -1e9) + o[ls.VAR_LANEPOSITION] < x1])
        for vid, o in obs.items():
            lane = o[ls.VAR_LANE_INDEX]
            if self.lane_of.get(vid, lane) != lane:
                self.lane_changes += 1
            self.lane_of[vid] = lane


def flow_loop(ls, cfg, scen):
    """Warm-up and window, one simulationStep() and one read per vehicle a step (Flow's TraCIVehicle.update)."""
    loop = FlowLoop()
    x0, x1 = cfg.road.entry_length, cfg.road.slow_start
    w, H = cfg.sim.warmup_steps, cfg.sim.horizon_steps
    for k in range(1, w + H + 1):
        arrived = loop.step(ls)
        obs = {vid: ls.vehicle.getSubscriptionResults(vid) for vid in loop.ids}
        loop.updates += len(obs)
        loop.collisions += ls.simulation.getCollidingVehiclesNumber()
        if k == w:
            loop.on_road_warm = len(obs)
        if k > w:
            loop.exits += len(arrived)
        if w <= k < w + H:
            loop.window(ls, obs, scen.offsets, x0, x1)
    return loop


def run_libsumo(cfg, tools, scen):
    """libsumo stepped from Python with Flow's per-step subscriptions; section statistics from them."""
    ls = tools.libsumo
    stats = Path(scen.folder) / "lib_statistics.xml"
    steps = cfg.sim.warmup_steps + cfg.sim.horizon_steps
    t_load = time.perf_counter()
    sumo.start_libsumo(tools, sumo.sumo_options(cfg, scen, stats))
    load_s = time.perf_counter() - t_load
    try:
        sumo.subscribe_departures(ls)
        c0 = time.process_time()
        t0 = time.perf_counter()
        loop = flow_loop(ls, cfg, scen)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        on_road, pending = sumo.on_road(ls)
    finally:
        ls.close()
    st = sumo.parse_statistics(stats)
    _, discarded = sumo.unserved(st)
    return {
        "mode": "libsumo (Flow-style)",
        "threads": 1,
        "wall_s": wall,
        "cpu_s": cpu,
        "simulation_step_s": loop.step_s,
        "load_s": load_s,
        "steps": steps,
        "vehicle_updates": loop.updates,
        "vups": _per_s(loop.updates, wall),
        "vups_step_only": _per_s(loop.updates, loop.step_s),
        "vehicles_final": on_road,
        "vehicles_waiting": pending,
        "vehicles_discarded": discarded,
        "vehicles_end_of_warmup": loop.on_road_warm,
        "vehicles_mean": loop.updates / steps,
        "outflow_vph_per_lane": loop.exits / cfg.sim.horizon * 3600.0 / cfg.road.lanes,
        "lane_changes": loop.lane_changes,
        "collisions": loop.collisions,
        **loop.sec.summary(),
        "statistics": st,
        "queries_per_step": LIBSUMO_QUERIES,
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
        "vups": _per_s(updates, wall),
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
        body.append([r["mode"], fmt_value(r["threads"]), r["steps"], fmt_value(r["vehicles_mean"], 0),
                     f"{r['vehicle_updates'] / 1e6:.2f}", fmt_value(r["wall_s"], 2),
                     fmt_value(r["cpu_s"], 2), f"{r['vups'] / 1e6:.3f}"])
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
    ap.add_argument("--max-depart-delay", type=float, default=sumo.MAX_DEPART_DELAY,
                    help=f"SUMO's --max-depart-delay [s] (default {sumo.MAX_DEPART_DELAY:g})")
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

@dataclass
class SumoRuns:
    """What the SUMO modes left: their rows and why any did not run."""
    rows: list = field(default_factory=list)      # one row per mode that ran, the binary's first
    scenario: dict = None                         # the generated scenario for the JSON, None if not built
    skipped: list = field(default_factory=list)   # {"mode", "reason"} of every mode that did not run
    errors: list = field(default_factory=list)    # {"mode", "error"} of every failure

    def skip(self, mode, reason):
        log(f"SKIPPED {mode}: {reason}")
        self.skipped.append({"mode": mode, "reason": reason})

    def fail(self, mode, err, modes, why):
        """Record the failure `err` of `mode`, and `modes` skipped for it."""
        self.errors.append({"mode": mode, "error": err})
        self.skipped.extend({"mode": m, "reason": f"{why}: {err}"} for m in modes)


def _error(e):
    return f"{type(e).__name__}: {e}"


def _scenario_json(scen):
    return {"edges": scen.edges, "offsets": scen.offsets, "max_depart_delay": scen.max_depart_delay,
            "end": scen.end, "routes_xml": Path(scen.routes).read_text()}


def _run_mode(plan, tools, scen, mode, run, runs):
    """The best of plan.sumo_repeats runs of one mode into runs.rows; a failure is reported and skipped."""
    cfg = plan.cfg
    log(f"running {mode} ({cfg.sim.warmup:g} + {cfg.sim.horizon:g} s) ...")
    try:
        row, tries = best_of(plan.sumo_repeats, lambda: run(cfg, tools, scen), wall=lambda r: r["wall_s"])
    except Exception as e:  # report and go on: the other modes still run
        log(f"ERROR in {mode}: {_error(e)}")
        runs.fail(mode, _error(e), [mode], "failed")
        return
    row["wall_s_all"] = [r["wall_s"] for r in tries]
    log(f"  {row['wall_s']:.1f} s, {row['vups'] / 1e6:.3f} Mvups")
    runs.rows.append(row)


def sumo_modes(plan, tools):
    """The sumo binary, then libsumo, each the best of plan.sumo_repeats runs. A mode that cannot run
    is skipped with the reason, and a failing one is reported and skipped: microsim still runs."""
    runs = SumoRuns()
    reasons = dict(zip(SUMO_MODES, (tools.cli_skip, tools.lib_skip)))
    if all(reasons.values()):
        for mode, why in reasons.items():
            runs.skip(mode, why)
        return runs
    folder = plan.out / "vs_sumo_scenario" if plan.keep else Path(tempfile.mkdtemp(prefix="vs_sumo_"))
    try:
        scen = sumo.sumo_scenario(plan.cfg, folder, tools, plan.max_depart_delay)
        runs.scenario = _scenario_json(scen)
        for (mode, why), run in zip(reasons.items(), (run_sumo_cli, run_libsumo)):
            if why:
                runs.skip(mode, why)
            else:
                _run_mode(plan, tools, scen, mode, run, runs)
    except Exception as e:
        log(f"ERROR building the SUMO scenario: {_error(e)}")
        runs.fail("scenario", _error(e), SUMO_MODES, "scenario failed")
    finally:
        if not plan.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return runs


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


def results(plan, tools, runs, ms_rows, behaviour, load_start):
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
            "skipped": runs.skipped, "errors": runs.errors}
    if runs.scenario is not None:
        data["sumo_scenario"] = runs.scenario
    data["sumo"] = runs.rows
    cli, lib = _sumo_pair(runs.rows)
    if cli and lib:
        # the binary and libsumo run the same deterministic simulation; their counts must agree
        data["sumo_cli_matches_libsumo"] = (cli["vehicle_updates"] == lib["vehicle_updates"]
                                            and cli["statistics"].get("vehicles") == lib["statistics"].get("vehicles"))
    data["microsim"] = ms_rows
    data["microsim_behaviour"] = behaviour
    data["ratios"] = [{"microsim": m["mode"], "sumo": s["mode"], "vups_ratio": m["vups"] / s["vups"],
                       "wall_ratio": s["wall_s"] / m["wall_s"]} for m in ms_rows for s in runs.rows]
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
    tools = sumo.find_sumo()
    runs = sumo_modes(plan, tools)
    ms_rows, behaviour = microsim_modes(plan.cfg, plan.repeats)
    data = results(plan, tools, runs, ms_rows, behaviour, load_start)
    finish(plan.out, "vs_sumo", data, tables(data, plan.cfg), t_start, notes=notes(data),
           header=_header(data["machine"], tools))
    return data


if __name__ == "__main__":
    main()
