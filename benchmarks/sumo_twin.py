"""A Flow-style SUMO twin of the study: SUMO moves and lane-changes the vehicles, Python computes their accelerations.

    python -m benchmarks.sumo_twin [--out DIR] [--cells 2100:5,2100:6,2100:7] [--warmup S]
                                   [--horizon S] [--seed N] [--quick] [--no-lane-change] [--keep]

The study's cells run in SUMO (LC2013 lane changes, SUMO's insertion and leader search) under
the paper's controllers and Flow's failsafes, beside microsim on the same cells; SUMO is reached
through benchmarks/sumo.py. docs/benchmarks.md describes the control, the failsafes, SUMO's
modes and the metrics. Writes DIR/sumo_twin.json and DIR/sumo_twin.txt (default DIR:
out/bench); without libsumo or netconvert it says what to install, writes the `skipped` reason
and exits 0.
"""
import argparse
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from benchmarks import sumo
from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, fmt_value, log
from controllers.follower_stopper import NO_LEADER_GAP, fs_command_speed, track_speed
from controllers.idm import idm_accel, idm_free_accel
from microsim import energy, scenarios
from microsim.config import FollowerStopperParams, IDMParams
from microsim.io import write_json, write_text
from microsim.jit_cache import kernel
from microsim.kernels.boundaries import AV_CREDIT_EPS
from microsim.kernels.step import SEGMENT_EPS_GAL, SEGMENT_M, SEGMENT_MPG_MAX
from microsim.output.table import render
from microsim.params import APPROACH_ZONE
from microsim.simulate import simulate

PRESET = "i210"
DEFAULT_CELLS = ((2100.0, 5.0), (2100.0, 6.0), (2100.0, 7.0))  # (inflow [veh/h/lane], end speed [m/s])
DEFAULT_HORIZON = 1200.0   # [s] the authors' evaluation window (3000 steps)
QUICK = dict(warmup=120.0, horizon=60.0, cells=((1000.0, 5.0),))  # smoke test, seconds of wall time: [s], [s], cells
METHODS = (("baseline", "idm"), ("expert", "expert"))  # (name, microsim av.controller)
SPEED_TOL = 1e-6           # [m/s] a speed read back further than this from the command was changed by SUMO
BAR_EVERY = 250            # [steps] between updates of the progress bar

# microsim metrics shown, in table order, then the checks kept beside them (lane_changes_per_vkm is derived)
MICROSIM_KEYS = ("outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed", "accel_abs_mean_paper",
                 "accel_abs_mean", "mpg", "mpg_segments", "lane_changes", "distance_m", "vehicles_final",
                 "vehicles_waiting")
MICROSIM_CHECKS = ("collisions", "safety_interventions", "safety_hard_stops", "av_share", "vehicle_steps_control_range")


# ---- driving: the controllers and Flow's failsafes, vectorised over the vehicles of a step ----

@dataclass(frozen=True)
class Driving:
    """The per-step control of the twin, from the scenario config."""
    dt: float                  # time step [s]
    idm: IDMParams             # the humans' IDM, v0 the same on every edge
    fs: FollowerStopperParams  # the expert's bands, gap-recovery gain c and lower-level bound a_max
    a_min: float               # lower bound of the applied acceleration [m/s^2]
    a_max: float               # upper bound of the applied acceleration [m/s^2]
    b_safe: float              # deceleration the safe velocity assumes for leader and follower [m/s^2]
    u: float                   # the expert's desired speed U = road.end_speed [m/s]
    ctrl_start: float          # control range start [m]
    ctrl_end: float            # control range end = slow segment start [m]
    penetration: float         # AV share [-]

    @classmethod
    def of(cls, cfg):
        veh = cfg.vehicle
        x0, x1 = cfg.control_range()
        return cls(dt=cfg.sim.dt, idm=cfg.idm, fs=cfg.av.fs, a_min=veh.accel_min, a_max=veh.accel_max,
                   b_safe=-veh.accel_min, u=cfg.road.end_speed, ctrl_start=x0, ctrl_end=x1,
                   penetration=cfg.av.penetration)


@kernel
def idm_batch(v, has_leader, v_lead, gap, v0, T, a, b, delta, s0, out):
    """Raw IDM acceleration of every vehicle, free road where it has no leader [m/s^2]."""
    for j in range(v.size):
        if has_leader[j]:
            out[j] = idm_accel(v[j], v_lead[j], gap[j], v0, T, a, b, delta, s0)
        else:
            out[j] = idm_free_accel(v[j], v0, a, delta)


