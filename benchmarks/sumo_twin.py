"""A Flow-style SUMO twin of the study: SUMO moves and lane-changes the vehicles, Python computes their accelerations.

    python -m benchmarks.sumo_twin [--out DIR] [--preset i210|i210-network|merge|lane-drop[,...]]
                                   [--cells 2100:5,2100:6,2100:7] [--warmup S] [--horizon S]
                                   [--seed N | --seeds 0,1,...] [--speed-factor] [--quick]
                                   [--no-lane-change] [--no-microsim] [--keep]

Each preset's cells (merge and lane-drop: one, the preset itself) run in SUMO (LC2013 lane
changes, SUMO's insertion and leader search) under the paper's controllers and Flow's
failsafes, beside microsim on the same cells and seeds; SUMO is reached through
benchmarks/sumo.py, which builds a road of segments as one edge per segment. With
--speed-factor every SUMO cell runs once more with the authors' vType speedFactor.
docs/benchmarks.md describes the control, the failsafes, SUMO's modes and the metrics. Writes
DIR/sumo_twin.json and DIR/sumo_twin.txt (default DIR: out/bench); without libsumo or
netconvert it says what to install, writes the `skipped` reason and exits 0.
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
from microsim.kernels.lane_ends import STOPPED
from microsim.kernels.step import SEGMENT_EPS_GAL, SEGMENT_M, SEGMENT_MPG_MAX
from microsim.output.table import render
from microsim.params import APPROACH_ZONE
from microsim.simulate import simulate

PRESET = "i210"            # the default preset
GRID_PRESETS = ("i210", "i210-network")   # presets whose cells are (inflow, end speed) pairs of the study's grid
PRESETS = GRID_PRESETS + ("merge", "lane-drop")   # the others run one cell: the preset itself
DEFAULT_CELLS = ((2100.0, 5.0), (2100.0, 6.0), (2100.0, 7.0))  # (inflow [veh/h/lane], end speed [m/s])
DEFAULT_HORIZON = 1200.0   # [s] the authors' evaluation window on the I-210 presets (3000 steps)
QUICK = dict(warmup=120.0, horizon=60.0, cells=((1000.0, 5.0),))  # smoke test, seconds of wall time: [s], [s], cells
METHODS = (("baseline", "idm"), ("expert", "expert"))  # (name, microsim av.controller)
TWIN, TWIN_SF = "SUMO twin", "SUMO twin, speed factor"   # the SUMO rows' simulator labels
NETWORK_KEYS = ("outflow_vph_per_lane", "mean_speed", "speed_std", "accel_abs_mean_paper", "accel_abs_mean",
                "lane_changes_per_km_h", "vehicles_stuck", "lane_end_waits")  # the networks summary's metrics
SPEED_TOL = 1e-6           # [m/s] a speed read back further than this from the command was changed by SUMO
BAR_EVERY = 250            # [steps] between updates of the progress bar
ROUNDING = 1e-9            # [-] a difference of two means within this share of them is rounding, not beyond the spread

# microsim metrics shown, in table order, then the checks kept beside them (lane_changes_per_vkm is derived)
MICROSIM_KEYS = ("outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed", "accel_abs_mean_paper",
                 "accel_abs_mean", "mpg", "mpg_segments", "lane_changes", "distance_m", "vehicles_final",
                 "vehicles_waiting", "vehicles_stuck", "lane_end_waits")
MICROSIM_CHECKS = ("collisions", "safety_interventions", "safety_hard_stops", "av_share", "vehicle_steps_control_range",
                   "vehicles_entered", "vehicles_exited")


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
    mandatory: float           # within this of its lane's end an AV drives as a human [m]
    length: float              # vehicle length [m]
    stuck_after: float         # a vehicle stopped at its lane's end this long is stuck [s]

    @classmethod
    def of(cls, cfg):
        veh = cfg.vehicle
        x0, x1 = cfg.control_range()
        return cls(dt=cfg.sim.dt, idm=cfg.idm, fs=cfg.av.fs, a_min=veh.accel_min, a_max=veh.accel_max,
                   b_safe=-veh.accel_min, u=cfg.road.end_speed, ctrl_start=x0, ctrl_end=x1,
                   penetration=cfg.av.penetration, mandatory=cfg.lane_change.mandatory_distance,
                   length=veh.length, stuck_after=cfg.lane_change.stuck_after)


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
    entered: int = 0                  # departures [-]
    vehicles_start: int = 0           # on the road at the window's start [-]
    lane_end_waits: int = 0           # vehicle-steps stopped at a lane's end (microsim's lane_end_waits) [-]
    use: object = None                # LaneUse of the window's readings, None to skip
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
        self.lane_end_waits += int(at_lane_end(fleet, self.drv).sum())
        if self.use is not None:
            self.use.add(fleet.x, fleet.lane, fleet.v)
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
            "outflow_vph_per_lane": self.exits / cfg.sim.horizon * 3600.0 / cfg.road.inflow_lanes,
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
            "lane_changes_per_km_h": lane_changes_per_km_h(self.lc_all, cfg),
            "lane_end_waits": self.lane_end_waits,
            "distance_m": self.dist_m,
            "fuel_g": self.fuel_g,
            "vehicle_steps_control_range": n,
            "av_share": self.n_av / n if n else math.nan,
            "collisions": self.collisions,
            "sumo_overrides": self.overrides,
            "slow_limit_violations": self.slow_violations,
            "safe_velocity_caps": self.safe_caps,
            "vehicles_exited": self.exits,
            "vehicles_entered": self.entered,
            "vehicles_start": self.vehicles_start,
        }


class LaneUse:
    """Vehicles and their mean speed in each lane of each edge (the front bumper's), summed over readings."""

    def __init__(self, edges, starts, lanes):
        self.edges, self.starts = list(edges), np.asarray(starts, np.float64)
        self.n = np.zeros((len(self.edges), lanes))
        self.sv = np.zeros((len(self.edges), lanes))
        self.readings = 0

    def add(self, front, lane, v):
        k = np.clip(np.searchsorted(self.starts, front, side="right") - 1, 0, len(self.edges) - 1)
        np.add.at(self.n, (k, lane), 1.0)
        np.add.at(self.sv, (k, lane), v)
        self.readings += 1

    def summary(self):
        """{"edges", "vehicles": per edge and lane the mean count [-], "speed": their mean speed [m/s], None
        where nobody was}."""
        r = max(self.readings, 1)
        speed = [[float(sv / n) if n else None for n, sv in zip(rn, rs)] for rn, rs in zip(self.n, self.sv)]
        return {"edges": self.edges, "vehicles": (self.n / r).round(3).tolist(), "speed": speed}


def lane_changes_per_km_h(changes, cfg):
    """Lane changes anywhere on the road in the window per km of road per hour [1/(km h)]."""
    return changes / (cfg.road.length / 1000.0) / (cfg.sim.horizon / 3600.0)


def at_lane_end(fleet, drv):
    """The vehicles waiting at their lane's end: stopped (below STOPPED) with the front within one
    vehicle length of it (microsim.kernels.lane_ends.waits) [-]."""
    return (fleet.v < STOPPED) & (fleet.lane_end - fleet.x <= drv.length)


# ---- the libsumo session -------------------------------------------------------------------

def has_lane_ends(scen):
    """Whether a lane of the scenario's road ends before the road's end."""
    return any(e < math.inf for ends in (scen.lane_ends or {}).values() for e in ends)


class Session:
    """One libsumo run of one cell: warm-up, saved state, then one window per method."""

    def __init__(self, ls, cfg, scen, lane_change):
        self.ls, self.cfg, self.scen = ls, cfg, scen
        self.drv = Driving.of(cfg)
        self.min_gap = ls.vehicletype.getMinGap(sumo.VTYPE)   # SUMO's leader distance leaves it out [m]
        self.lc_human = sumo.LC_MODE_HUMAN if lane_change else sumo.LC_MODE_NONE
        self.lane_ends = has_lane_ends(scen)
        self.lc_av = lc_mode_av(self.lane_ends)
        self.avs = set()
        self.credit = None          # per-lane AV credit of the inflow, None = no AVs
        self.fs_on = False
        self.collisions_total = 0
        self.wait = {}              # id -> time stopped at its lane's end without a break [s]
        self.wait_saved = {}        # the same at the saved warm-up state

    # vehicles and their modes

    def make_av(self, vid):
        self.avs.add(vid)
        self.ls.vehicle.setLaneChangeMode(vid, self.lc_av)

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
            if self.scen.first:
                lane += self.scen.first[self.ls.vehicle.getRoadID(vid)]
            self.credit[lane] = self.count(self.credit[lane], vid)

    def restart(self):
        """In a session started from the saved state: no AVs yet, every vehicle subscribed and given its
        modes (TraCI's are not in the state), the lane-end waits as they were at the saved state."""
        self.avs, self.credit, self.fs_on = set(), None, False
        self.wait = dict(self.wait_saved)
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

    def track_waits(self, fleet):
        """Each vehicle at its lane's end waits dt longer, any other starts again from 0."""
        if not self.lane_ends:
            return
        dt, old = self.drv.dt, self.wait
        self.wait = {vid: old.get(vid, 0.0) + dt for vid in np.asarray(fleet.ids, object)[at_lane_end(fleet, self.drv)]}

    def stuck(self):
        """Vehicles on the road that have waited at their lane's end for stuck_after or longer [-]."""
        on = set(self.ls.vehicle.getIDList())
        return sum(1 for vid, w in self.wait.items() if vid in on and w >= self.drv.stuck_after - 1e-9)

    # stepping

    def command(self, fleet, rng):
        """(raw command, noise-free command after failsafes, applied next speed, AV mask, safe-velocity mask).

        A lane's end is a standing leader at E (docs/model.md section 4): the raw IDM is the smaller of
        the two, and the safe velocity is bounded by a stop there; an AV within `mandatory` of its
        lane's end drives as a human (without noise) inside the control range."""
        d, i = self.drv, self.drv.idm
        n = len(fleet.ids)
        raw = np.empty(n)
        idm_batch(fleet.v, fleet.has_leader, fleet.v_lead, fleet.gap, i.v0, i.T, i.a, i.b, i.delta, i.s0, raw)
        ends = np.flatnonzero(fleet.lane_end < math.inf)
        d_end = fleet.lane_end[ends] - fleet.x[ends]   # [m] front bumper to the lane's end
        if ends.size:
            r_end = np.empty(ends.size)
            idm_batch(fleet.v[ends], np.ones(ends.size, bool), np.zeros(ends.size), d_end, i.v0, i.T, i.a, i.b,
                      i.delta, i.s0, r_end)
            raw[ends] = np.minimum(raw[ends], r_end)
        is_av = np.fromiter((vid in self.avs for vid in fleet.ids), bool, n) if self.avs else np.zeros(n, bool)
        ctrl_av = is_av & (fleet.x >= d.ctrl_start) & (fleet.x < d.ctrl_end) if self.fs_on else np.zeros(n, bool)
        fs = ctrl_av.copy()
        fs[ends[d_end <= d.mandatory]] = False
        if fs.any():
            raw[fs] = expert_commands(fleet, fs, d)
        noise = rng.normal(0.0, i.noise, n) * math.sqrt(d.dt) if i.noise > 0 else np.zeros(n)
        noise[ctrl_av] = 0.0
        v_safe = safe_speed(fleet.v, fleet.has_leader, fleet.gap, fleet.v_lead, d.dt, d.b_safe)
        if ends.size:
            v_safe[ends] = np.minimum(v_safe[ends], safe_speed(fleet.v[ends], True, d_end, 0.0, d.dt, d.b_safe))
        a_applied, capped = failsafes(raw + noise, fleet.v, fleet.limit, v_safe, d)
        a_clean, _ = failsafes(raw, fleet.v, fleet.limit, v_safe, d)
        v_next = np.maximum(fleet.v + a_applied * d.dt, 0.0)
        return raw, a_clean, v_next, is_av, capped

    def step(self, window):
        """SUMO's step, the new vehicles taken over, the departures, arrivals and collisions counted."""
        ls = self.ls
        ls.simulationStep()
        departed, arrived = sumo.departures(ls)
        for vid in departed:
            self.departed(vid)
        hits = ls.simulation.getCollidingVehiclesNumber()
        self.collisions_total += hits
        if window is not None:
            window.exits += len(arrived)
            window.entered += len(departed)
            window.collisions += hits

    def run(self, n_steps, rng, window=None, first_step=0, desc=""):
        """n_steps steps of Flow-style control; with a window, its sums over every step."""
        slow_down = self.ls.vehicle.slowDown
        half = first_step + n_steps // 2
        prev = None
        bar = _bar(n_steps, desc)
        for k in range(n_steps):
            fleet = self.read()
            self.track_waits(fleet)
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
            fleet = self.read()
            self.track_waits(fleet)
            window.after(fleet, prev)
        return window


def lc_mode_av(lane_ends):
    """The AVs' lane-change mode: none, or strategic changes only where a lane ends (they must leave it)."""
    return sumo.LC_MODE_STRATEGIC if lane_ends else sumo.LC_MODE_NONE


def _bar(total, desc):
    """A tqdm bar over steps on a terminal, none otherwise (the phase lines say the same)."""
    if not desc or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)


class Case(NamedTuple):
    """One cell of one preset."""
    preset: str       # scenarios preset
    q: float          # inflow [veh/h/lane]
    u: float          # end speed [m/s]
    warmup: float     # [s]
    horizon: float    # [s]

    @property
    def name(self):
        return _cell_name(self.q, self.u) if self.preset in GRID_PRESETS else self.preset


def twin_config(q, u, warmup, horizon, seed, preset=PRESET):
    return scenarios.get(preset, {"inflow.rate": float(q), "road.end_speed": float(u), "sim.warmup": float(warmup),
                                  "sim.horizon": float(horizon), "sim.seed": int(seed)})


def case_config(case, seed):
    return twin_config(case.q, case.u, case.warmup, case.horizon, seed, case.preset)


def _cell_name(q, u):
    return f"q{q:g} u{u:g}"


def _start(tools, options, sumo_log):
    with sumo.quiet_stdout(sumo_log):
        sumo.start_libsumo(tools, options)


def _close(ls, sumo_log):
    with sumo.quiet_stdout(sumo_log):
        ls.close()


def _window(s, tools, cfg, seed, method, state, folder, name):
    """One method's evaluation window in a libsumo session started from the saved warm-up: (its Window,
    AVs placed). A fresh session, not loadState in the warm-up's: after a second loadState in one
    session SUMO 1.28 can leave a vehicle that a flow inserts at the state's time standing at its
    departure point (measured on lane-drop: its speed never applied, the window's numbers changed)."""
    sumo_log = folder / "sumo.log"
    _start(tools, sumo.sumo_options(cfg, s.scen, folder / f"statistics_{method}.xml", seed, state), sumo_log)
    try:
        s.restart()
        n_av = s.place_avs(np.random.default_rng([seed, 1])) if method == "expert" else 0
        win = Window(s.drv, cfg.road.end_speed, cfg.energy.setup)
        win.vehicles_start = s.ls.vehicle.getIDCount()
        win.use = LaneUse(s.scen.edges, [s.scen.offsets[e] for e in s.scen.edges], cfg.road.lanes)
        s.run(cfg.sim.horizon_steps, np.random.default_rng([seed, 2]), win, first_step=cfg.sim.warmup_steps,
              desc=f"{name} {method}")
        vehicles = sumo.on_road(s.ls)
        stuck = s.stuck()
    finally:
        _close(s.ls, sumo_log)
    return win, n_av, vehicles, stuck