def safe_speed(v, has_leader, gap, v_lead, dt, b_safe):
    """The safe_velocity failsafe's v_safe (docs/benchmarks.md): the largest end-of-step speed from
    which a stop in steps at b_safe fits behind the leader's stopping point; +inf without a leader [m/s]."""
    bd = b_safe * dt
    disc = bd * bd + v_lead * v_lead + 2.0 * b_safe * gap - bd * v
    vs = -bd + np.sqrt(np.maximum(disc, 0.0))
    return np.where(has_leader, np.maximum(vs, 0.0), np.inf)


def failsafes(acc, v, limit, v_safe, drv):
    """Flow's failsafes in order: obey_speed_limit, safe_velocity, then the bounds. Returns
    (acceleration [m/s^2], mask of the vehicles whose safe velocity bound)."""
    dt = drv.dt
    acc = np.where(v + acc * dt > limit, (limit - v) / dt, acc)
    capped = v + acc * dt > v_safe
    acc = np.where(capped, (v_safe - v) / dt, acc)
    return np.clip(acc, drv.a_min, drv.a_max), capped


def expert_commands(fleet, mask, drv):
    """The Follower Stopper's raw command (after its lower-level bound) for the vehicles in mask [m/s^2]."""
    p = drv.fs
    out = np.empty(int(mask.sum()))
    for k, j in enumerate(np.flatnonzero(mask)):
        v = fleet.v[j]
        h, v_l = (fleet.gap[j], fleet.v_lead[j]) if fleet.has_leader[j] else (NO_LEADER_GAP, v)
        v_cmd = fs_command_speed(h, v, v_l, drv.u, p.c, p.dx10, p.dx20, p.dx30, p.d1, p.d2, p.d3)
        out[k] = track_speed(min(v_cmd, fleet.limit[j]), v, drv.dt, p.a_max)   # the command kept within the limit
    return out


# ---- metrics of the evaluation window ------------------------------------------------------

class Before(NamedTuple):
    """What one step's reading leaves for the next one (distance, lane changes, checks)."""
    index: dict             # id -> row of the arrays below
    x: np.ndarray           # position [m]
    v: np.ndarray           # speed [m/s]
    v_next: np.ndarray      # commanded speed for the end of the step [m/s]
    lane: np.ndarray        # lane index [-]
    ctrl: np.ndarray        # in the control range [-]
    on_slow: np.ndarray     # on the slow edge [-]
    fuel_g: np.ndarray      # fuel burnt in the step, control range only [g]
    late: bool              # the step is in the window's second half (segment mpg) [-]


def fuel_model(setup):
    """The fuel fit of every vehicle: the energy set-up's human fit (rav4's AVs burn by the same one)."""
    return energy.MODELS[energy.SETUPS[setup][0]]