def _run_methods(s, tools, cfg, seed, state, folder, warm, t_start, name):
    """Every method's window from the saved warm-up: (row dict per method, wall seconds per method).
    warm: what the rows report of the end of the warm-up."""
    H = cfg.sim.horizon_steps
    rows, phases = {}, {}
    for method, _ in METHODS:
        t0 = time.perf_counter()
        win, n_av, (on_road, waiting), stuck = _window(s, tools, cfg, seed, method, state, folder, name)
        wall = time.perf_counter() - t0
        phases[f"{method}_s"] = wall
        row = win.summary(cfg)
        row["lane_use"] = win.use.summary()
        row["vehicles_final"], row["vehicles_waiting"], row["vehicles_stuck"] = on_road, waiting, stuck
        row["conserved"] = row["vehicles_start"] + row["vehicles_entered"] == row["vehicles_exited"] + on_road
        row.update({"avs_placed": n_av, "avs_total": len(s.avs), "wall_s": wall, **warm})
        rows[method] = row
        log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: {method} {cfg.sim.horizon:g} s ({H} steps) in "
            f"{wall:.1f} s; outflow {row['outflow_vph_per_lane']:.0f} veh/h/lane, mean v {row['mean_speed']:.2f} m/s"
            + (f", {n_av} AVs placed, {len(s.avs)} in all" if method == "expert" else ""))
    return rows, phases


def run_cell(tools, cfg, seed, folder, lane_change, t_start, name=None, speed_factor=None):
    """Warm-up once and save the state, then baseline and expert each from it: (row per method, phase
    walls, Scenario). speed_factor: the vType's speedFactor distribution (sumo.SPEED_FACTOR_FLOW), None for 1."""
    ls = tools.libsumo
    folder = Path(folder)
    scen = sumo.sumo_scenario(cfg, folder, tools, speed_factor=speed_factor)
    state, sumo_log = folder / "warmup_state.xml", folder / "sumo.log"
    name = name or _cell_name(cfg.inflow.rate, cfg.road.end_speed)
    w = cfg.sim.warmup_steps
    _start(tools, sumo.sumo_options(cfg, scen, folder / "statistics.xml", seed) + sumo.state_options(), sumo_log)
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
        s.wait_saved = dict(s.wait)
    finally:
        _close(ls, sumo_log)
    log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: warm-up {cfg.sim.warmup:g} s ({w} steps) in "
        f"{warmup_s:.1f} s; {on_road} on the road, {waiting} waiting")
    rows, phases = _run_methods(s, tools, cfg, seed, state, folder, warm, t_start, name)
    return rows, {"warmup_s": warmup_s, **phases}, scen


# ---- microsim ------------------------------------------------------------------------------

def microsim_variants(lane_change, preset=PRESET):
    """(label, extra overrides) of the microsim runs: the preset's model, and, on a road with a slow
    segment (which the approach rule anticipates), the same with the approach rule switched."""
    base = {} if lane_change else {"lane_change.enabled": False}
    road = scenarios.get(preset).road
    if road.slow_start >= road.length:
        return [("microsim", base)]
    flip = not road.approach
    return [("microsim", base), (f"microsim, approach {'on' if flip else 'off'}", {**base, "road.approach": flip})]


def microsim_model(preset=PRESET):
    """The preset's longitudinal settings that the twin's semantics depend on."""
    r = scenarios.get(preset).road
    return {"limit_model": r.limit_model, "approach": r.approach}


def _microsim_row(m, ov, cfg):
    row = {k: m[k] for k in MICROSIM_KEYS}
    dist = m["distance_m"]
    row["lane_changes_per_vkm"] = m["lane_changes"] / (dist / 1000.0) if dist else None
    row["lane_changes_per_km_h"] = lane_changes_per_km_h(m["lane_changes"], cfg)
    row.update({k: m[k] for k in MICROSIM_CHECKS})
    row["conserved"] = m["vehicles_entered"] == m["vehicles_exited"] + m["vehicles_final"]
    row["overrides"] = ov
    return row


def microsim_lane_use(cfg):
    """LaneUse of one microsim run's window, from its recorded frames (every sim.record_every)."""
    res = simulate([cfg], threads=1, record=True)
    tr = res.trajectories[0]
    edges = sumo.road_edges(cfg.road)
    use = LaneUse([e.id for e in edges], [e.start for e in edges], cfg.road.lanes)
    for f in range(len(tr.t)):
        on = tr.lane[f] >= 0
        use.add(tr.x[f, on] + cfg.vehicle.length, tr.lane[f, on].astype(np.int64), tr.v[f, on])
    return use.summary()


def run_microsim(cases, seeds, lane_change):
    """Every (variant, cell, seed, method), one batch a preset on one thread: (rows keyed by (preset,
    cell, method, label, seed), timings by preset, errors by preset)."""
    rows, info, errors = {}, {}, {}
    for preset in dict.fromkeys(c.preset for c in cases):
        jobs, configs = [], []
        for label, extra in microsim_variants(lane_change, preset):
            for case in (c for c in cases if c.preset == preset):
                for seed in seeds:
                    for method, controller in METHODS:
                        ov = {"inflow.rate": float(case.q), "road.end_speed": float(case.u),
                              "sim.horizon": float(case.horizon), "sim.warmup": float(case.warmup),
                              "sim.seed": int(seed), "av.controller": controller, **extra}
                        configs.append(scenarios.get(preset, ov))
                        jobs.append((case.name, method, label, seed, ov))
        t0 = time.perf_counter()
        try:
            res = simulate(configs, threads=1)
        except Exception as e:   # the SUMO rows are kept; the JSON says why microsim's are missing
            errors[preset] = f"{type(e).__name__}: {e}"
            log(f"microsim failed on {preset}: {errors[preset]}")
            continue
        wall = time.perf_counter() - t0
        for (name, method, label, seed, ov), m, cfg in zip(jobs, res.metrics, configs):
            rows[(preset, name, method, label, seed)] = row = _microsim_row(m, ov, cfg)
            if label == "microsim" and seed == seeds[0]:   # one seed's lane use beside the twin's (one run each)
                row["lane_use"] = microsim_lane_use(cfg)
        info[preset] = {"wall_s": wall, "warmup_wall_s": res.warmup_wall_s, "eval_wall_s": res.wall_s,
                        "compile_s": res.compile_s, "warmups_cached": res.warmups_cached, "batch": len(configs),
                        "threads": 1}
    return rows, info, errors