@dataclass
class Window:
    """Online sums over the evaluation window (docs/benchmarks.md for the definitions)."""
    drv: Driving
    slow_limit: float                 # end speed [m/s]
    setup: str                        # energy set-up of the mpg [-]
    n_vs: int = 0                     # vehicle-steps in the control range [-]
    n_av: int = 0                     # AV-steps there [-]
    s_v: float = 0.0                  # [m/s]
    s_v2: float = 0.0                 # [m^2/s^2]
    n_appr: int = 0                   # vehicle-steps in the approach zone [-]
    s_appr: float = 0.0               # [m/s]
    eval_steps: int = 0               # steps with a vehicle in the control range [-]
    s_step_a: float = 0.0             # sum of the per-step mean |raw command| [m/s^2]
    s_a: float = 0.0                  # sum of |noise-free command after failsafes| [m/s^2]
    fuel_g: float = 0.0               # [g]
    dist_m: float = 0.0               # control-range distance [m]
    lc_all: int = 0                   # lane changes anywhere on the road [-]
    lc_ctrl: int = 0                  # of them by vehicles in the control range [-]
    overrides: int = 0                # vehicle-steps whose speed SUMO did not apply as commanded [-]
    slow_violations: int = 0          # vehicle-steps on the slow edge above max(limit, v + a_min dt) [-]
    safe_caps: int = 0                # vehicle-steps whose safe velocity bound the applied command, whole road [-]
    exits: int = 0                    # arrivals at the downstream end [-]
    collisions: int = 0               # SUMO's colliding vehicles, summed over steps, whole road [-]
    seg_sum: float = 0.0              # recorded 50 m segment mpg values [mile/gal]
    seg_n: int = 0                    # [-]
    segments: dict = field(default_factory=dict)  # id -> [metres, grams] of the open segment

    def before(self, fleet, raw, a_clean, v_next, is_av, capped, late):
        """The sums of one step's reading; returns what the next reading compares against."""
        d = self.drv
        ctrl = (fleet.x >= d.ctrl_start) & (fleet.x < d.ctrl_end)
        v = fleet.v[ctrl]
        n = int(ctrl.sum())
        self.n_vs += n
        self.n_av += int((is_av & ctrl).sum())
        self.s_v += float(v.sum())
        self.s_v2 += float((v * v).sum())
        appr = ctrl & (fleet.x >= d.ctrl_end - APPROACH_ZONE)
        self.n_appr += int(appr.sum())
        self.s_appr += float(fleet.v[appr].sum())
        self.safe_caps += int(capped.sum())
        fuel = np.zeros(len(fleet.ids))
        if n:
            self.eval_steps += 1
            self.s_step_a += float(np.abs(raw[ctrl]).mean())
            self.s_a += float(np.abs(a_clean[ctrl]).sum())
            fuel[ctrl] = energy.fuel_rate(fuel_model(self.setup), v, a_clean[ctrl]) * d.dt
            self.fuel_g += float(fuel.sum())
        return Before(fleet.index, fleet.x, fleet.v, v_next, fleet.lane, ctrl, fleet.on_slow, fuel, late)

    def after(self, fleet, prev):
        """Compare a reading with the one before the step: distance, lane changes, segments, checks."""
        n = len(fleet.ids)
        pj = np.fromiter((prev.index.get(vid, -1) for vid in fleet.ids), np.int64, n)
        seen = np.flatnonzero(pj >= 0)
        q = pj[seen]
        was_ctrl = prev.ctrl[q]
        dist = fleet.x[seen] - prev.x[q]
        self.dist_m += float(dist[was_ctrl].sum())
        changed = fleet.lane[seen] != prev.lane[q]
        self.lc_all += int(changed.sum())
        self.lc_ctrl += int((changed & was_ctrl).sum())
        v_now = fleet.v[seen]
        self.overrides += int((np.abs(v_now - prev.v_next[q]) > SPEED_TOL).sum())
        slow = prev.on_slow[q] & fleet.on_slow[seen]
        bound = np.maximum(self.slow_limit, prev.v[q] + self.drv.a_min * self.drv.dt)
        self.slow_violations += int((v_now[slow] > bound[slow] + SPEED_TOL).sum())
        self._segments(fleet, seen[was_ctrl], dist[was_ctrl], prev.fuel_g[q[was_ctrl]], prev.late)

    def _segments(self, fleet, rows, dist, grams, late):
        x1 = self.drv.ctrl_end
        for j, dj, gj in zip(rows.tolist(), dist.tolist(), grams.tolist()):
            vid = fleet.ids[j]
            seg = self.segments.setdefault(vid, [0.0, 0.0])
            seg[0] += dj
            seg[1] += gj
            if seg[0] >= SEGMENT_M:
                if late:
                    self._record_segment(seg[1])
                seg[0], seg[1] = 0.0, 0.0
            if fleet.x[j] >= x1:   # left the control range: its open segment is dropped
                del self.segments[vid]

    def _record_segment(self, grams):
        """The authors' mpg of one completed segment, kept below their SEGMENT_MPG_MAX."""
        m = SEGMENT_M / (energy.METERS_PER_MILE * (SEGMENT_EPS_GAL + energy.gallons(grams, self.setup)))
        if m < SEGMENT_MPG_MAX:
            self.seg_sum += m
            self.seg_n += 1

    def summary(self, cfg):
        n = self.n_vs
        mean = self.s_v / n if n else math.nan
        var = max(self.s_v2 / n - mean * mean, 0.0) if n else math.nan
        km = self.dist_m / 1000.0
        return {
            "outflow_vph_per_lane": self.exits / cfg.sim.horizon * 3600.0 / cfg.road.lanes,
            "mean_speed": mean,
            "speed_std": math.sqrt(var),
            "approach_speed": self.s_appr / self.n_appr if self.n_appr else math.nan,
            "accel_abs_mean_paper": self.s_step_a / self.eval_steps if self.eval_steps else math.nan,
            "accel_abs_mean": self.s_a / n if n else math.nan,
            "mpg": energy.mpg(self.dist_m, self.fuel_g, self.setup),
            "mpg_segments": self.seg_sum / self.seg_n if self.seg_n else math.nan,
            "mpg_segments_recorded": self.seg_n,
            "lane_changes": self.lc_all,
            "lane_changes_control_range": self.lc_ctrl,
            "lane_changes_per_vkm": self.lc_all / km if km > 0 else math.nan,
            "distance_m": self.dist_m,
            "fuel_g": self.fuel_g,
            "vehicle_steps_control_range": n,
            "av_share": self.n_av / n if n else math.nan,
            "collisions": self.collisions,
            "sumo_overrides": self.overrides,
            "slow_limit_violations": self.slow_violations,
            "safe_velocity_caps": self.safe_caps,
            "vehicles_exited": self.exits,
        }