# ---- tables --------------------------------------------------------------------------------

COLUMNS = (("outflow vph/lane", "outflow_vph_per_lane", 0), ("mean v", "mean_speed", 2), ("std v", "speed_std", 2),
           ("approach v", "approach_speed", 2), ("|a| paper", "accel_abs_mean_paper", 3),
           ("|a| ours", "accel_abs_mean", 3), ("mpg", "mpg", 2), ("mpg seg", "mpg_segments", 2),
           ("LC/veh-km", "lane_changes_per_vkm", 3), ("LC/km/h", "lane_changes_per_km_h", 1),
           ("on road", "vehicles_final", 0), ("waiting", "vehicles_waiting", 0), ("stuck", "vehicles_stuck", 0),
           ("end waits", "lane_end_waits", 0))


def case_label(preset, cell):
    return f"{preset} {cell}" if preset in GRID_PRESETS else preset


def comparison_table(rows, cases, lane_change):
    body = [[case_label(r["preset"], r["cell"]), r["method"], r["simulator"], r["seed"]]
            + [fmt_value(r[k], d) for _, k, d in COLUMNS] for r in rows]
    windows = "; ".join(f"{case_label(c.preset, c.name)}: [{a:g}, {b:g}) m, {c.horizon:g} s after {c.warmup:g} s"
                        for c, (a, b) in ((c, case_config(c, 0).control_range()) for c in cases))
    return render(["case", "method", "simulator", "seed"] + [c[0] for c in COLUMNS], body,
                  title=(f"SUMO twin (LC2013, Flow-style control in Python) vs microsim over the control range "
                         f"({windows}){'' if lane_change else ', lane changes off on both sides'} "
                         "(speeds m/s, |a| m/s^2, mpg mile/gal, LC/km/h: lane changes per km of road per hour; "
                         "waiting: SUMO's backlog after --max-depart-delay drops, microsim's never-dropped queue)"))


def checks_table(twin_rows, b_safe):
    body = [[case_label(r["preset"], r["cell"]), r["method"], r["simulator"], r["seed"], fmt_value(r["avs_total"]),
             fmt_value(r["av_share"], 3), fmt_value(r["collisions_warmup"]), fmt_value(r["collisions"]),
             fmt_value(r["sumo_overrides"]), fmt_value(r["slow_limit_violations"]), fmt_value(r["safe_velocity_caps"]),
             fmt_value(r["lane_changes"]), fmt_value(r["conserved"]), fmt_value(r["wall_s"], 1)] for r in twin_rows]
    return render(["case", "method", "simulator", "seed", "AVs", "AV share", "collis. warm-up", "collis. window",
                   "SUMO overrides", "slow-limit viol.", "safe-v caps", "lane chg", "conserved", "wall s"], body,
                  title=("SUMO twin checks (window unless noted; overrides: speeds SUMO did not apply as "
                         f"commanded; slow-limit viol.: on the slow edge above max(end speed, v - {b_safe:g} dt); "
                         "safe-v caps: vehicle-steps bound by safe_velocity; conserved: on the road at the start "
                         "+ entered = exited + on the road at the end)"))


def _spread(values):
    """Mean and spread (max - min) over the seeds of the finite values."""
    vals = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    if not vals:
        return {"mean": None, "spread": None, "values": []}
    return {"mean": sum(vals) / len(vals), "spread": max(vals) - min(vals), "values": vals}


def compare(a, b):
    """metric -> a's mean minus b's, the larger of the two seed spreads, and whether the difference
    exceeds it; None without both."""
    if a is None or b is None:
        return None
    out = {}
    for k in NETWORK_KEYS:
        if a[k]["mean"] is None or b[k]["mean"] is None:
            out[k] = {"diff": None, "spread": None, "beyond": None}
            continue
        d, spread = a[k]["mean"] - b[k]["mean"], max(a[k]["spread"], b[k]["spread"])
        scale = max(1.0, abs(a[k]["mean"]), abs(b[k]["mean"]))
        out[k] = {"diff": d, "spread": spread, "beyond": abs(d) > spread + ROUNDING * scale}
    return out


def network_summary(rows):
    """Per (preset, cell, method): each simulator's mean and seed spread of NETWORK_KEYS, the twin
    against microsim and the twin with the speed factor against the twin without it."""
    groups = {}
    for r in rows:
        groups.setdefault((r["preset"], r["cell"], r["method"]), {}).setdefault(r["simulator"], []).append(r)
    out = []
    for (preset, cell, method), sims in groups.items():
        stats = {sim: {k: _spread([r.get(k) for r in rs]) for k in NETWORK_KEYS} for sim, rs in sims.items()}
        out.append({"preset": preset, "cell": cell, "method": method,
                    "seeds": sorted({r["seed"] for rs in sims.values() for r in rs}), "stats": stats,
                    "twin_vs_microsim": compare(stats.get(TWIN), stats.get("microsim")),
                    "speed_factor_vs_twin": compare(stats.get(TWIN_SF), stats.get(TWIN))})
    return out


def networks_table(summary):
    def cell(st):
        if st["mean"] is None:
            return "-"
        return f"{st['mean']:.2f}" if not st["values"] or len(st["values"]) < 2 else \
            f"{st['mean']:.2f} ±{st['spread'] / 2:.2f}"
    body = []
    for e in summary:
        for sim, st in e["stats"].items():
            body.append([case_label(e["preset"], e["cell"]), e["method"], sim] + [cell(st[k]) for k in NETWORK_KEYS])
        for what, cmp in (("twin - microsim", e["twin_vs_microsim"]),
                          ("speed factor - twin", e["speed_factor_vs_twin"])):
            if cmp:
                body.append([case_label(e["preset"], e["cell"]), e["method"], what]
                            + [("-" if c["diff"] is None else f"{c['diff']:+.2f}{' *' if c['beyond'] else ''}")
                               for c in (cmp[k] for k in NETWORK_KEYS)])
    return render(["case", "method", "simulator"] + list(NETWORK_KEYS), body,
                  title="Networks: mean ±half the spread over the seeds; differences of the means, * where larger "
                        "than the larger seed spread (max - min) of the two")


def lane_use_table(rows, seed):
    """Each edge's mean vehicles a lane (and their mean speed) over the window, the twin's and microsim's
    rows of one seed."""
    shown = [r for r in rows if r["seed"] == seed and "lane_use" in r and r["simulator"] in (TWIN, "microsim")]
    lanes = max((len(r["lane_use"]["vehicles"][0]) for r in shown), default=0)
    body = []
    for r in shown:
        u = r["lane_use"]
        for e, ns, vs in zip(u["edges"], u["vehicles"], u["speed"]):
            cells = ["-" if v is None else f"{n:.1f} @ {v:.1f}" for n, v in zip(ns, vs)]
            body.append([case_label(r["preset"], r["cell"]), r["method"], r["simulator"], e]
                        + cells + [""] * (lanes - len(cells)))
    return render(["case", "method", "simulator", "edge"] + [f"lane {l}" for l in range(lanes)], body,
                  title=f"Lane use, seed {seed}: mean vehicles in each lane of each edge (by the front bumper) @ "
                        "their mean speed [m/s] over the window; lane 0 the rightmost")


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


def parse_presets(text):
    """'i210-network,merge' -> ('i210-network', 'merge'); each one of PRESETS."""
    names = tuple(t.strip() for t in text.split(","))
    bad = [n for n in names if n not in PRESETS]
    if bad or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"--preset {text!r}: a comma-separated list of distinct presets among "
                                         f"{', '.join(PRESETS)}")
    return names


def parse_seeds(text):
    """'0,1,2' -> (0, 1, 2)."""
    try:
        seeds = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r} must be whole numbers, e.g. 0,1") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"--seeds {text!r} repeats a seed")
    return seeds


def _parser():
    ap = parser(__doc__.splitlines()[0], repeats_help=None, threads=False,
                quick_help=(f"tiny run for the smoke test (warm-up {QUICK['warmup']:g} s, "
                            f"horizon {QUICK['horizon']:g} s, one cell at 1000 veh/h/lane on the I-210 presets)"))
    ap.add_argument("--preset", type=parse_presets, default=(PRESET,),
                    help=f"preset or comma-separated presets among {', '.join(PRESETS)} (default {PRESET}); "
                         "merge and lane-drop run one cell, the preset itself")
    ap.add_argument("--cells", type=parse_cells, default=None,
                    help="INFLOW:END_SPEED,... [veh/h/lane:m/s] of the I-210 presets (default 2100:5,2100:6,2100:7; "
                         "quick 1000:5)")
    ap.add_argument("--warmup", type=float, default=None,
                    help="warm-up [s] (default: the preset's, 3600 on the I-210 presets; quick 120)")
    ap.add_argument("--horizon", type=float, default=None,
                    help=f"evaluation window [s] (default {DEFAULT_HORIZON:g} on the I-210 presets, the preset's "
                         f"own elsewhere; quick {QUICK['horizon']:g})")
    ap.add_argument("--seed", type=int, default=None, help="seed of the noise, the AV offsets, SUMO and microsim "
                                                           "(default 0)")
    ap.add_argument("--seeds", type=parse_seeds, default=None, help="several seeds, e.g. 0,1 (each cell runs once "
                                                                    "a seed; the tables give the spread)")
    ap.add_argument("--speed-factor", action="store_true",
                    help=f"run every SUMO cell once more with the authors' vType speedFactor={sumo.SPEED_FACTOR_FLOW}")
    ap.add_argument("--no-lane-change", action="store_true",
                    help="no lane changes on either side (LC mode 0 in SUMO, lane_change.enabled=false in microsim); "
                         "only on roads whose lanes all run to the end")
    ap.add_argument("--no-microsim", action="store_true", help="the SUMO twin only")
    ap.add_argument("--keep", action="store_true",
                    help="keep the SUMO files (network, state, log) in DIR/sumo_twin_files")
    return ap