# ---- the libsumo session -------------------------------------------------------------------

class Session:
    """One libsumo run of one cell: warm-up, saved state, then one window per method."""

    def __init__(self, ls, cfg, scen, lane_change):
        self.ls, self.cfg, self.scen = ls, cfg, scen
        self.drv = Driving.of(cfg)
        self.min_gap = ls.vehicletype.getMinGap(sumo.VTYPE)   # SUMO's leader distance leaves it out [m]
        self.lc_human = sumo.LC_MODE_HUMAN if lane_change else sumo.LC_MODE_NONE
        self.avs = set()
        self.credit = None          # per-lane AV credit of the inflow, None = no AVs
        self.fs_on = False
        self.collisions_total = 0

    # vehicles and their modes

    def make_av(self, vid):
        self.avs.add(vid)
        self.ls.vehicle.setLaneChangeMode(vid, sumo.LC_MODE_NONE)

    def count(self, credit, vid):
        """A lane's AV credit after one more vehicle, which becomes an AV when the credit reaches one
        (microsim's boundaries.place_avs and inflow) [-]."""
        credit += self.drv.penetration
        if credit >= 1.0 - AV_CREDIT_EPS:
            credit -= 1.0
            self.make_av(vid)
        return credit

    def departed(self, vid):
        sumo.control_vehicle(self.ls, vid, self.lc_human)
        if self.credit is not None:
            lane = self.ls.vehicle.getLaneIndex(vid)
            self.credit[lane] = self.count(self.credit[lane], vid)

    def restart(self):
        """After loadState: no AVs yet, and TraCI's subscriptions and modes, which are gone, given back."""
        self.avs, self.credit, self.fs_on = set(), None, False
        sumo.subscribe_departures(self.ls)
        for vid in self.ls.vehicle.getIDList():
            sumo.control_vehicle(self.ls, vid, self.lc_human)

    def place_avs(self, rng):
        """In each lane, every (1/penetration)-th vehicle upstream of the slow segment, counted front
        to back from a uniform offset, becomes an AV; the inflow then keeps the lane's credit."""
        fleet = self.read()
        lanes = self.cfg.road.lanes
        self.credit = np.zeros(lanes)
        for l in range(lanes):
            credit = rng.uniform()
            rows = np.flatnonzero((fleet.lane == l) & (fleet.x < self.cfg.road.slow_start))
            for j in rows[np.argsort(-fleet.x[rows], kind="stable")]:
                credit = self.count(credit, fleet.ids[j])
            self.credit[l] = credit
        self.fs_on = True
        return len(self.avs)

    def read(self):
        return sumo.read_fleet(self.ls, self.scen, self.min_gap)

    # stepping

    def command(self, fleet, rng):
        """(raw command, noise-free command after failsafes, applied next speed, AV mask, safe-velocity mask)."""
        d, i = self.drv, self.drv.idm
        n = len(fleet.ids)
        raw = np.empty(n)
        idm_batch(fleet.v, fleet.has_leader, fleet.v_lead, fleet.gap, i.v0, i.T, i.a, i.b, i.delta, i.s0, raw)
        is_av = np.fromiter((vid in self.avs for vid in fleet.ids), bool, n) if self.avs else np.zeros(n, bool)
        fs = is_av & (fleet.x >= d.ctrl_start) & (fleet.x < d.ctrl_end) if self.fs_on else np.zeros(n, bool)
        if fs.any():
            raw[fs] = expert_commands(fleet, fs, d)
        noise = rng.normal(0.0, i.noise, n) * math.sqrt(d.dt) if i.noise > 0 else np.zeros(n)
        noise[fs] = 0.0
        v_safe = safe_speed(fleet.v, fleet.has_leader, fleet.gap, fleet.v_lead, d.dt, d.b_safe)
        a_applied, capped = failsafes(raw + noise, fleet.v, fleet.limit, v_safe, d)
        a_clean, _ = failsafes(raw, fleet.v, fleet.limit, v_safe, d)
        v_next = np.maximum(fleet.v + a_applied * d.dt, 0.0)
        return raw, a_clean, v_next, is_av, capped

    def step(self, window):
        """SUMO's step, the new vehicles taken over, the arrivals and collisions counted."""
        ls = self.ls
        ls.simulationStep()
        departed, arrived = sumo.departures(ls)
        for vid in departed:
            self.departed(vid)
        hits = ls.simulation.getCollidingVehiclesNumber()
        self.collisions_total += hits
        if window is not None:
            window.exits += len(arrived)
            window.collisions += hits

    def run(self, n_steps, rng, window=None, first_step=0, desc=""):
        """n_steps steps of Flow-style control; with a window, its sums over every step."""
        slow_down = self.ls.vehicle.slowDown
        half = first_step + n_steps // 2
        prev = None
        bar = _bar(n_steps, desc)
        for k in range(n_steps):
            fleet = self.read()
            if prev is not None:
                window.after(fleet, prev)
            raw, a_clean, v_next, is_av, capped = self.command(fleet, rng)
            for vid, s in zip(fleet.ids, v_next.tolist()):
                slow_down(vid, s, sumo.SLOW_DOWN_S)
            if window is not None:
                prev = window.before(fleet, raw, a_clean, v_next, is_av, capped, first_step + k >= half)
            self.step(window)
            if bar is not None and (k + 1) % BAR_EVERY == 0:
                bar.update(BAR_EVERY)
        if bar is not None:
            bar.close()
        if window is not None and prev is not None:
            window.after(self.read(), prev)
        return window


def _bar(total, desc):
    """A tqdm bar over steps on a terminal, none otherwise (the phase lines say the same)."""
    if not desc or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)


def twin_config(q, u, warmup, horizon, seed):
    return scenarios.get(PRESET, {"inflow.rate": float(q), "road.end_speed": float(u), "sim.warmup": float(warmup),
                                  "sim.horizon": float(horizon), "sim.seed": int(seed)})


def _cell_name(q, u):
    return f"q{q:g} u{u:g}"


def _window(s, cfg, seed, method, state, sumo_log):
    """One method's evaluation window from the saved warm-up: (its Window, AVs placed)."""
    with sumo.quiet_stdout(sumo_log):
        s.ls.simulation.loadState(str(state))
    s.restart()
    n_av = s.place_avs(np.random.default_rng([seed, 1])) if method == "expert" else 0
    win = Window(s.drv, cfg.road.end_speed, cfg.energy.setup)
    s.run(cfg.sim.horizon_steps, np.random.default_rng([seed, 2]), win, first_step=cfg.sim.warmup_steps,
          desc=f"{_cell_name(cfg.inflow.rate, cfg.road.end_speed)} {method}")
    return win, n_av


def _run_methods(s, cfg, seed, state, sumo_log, warm, t_start):
    """Every method's window from the saved warm-up: (row dict per method, wall seconds per method).
    warm: what the rows report of the end of the warm-up."""
    name, H = _cell_name(cfg.inflow.rate, cfg.road.end_speed), cfg.sim.horizon_steps
    rows, phases = {}, {}
    for method, _ in METHODS:
        t0 = time.perf_counter()
        win, n_av = _window(s, cfg, seed, method, state, sumo_log)
        wall = time.perf_counter() - t0
        phases[f"{method}_s"] = wall
        row = win.summary(cfg)
        row["vehicles_final"], row["vehicles_waiting"] = sumo.on_road(s.ls)
        row.update({"avs_placed": n_av, "avs_total": len(s.avs), "wall_s": wall, **warm})
        rows[method] = row
        log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: {method} {cfg.sim.horizon:g} s ({H} steps) in "
            f"{wall:.1f} s; outflow {row['outflow_vph_per_lane']:.0f} veh/h/lane, mean v {row['mean_speed']:.2f} m/s"
            + (f", {n_av} AVs placed, {len(s.avs)} in all" if method == "expert" else ""))
    return rows, phases


def run_cell(tools, cfg, seed, folder, lane_change, t_start):
    """Warm-up once, then baseline and expert from the saved state: (row per method, phase walls, Scenario)."""
    ls = tools.libsumo
    folder = Path(folder)
    scen = sumo.sumo_scenario(cfg, folder, tools)
    state, sumo_log = folder / "warmup_state.xml", folder / "sumo.log"
    opts = sumo.sumo_options(cfg, scen, folder / "statistics.xml", seed) + sumo.state_options()
    name, w = _cell_name(cfg.inflow.rate, cfg.road.end_speed), cfg.sim.warmup_steps
    with sumo.quiet_stdout(sumo_log):
        sumo.start_libsumo(tools, opts)
    try:
        s = Session(ls, cfg, scen, lane_change)
        sumo.subscribe_departures(ls)
        t0 = time.perf_counter()
        s.run(w, np.random.default_rng([seed, 0]), desc=f"{name} warm-up")
        warmup_s = time.perf_counter() - t0
        on_road, waiting = sumo.on_road(ls)
        warm = {"vehicles_end_of_warmup": on_road, "waiting_end_of_warmup": waiting,
                "collisions_warmup": s.collisions_total}
        ls.simulation.saveState(str(state))
        log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: warm-up {cfg.sim.warmup:g} s ({w} steps) in "
            f"{warmup_s:.1f} s; {on_road} on the road, {waiting} waiting")
        rows, phases = _run_methods(s, cfg, seed, state, sumo_log, warm, t_start)
    finally:
        with sumo.quiet_stdout(sumo_log):
            ls.close()
    return rows, {"warmup_s": warmup_s, **phases}, scen