@dataclass(frozen=True)
class Plan:
    """What one run measures, from the command line."""
    presets: tuple      # preset names
    cells: tuple        # --cells ((inflow [veh/h/lane], end speed [m/s]), ...), None for the defaults
    warmup: float       # --warmup [s], None for the defaults
    horizon: float      # --horizon [s], None for the defaults
    seeds: tuple        # [-]
    lane_change: bool   # lane changes on both sides [-]
    quick: bool         # the smoke-test sizes (QUICK) [-]
    out: Path           # output directory
    keep: bool          # keep the SUMO files in out/sumo_twin_files [-]
    speed_factor: bool = False   # run the SUMO cells with the authors' speed factor as well [-]
    microsim: bool = True        # run microsim beside the twin [-]

    def cases(self):
        """Every preset's cells with their warm-up and window (QUICK or the defaults where a flag is not given)."""
        out = []
        for preset in self.presets:
            base = scenarios.get(preset)
            grid = preset in GRID_PRESETS
            if self.quick:
                warmup, horizon = QUICK["warmup"], QUICK["horizon"]
            else:
                warmup, horizon = base.sim.warmup, DEFAULT_HORIZON if grid else base.sim.horizon
            warmup = self.warmup if self.warmup is not None else warmup
            horizon = self.horizon if self.horizon is not None else horizon
            cells = (self.cells or (QUICK["cells"] if self.quick else DEFAULT_CELLS)) if grid else \
                ((base.inflow.rate, base.road.end_speed),)
            out += [Case(preset, float(q), float(u), float(warmup), float(horizon)) for q, u in cells]
        return out

    def flags(self):
        """The flags, other than --out and --quick, that make this plan."""
        f = [] if self.presets == (PRESET,) else ["--preset", ",".join(self.presets)]
        f += [] if self.cells is None else ["--cells", ",".join(f"{q:g}:{u:g}" for q, u in self.cells)]
        f += [] if self.warmup is None else ["--warmup", f"{self.warmup:g}"]
        f += [] if self.horizon is None else ["--horizon", f"{self.horizon:g}"]
        f += [] if self.seeds == (0,) else ["--seeds", ",".join(str(s) for s in self.seeds)]
        f += ["--speed-factor"] if self.speed_factor else []
        f += [] if self.lane_change else ["--no-lane-change"]
        f += [] if self.microsim else ["--no-microsim"]
        return f


def make_plan(args, ap=None):
    """The Plan of a parsed command line."""
    if args.seed is not None and args.seeds is not None:
        (ap or _parser()).error("give --seed or --seeds, not both")
    seeds = args.seeds or ((args.seed if args.seed is not None else 0),)
    if args.no_lane_change:
        ends = [p for p in args.preset if any(e < math.inf for ivs in scenarios.get(p).road.layout().intervals
                                              for _, e in ivs)]
        if ends:
            (ap or _parser()).error(f"--no-lane-change: the lanes of {', '.join(ends)} end, and their vehicles "
                                    "must change to go on")
    return Plan(presets=args.preset, cells=args.cells, warmup=args.warmup, horizon=args.horizon, seeds=seeds,
                lane_change=not args.no_lane_change, quick=args.quick, out=Path(args.out), keep=args.keep,
                speed_factor=args.speed_factor, microsim=not args.no_microsim)


def _lc_mode_human(plan):
    return sumo.LC_MODE_HUMAN if plan.lane_change else sumo.LC_MODE_NONE


def settings(plan, base):
    """The JSON's settings: SUMO's modes and options, and the model constants the twin reads."""
    lane_ends = {p: any(e < math.inf for ivs in scenarios.get(p).road.layout().intervals for _, e in ivs)
                 for p in plan.presets}
    return {"speed_mode": sumo.SPEED_MODE, "lane_change_mode_human": _lc_mode_human(plan),
            "lane_change_mode_av": {p: lc_mode_av(e) for p, e in lane_ends.items()},
            "slow_down_s": sumo.SLOW_DOWN_S,
            "leader_range_m": sumo.LEADER_RANGE, "max_depart_delay_s": sumo.MAX_DEPART_DELAY,
            "fs_gap_recovery": base.av.fs.c, "fs_amax": base.av.fs.a_max,
            "fuel_model": fuel_model(base.energy.setup), "energy_setup": base.energy.setup,
            "approach_zone_m": APPROACH_ZONE, "state_precision": sumo.STATE_PRECISION,
            "speed_tolerance_ms": SPEED_TOL, "safe_velocity_decel": -base.vehicle.accel_min,
            "speed_factor": sumo.SPEED_FACTOR_FLOW if plan.speed_factor else None,
            "failsafes": ["obey_speed_limit", "safe_velocity (a stop at -accel_min fits, behind the leader and "
                          "before the lane's end)", "clip [accel_min, accel_max]"]}


def _variants(plan):
    """(simulator label, vType speedFactor) of the SUMO runs of each cell."""
    return [(TWIN, None)] + ([(TWIN_SF, sumo.SPEED_FACTOR_FLOW)] if plan.speed_factor else [])


def run_twin(plan, cases, tools, t_start):
    """Every cell, seed and SUMO variant: (rows keyed by (preset, cell, method, label, seed), one record
    per libsumo session)."""
    keep = plan.out / "sumo_twin_files" if plan.keep else None
    tmp = Path(tempfile.mkdtemp(prefix="sumo_twin_"))
    twin, sumo_runs = {}, []
    try:
        for case in cases:
            for seed in plan.seeds:
                for label, factor in _variants(plan):
                    cfg = case_config(case, seed)
                    tag = f"{case.preset}_{case.name.replace(' ', '_')}_s{seed}" + ("_sf" if factor else "")
                    folder = (keep or tmp) / tag
                    name = f"{case_label(case.preset, case.name)} seed {seed}" + (" speed factor" if factor else "")
                    rows, phases, scen = run_cell(tools, cfg, seed, folder, plan.lane_change, t_start, name, factor)
                    twin.update({(case.preset, case.name, method, label, seed): row for method, row in rows.items()})
                    sumo_runs.append({"preset": case.preset, "cell": case.name, "seed": seed, "simulator": label,
                                      "phases_s": phases, "edges": scen.edges, "offsets": scen.offsets,
                                      "first_lane": scen.first, "end_s": scen.end,
                                      "sumo_log_tail": sumo.log_tail(folder / "sumo.log")})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return twin, sumo_runs