# ---- microsim ------------------------------------------------------------------------------

def microsim_variants(lane_change):
    """(label, extra overrides) of the microsim runs: the preset's model, and the same with the
    approach rule switched to the other setting."""
    base = {} if lane_change else {"lane_change.enabled": False}
    flip = not scenarios.get(PRESET).road.approach
    return [("microsim", base), (f"microsim, approach {'on' if flip else 'off'}", {**base, "road.approach": flip})]


def microsim_model():
    """The preset's longitudinal settings that the twin's semantics depend on."""
    r = scenarios.get(PRESET).road
    return {"limit_model": r.limit_model, "approach": r.approach}


def _microsim_row(m, ov):
    row = {k: m[k] for k in MICROSIM_KEYS}
    dist = m["distance_m"]
    row["lane_changes_per_vkm"] = m["lane_changes"] / (dist / 1000.0) if dist else None
    row.update({k: m[k] for k in MICROSIM_CHECKS})
    row["overrides"] = ov
    return row


def run_microsim(cells, warmup, horizon, seed, lane_change):
    """Every (variant, cell, method) in one batch on one thread: (rows keyed by (cell, method, label), timings)."""
    jobs, configs = [], []
    for label, extra in microsim_variants(lane_change):
        for q, u in cells:
            for method, controller in METHODS:
                ov = {"inflow.rate": float(q), "road.end_speed": float(u), "sim.horizon": float(horizon),
                      "sim.warmup": float(warmup), "sim.seed": int(seed), "av.controller": controller, **extra}
                configs.append(scenarios.get(PRESET, ov))
                jobs.append(((q, u), method, label, ov))
    t0 = time.perf_counter()
    res = simulate(configs, threads=1)
    wall = time.perf_counter() - t0
    rows = {(cell, method, label): _microsim_row(m, ov) for (cell, method, label, ov), m in zip(jobs, res.metrics)}
    info = {"wall_s": wall, "warmup_wall_s": res.warmup_wall_s, "eval_wall_s": res.wall_s,
            "compile_s": res.compile_s, "warmups_cached": res.warmups_cached, "batch": len(configs), "threads": 1}
    return rows, info


# ---- tables --------------------------------------------------------------------------------

COLUMNS = (("outflow vph/lane", "outflow_vph_per_lane", 0), ("mean v", "mean_speed", 2), ("std v", "speed_std", 2),
           ("approach v", "approach_speed", 2), ("|a| paper", "accel_abs_mean_paper", 3),
           ("|a| ours", "accel_abs_mean", 3), ("mpg", "mpg", 2), ("mpg seg", "mpg_segments", 2),
           ("LC/veh-km", "lane_changes_per_vkm", 3), ("on road", "vehicles_final", 0),
           ("waiting", "vehicles_waiting", 0))


def comparison_table(rows, cfg_example, lane_change):
    body = [[r["cell"], r["method"], r["simulator"]] + [fmt_value(r[k], d) for _, k, d in COLUMNS] for r in rows]
    return render(["cell", "method", "simulator"] + [c[0] for c in COLUMNS], body,
                  title=(f"SUMO twin (LC2013, Flow-style control in Python) vs microsim: control range "
                         f"[{cfg_example.road.entry_length:g}, {cfg_example.road.slow_start:g}) m over the "
                         f"{cfg_example.sim.horizon:g} s after a {cfg_example.sim.warmup:g} s warm-up"
                         f"{'' if lane_change else ', lane changes off on both sides'} "
                         "(speeds m/s, |a| m/s^2, mpg mile/gal; waiting: SUMO's backlog after --max-depart-delay "
                         "drops, microsim's never-dropped queue)"))


def checks_table(twin_rows, b_safe):
    body = [[r["cell"], r["method"], fmt_value(r["avs_total"]), fmt_value(r["av_share"], 3),
             fmt_value(r["collisions_warmup"]), fmt_value(r["collisions"]), fmt_value(r["sumo_overrides"]),
             fmt_value(r["slow_limit_violations"]), fmt_value(r["safe_velocity_caps"]), fmt_value(r["lane_changes"]),
             fmt_value(r["wall_s"], 1)] for r in twin_rows]
    return render(["cell", "method", "AVs", "AV share", "collis. warm-up", "collis. window", "SUMO overrides",
                   "slow-limit viol.", "safe-v caps", "lane chg", "wall s"], body,
                  title=("SUMO twin checks (window unless noted; overrides: speeds SUMO did not apply as "
                         f"commanded; slow-limit viol.: on the slow edge above max(end speed, v - {b_safe:g} dt); "
                         "safe-v caps: vehicle-steps bound by safe_velocity)"))