def table_rows(plan, cases, twin, ms_rows):
    """The rows of the tables: per cell, method and seed, the twin's (and with the speed factor), then
    each microsim variant's that ran."""
    rows = []
    for case in cases:
        labels = [label for label, _ in microsim_variants(plan.lane_change, case.preset)] if plan.microsim else []
        for method, _ in METHODS:
            for seed in plan.seeds:
                head = {"preset": case.preset, "cell": case.name, "inflow": case.q, "end_speed": case.u,
                        "method": method, "seed": seed}
                key = (case.preset, case.name, method)
                rows.extend({**head, "simulator": label, **twin[key + (label, seed)]} for label, _ in _variants(plan))
                rows.extend({**head, "simulator": label, **ms_rows[key + (label, seed)]} for label in labels
                            if key + (label, seed) in ms_rows)
    return rows


def _skip(out, data, reason):
    log(f"SKIPPED sumo_twin: {reason}")
    data["skipped"] = reason
    write_json(out / "sumo_twin.json", data)
    write_text(out / "sumo_twin.txt", f"SKIPPED sumo_twin: {reason}\n")
    return data


def _notes(plan, tools, sumo_wall, ms_info, ms_errors):
    models = "; ".join(f"{p}: road.limit_model={m['limit_model']}, road.approach={m['approach']}"
                       for p, m in ((p, microsim_model(p)) for p in plan.presets))
    notes = [f"{tools.versions['libsumo_api'][1]} via libsumo, speed mode {sumo.SPEED_MODE}, "
             f"lane-change mode {_lc_mode_human(plan)} (humans) / {sumo.LC_MODE_NONE} (AVs; "
             f"{sumo.LC_MODE_STRATEGIC}, strategic only, where lanes end); SUMO phases {sumo_wall:.1f} s, "
             f"microsim {sum(i['wall_s'] for i in ms_info.values()):.1f} s",
             f"microsim rows: the preset's {models}; the twin is Flow's: hard cap, no approach rule"]
    notes += [f"microsim failed on {p}: {e}" for p, e in ms_errors.items()]
    return notes


def _case_record(case):
    cfg = case_config(case, 0)
    return {"preset": case.preset, "cell": case.name, "inflow": case.q, "end_speed": case.u,
            "warmup_s": case.warmup, "horizon_s": case.horizon, "dt_s": cfg.sim.dt, "road_length_m": cfg.road.length,
            "inflow_lanes": cfg.road.inflow_lanes, "control_range_m": list(cfg.control_range())}


def main(argv=None):
    ap = _parser()
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    plan = make_plan(args, ap)
    cases = plan.cases()
    base = scenarios.get(plan.presets[0])
    data = {"benchmark": "sumo_twin", "quick": plan.quick, "scenario": plan.presets[0], "presets": list(plan.presets),
            "cells": [[c.q, c.u] for c in cases if c.preset == plan.presets[0]],
            "cases": [_case_record(c) for c in cases],
            "warmup_s": cases[0].warmup, "horizon_s": cases[0].horizon, "dt_s": base.sim.dt, "seed": plan.seeds[0],
            "seeds": list(plan.seeds), "speed_factor": sumo.SPEED_FACTOR_FLOW if plan.speed_factor else None,
            "lane_changes": plan.lane_change, "flags": plan.flags(),
            "units": {"speeds": "m/s", "accel": "m/s^2", "mpg": "mile/gal", "outflow_vph_per_lane": "veh/h/lane",
                      "lane_changes_per_vkm": "lane changes per control-range vehicle-km",
                      "lane_changes_per_km_h": "lane changes anywhere on the road in the window, per km of road "
                                               "per hour", "spread": "max - min over the seeds", "distance_m": "m",
                      "wall_s": "s"}}
    tools = sumo.find_sumo()
    data["versions"] = tools.versions
    if tools.lib_skip:
        return _skip(plan.out, data, f"install SUMO and libsumo with {sumo.INSTALL_HINT} ({tools.lib_skip})")
    data["settings"] = settings(plan, base)
    twin, sumo_runs = run_twin(plan, cases, tools, t_start)
    sumo_wall = sum(sum(r["phases_s"].values()) for r in sumo_runs)
    ms_rows, ms_info, ms_errors = {}, {}, {}
    if plan.microsim:
        log(f"[{time.perf_counter() - t_start:7.1f} s] SUMO twin done: {sumo_wall:.1f} s; running microsim "
            f"({len(cases)} cells x {len(plan.seeds)} seeds x {len(METHODS)} methods, 1 thread) ...")
        ms_rows, ms_info, ms_errors = run_microsim(cases, plan.seeds, plan.lane_change)
        for p, i in ms_info.items():
            log(f"[{time.perf_counter() - t_start:7.1f} s] microsim {p} done: {i['wall_s']:.1f} s "
                f"(warm-up loop {i['warmup_wall_s']:.1f} s, window {i['eval_wall_s']:.1f} s, "
                f"compile {i['compile_s']:.1f} s, {i['warmups_cached']} warm-ups cached)")
    rows = table_rows(plan, cases, twin, ms_rows)
    summary = network_summary(rows)
    data.update({"rows": rows, "networks": summary, "sumo_runs": sumo_runs, "sumo_wall_s": sumo_wall,
                 "microsim": ms_info, "microsim_errors": ms_errors,
                 "microsim_model": {p: microsim_model(p) for p in plan.presets}, "machine": machine_info([1])})
    tables = [comparison_table(rows, cases, plan.lane_change),
              checks_table([r for r in rows if r["simulator"] in (TWIN, TWIN_SF)], -base.vehicle.accel_min),
              networks_table(summary), lane_use_table(rows, plan.seeds[0])]
    finish(plan.out, "sumo_twin", data, tables, t_start,
           notes=_notes(plan, tools, sumo_wall, ms_info, ms_errors))
    return data


if __name__ == "__main__":
    main()