# ---- main ----------------------------------------------------------------------------------

def parse_cells(text):
    """'2100:5,2100:6' -> ((2100.0, 5.0), (2100.0, 6.0))."""
    cells = []
    for item in text.split(","):
        q, sep, u = item.strip().partition(":")
        if not sep:
            raise argparse.ArgumentTypeError(f"cell {item!r} must be INFLOW:END_SPEED, e.g. 2100:5")
        try:
            cells.append((float(q), float(u)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"cell {item!r} must be two numbers INFLOW:END_SPEED") from None
    return tuple(cells)


def _parser():
    ap = parser(__doc__.splitlines()[0], repeats_help=None, threads=False,
                quick_help=(f"tiny run for the smoke test (warm-up {QUICK['warmup']:g} s, "
                            f"horizon {QUICK['horizon']:g} s, one cell at 1000 veh/h/lane)"))
    ap.add_argument("--cells", type=parse_cells, default=None,
                    help="INFLOW:END_SPEED,... [veh/h/lane:m/s] (default 2100:5,2100:6,2100:7; quick 1000:5)")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up [s] (default: the preset's 3600; quick 120)")
    ap.add_argument("--horizon", type=float, default=None,
                    help=f"evaluation window [s] (default {DEFAULT_HORIZON:g}; quick {QUICK['horizon']:g})")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise, the AV offsets, SUMO and microsim")
    ap.add_argument("--no-lane-change", action="store_true",
                    help="no lane changes on either side (LC mode 0 in SUMO, lane_change.enabled=false in microsim)")
    ap.add_argument("--keep", action="store_true",
                    help="keep the SUMO files (network, state, log) in DIR/sumo_twin_files")
    return ap


@dataclass(frozen=True)
class Plan:
    """What one run measures, from the command line."""
    cells: tuple        # ((inflow [veh/h/lane], end speed [m/s]), ...)
    warmup: float       # [s]
    horizon: float      # [s]
    seed: int           # [-]
    lane_change: bool   # lane changes on both sides [-]
    quick: bool         # the smoke-test sizes (QUICK) [-]
    out: Path           # output directory
    keep: bool          # keep the SUMO files in out/sumo_twin_files [-]


def make_plan(args, base):
    """The Plan of a parsed command line: QUICK or the defaults where a flag is not given."""
    sizes = QUICK if args.quick else dict(warmup=base.sim.warmup, horizon=DEFAULT_HORIZON, cells=DEFAULT_CELLS)
    return Plan(cells=args.cells or sizes["cells"],
                warmup=args.warmup if args.warmup is not None else sizes["warmup"],
                horizon=args.horizon if args.horizon is not None else sizes["horizon"],
                seed=args.seed, lane_change=not args.no_lane_change, quick=args.quick, out=Path(args.out),
                keep=args.keep)


def _lc_mode_human(plan):
    return sumo.LC_MODE_HUMAN if plan.lane_change else sumo.LC_MODE_NONE


def settings(plan, base):
    """The JSON's settings: SUMO's modes and options, and the model constants the twin reads."""
    return {"speed_mode": sumo.SPEED_MODE, "lane_change_mode_human": _lc_mode_human(plan),
            "lane_change_mode_av": sumo.LC_MODE_NONE, "slow_down_s": sumo.SLOW_DOWN_S,
            "leader_range_m": sumo.LEADER_RANGE, "max_depart_delay_s": sumo.MAX_DEPART_DELAY,
            "fs_gap_recovery": base.av.fs.c, "fs_amax": base.av.fs.a_max,
            "fuel_model": fuel_model(base.energy.setup), "energy_setup": base.energy.setup,
            "approach_zone_m": APPROACH_ZONE, "state_precision": sumo.STATE_PRECISION,
            "speed_tolerance_ms": SPEED_TOL, "safe_velocity_decel": -base.vehicle.accel_min,
            "failsafes": ["obey_speed_limit", "safe_velocity (a stop at -accel_min fits)",
                          "clip [accel_min, accel_max]"]}


def run_twin(plan, tools, t_start):
    """Every cell in SUMO: (rows keyed by (cell, method), one record per libsumo session)."""
    keep = plan.out / "sumo_twin_files" if plan.keep else None
    tmp = Path(tempfile.mkdtemp(prefix="sumo_twin_"))
    twin, sumo_runs = {}, []
    try:
        for q, u in plan.cells:
            cfg = twin_config(q, u, plan.warmup, plan.horizon, plan.seed)
            folder = (keep or tmp) / f"q{q:g}_u{u:g}"
            rows, phases, scen = run_cell(tools, cfg, plan.seed, folder, plan.lane_change, t_start)
            twin.update({((q, u), method): row for method, row in rows.items()})
            sumo_runs.append({"cell": [q, u], "phases_s": phases, "edges": scen.edges,
                              "offsets": scen.offsets, "end_s": scen.end,
                              "sumo_log_tail": sumo.log_tail(folder / "sumo.log")})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return twin, sumo_runs


def table_rows(plan, twin, ms_rows):
    """The rows of both tables: per cell and method, the twin's, then each microsim variant's."""
    rows = []
    labels = [label for label, _ in microsim_variants(plan.lane_change)]
    for q, u in plan.cells:
        for method, _ in METHODS:
            head = {"cell": _cell_name(q, u), "inflow": q, "end_speed": u, "method": method}
            rows.append({**head, "simulator": "SUMO twin", **twin[((q, u), method)]})
            rows.extend({**head, "simulator": label, **ms_rows[((q, u), method, label)]} for label in labels)
    return rows


def _skip(out, data, reason):
    log(f"SKIPPED sumo_twin: {reason}")
    data["skipped"] = reason
    write_json(out / "sumo_twin.json", data)
    write_text(out / "sumo_twin.txt", f"SKIPPED sumo_twin: {reason}\n")
    return data


def _notes(plan, tools, sumo_wall, ms_wall):
    model = microsim_model()
    return [f"{tools.versions['libsumo_api'][1]} via libsumo, speed mode {sumo.SPEED_MODE}, "
            f"lane-change mode {_lc_mode_human(plan)} (humans) / {sumo.LC_MODE_NONE} (AVs); "
            f"SUMO phases {sumo_wall:.1f} s, microsim {ms_wall:.1f} s",
            f"microsim rows: the preset's road.limit_model={model['limit_model']}, "
            f"road.approach={model['approach']}; the twin is Flow's: hard cap, no approach rule"]


def main(argv=None):
    args = _parser().parse_args(argv)
    t_start = time.perf_counter()
    base = scenarios.get(PRESET)
    plan = make_plan(args, base)
    data = {"benchmark": "sumo_twin", "quick": plan.quick, "scenario": PRESET, "cells": [list(c) for c in plan.cells],
            "warmup_s": plan.warmup, "horizon_s": plan.horizon, "dt_s": base.sim.dt, "seed": plan.seed,
            "lane_changes": plan.lane_change,
            "units": {"speeds": "m/s", "accel": "m/s^2", "mpg": "mile/gal", "outflow_vph_per_lane": "veh/h/lane",
                      "lane_changes_per_vkm": "lane changes per control-range vehicle-km", "distance_m": "m",
                      "wall_s": "s"}}
    tools = sumo.find_sumo()
    data["versions"] = tools.versions
    if tools.lib_skip:
        return _skip(plan.out, data, f"install SUMO and libsumo with {sumo.INSTALL_HINT} ({tools.lib_skip})")
    data["settings"] = settings(plan, base)
    twin, sumo_runs = run_twin(plan, tools, t_start)
    sumo_wall = sum(sum(r["phases_s"].values()) for r in sumo_runs)
    log(f"[{time.perf_counter() - t_start:7.1f} s] SUMO twin done: {sumo_wall:.1f} s; running microsim "
        f"({len(plan.cells)} cells x {len(METHODS)} methods x {len(microsim_variants(plan.lane_change))} variants, "
        "1 thread) ...")
    ms_rows, ms_info = run_microsim(plan.cells, plan.warmup, plan.horizon, plan.seed, plan.lane_change)
    log(f"[{time.perf_counter() - t_start:7.1f} s] microsim done: {ms_info['wall_s']:.1f} s "
        f"(warm-up loop {ms_info['warmup_wall_s']:.1f} s, window {ms_info['eval_wall_s']:.1f} s, "
        f"compile {ms_info['compile_s']:.1f} s, {ms_info['warmups_cached']} warm-ups cached)")
    rows = table_rows(plan, twin, ms_rows)
    data.update({"rows": rows, "sumo_runs": sumo_runs, "sumo_wall_s": sumo_wall, "microsim": ms_info,
                 "microsim_model": microsim_model(), "machine": machine_info([1])})
    example = twin_config(*plan.cells[0], plan.warmup, plan.horizon, plan.seed)
    tables = [comparison_table(rows, example, plan.lane_change),
              checks_table([r for r in rows if r["simulator"] == "SUMO twin"], -base.vehicle.accel_min)]
    finish(plan.out, "sumo_twin", data, tables, t_start, notes=_notes(plan, tools, sumo_wall, ms_info["wall_s"]))
    return data


if __name__ == "__main__":
    main()
