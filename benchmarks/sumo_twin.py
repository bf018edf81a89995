"""A Flow-style SUMO twin of the study: SUMO moves the vehicles and changes their lanes (LC2013),
Python computes every vehicle's acceleration, as the paper's system (SUMO driven by Flow) did.

    python -m benchmarks.sumo_twin [--out DIR] [--cells 2100:5,2100:6,2100:7] [--warmup S]
                                   [--horizon S] [--seed N] [--quick] [--no-lane-change]

What it is for: microsim rebuilt the paper's system with its own lane changes (MOBIL-like) and
its own numerics. The twin keeps SUMO for everything but the longitudinal control, so the
differences between its rows and microsim's on the same cells are SUMO's (lane changes by
LC2013, insertion by SUMO's checks, SUMO's leader search) rather than the driving models'.
With --no-lane-change both sides drive without lane changes, which separates LC2013 versus
MOBIL from the rest.

The road is the `i210` preset's, built for SUMO by `benchmarks.vs_sumo.sumo_scenario` (edge
`main` [0, road.slow_start) at road.speed_limit, edge `slow` to road.length at road.end_speed,
one deterministic <flow> per lane, departSpeed = inflow.depart_speed, departPos 0, SUMO's
insertion checks, --max-depart-delay 60 s) and run with `sumo_options` (dt 0.4 s, ballistic,
no jam teleports) plus a full-precision, RNG-keeping saveState. One libsumo session per cell:

1. warm-up: inflow.rate per lane, humans only, sim.warmup seconds; `simulation.saveState`.
2. for each method, `simulation.loadState` of that state (so both start from the same
   vehicles), then sim.horizon seconds of evaluation window:
   - baseline: every vehicle human;
   - expert: at the start of the window, in each lane, every (1/av.penetration)-th vehicle
     upstream of the slow segment, counted front to back from a uniform random offset, becomes
     an AV; the inflow then carries the same share, with the same per-lane credit (as
     microsim's boundaries.place_avs / inflow).
   loadState drops TraCI's subscriptions and modes, so every vehicle is subscribed and given
   its modes again.

Every step of dt, every vehicle on the road, from SUMO's subscriptions (speed, lane position,
road, lane index, and `subscribeLeader(id, 2000 m)`; the bumper-to-bumper gap is SUMO's leader
distance plus the vType's minGap, which getLeader subtracts):

- Humans: raw IDM (controllers.idm, IDMParams of the config: v0 30 everywhere, T 1, a 1.3,
  b 2, delta 4, s0 2; free road without a leader), plus noise sqrt(dt)*N(0, idm.noise) from a
  seeded numpy Generator.
- AVs inside the control range [road.entry_length, road.slow_start), expert run only: the
  Follower Stopper, `controllers.follower_stopper.command_speed(h, v, v_l, U, c)` with
  U = road.end_speed and c = 0.001 (v_l = v, h = 100 m without a leader), its command kept
  within the edge's limit, and the lower-level control a = clip((v_cmd - v)/dt, -1, 1); no
  noise. Outside the control range AVs drive as humans. AVs never change lanes.
- Then Flow's failsafes, in Flow's order:
  1. obey_speed_limit: if v + a*dt exceeds the limit of the vehicle's current edge,
     a = (limit - v)/dt (no anticipation of the slow edge: a vehicle crossing onto it above
     the limit is capped at once, within the bounds of step 3);
  2. safe_velocity: v + a*dt is capped at v_safe, the largest speed at the end of the step
     from which the vehicle can still stop behind the point where its leader stops if both
     brake at bS = -vehicle.accel_min = 4.5 m/s^2 from now:
         (v + v')*dt/2 + [v'^2/(2 bS) + v'*dt/2] <= h + v_l^2/(2 bS)
         v_safe = -bS dt + sqrt((bS dt)^2 + v_l^2 + 2 bS h - bS dt v)      (0 if not real)
     with h the bumper-to-bumper gap and v_l the leader's speed at the start of the step, which
     is what the controller knows. The first term is the step's travel; the bracket bounds the
     distance of a stop from v' in steps of dt at bS, SUMO's ballistic way, whose last, partial
     step still moves v*dt/2 (the continuous v'^2/(2 bS) alone falls short below bS*dt =
     1.8 m/s, and let stopped queues touch); the leader's own stop in steps is never shorter
     than v_l^2/(2 bS). With that, a follower that meets the condition at one step meets it at
     the next by braking at bS, whatever its leader does within the bounds, so the only
     collisions left come from SUMO's insertions and lane changes into short gaps. bS is the
     clip of step 3, not microsim's emergency deceleration of 9 m/s^2: the clip comes last, so
     a v_safe that assumed 9 m/s^2 asks for stops the clip then refuses (the --quick run
     collided twice in 60 s with it). Flow's own v_safe was 2h/dt + v_l - v, looser. No cap
     without a leader;
  3. clip a to [vehicle.accel_min, vehicle.accel_max] = [-4.5, 2.6] (Flow's feasible_accel).
- Applied with `vehicle.slowDown(id, max(0, v + a*dt), 1e-3 s)`: the speed is reached within
  the step, and SUMO's ballistic update moves the vehicle by (v + v')*dt/2.

Speed mode 32 ("all checks off" in SUMO's TraCI documentation: bits 0-4 clear, so no safe
speed, no acceleration or deceleration bound, no right-of-way or red-light braking; bit 5 set,
intersection right of way disregarded; there are no intersections here): SUMO imposes nothing
of its own, not even the lane speed limit or the vType's maxSpeed (measured: a command of
40 m/s on a 30 m/s road with maxSpeed 30 is applied as given), so every limit in force is one
of the failsafes above. Speed mode 0 behaved the same in that test; 32 is the mode SUMO
documents as "all checks off". `sumo_overrides` in the output counts vehicle-steps whose speed
read back differs from the commanded one by more than 1e-6 m/s (0 means SUMO applied every
command). Lane-change mode 1621 (SUMO's default: strategic, cooperative, speed-gain and
keep-right changes, respecting others' gaps) for humans, 0 for AVs (and for everyone with
--no-lane-change). SUMO's lane-change model sees its own IDM vType (v0 = min(maxSpeed,
limit)) when it predicts speeds; that was so in Flow too.

Metrics, over the evaluation window, from each step's state before its move (as microsim's
accumulators): outflow [veh/h/lane] = vehicles arriving at the downstream end; mean and std of
speed over vehicle-steps in the control range; approach speed = mean speed over vehicle-steps
in the 200 m before the slow segment; |accel| (paper) = per step, the mean over the control
range of |raw command| (raw IDM for humans, the Follower Stopper after its +-1 clip for AVs;
before noise and failsafes), averaged over the steps; |accel| (ours) = mean over vehicle-steps
of |noise-free command after the failsafes|; mpg (network) = control-range miles / gallons,
fuel from microsim.energy.fuel_rate("rav4_2019_v2", v, a) with a the noise-free command after
the failsafes, 1.268 gal/h per g/s (energy setup "rav4"), distance = SUMO's own position
change; mpg (segments) = the authors' per-vehicle 50 m segments (docs/model.md section 7: each
vehicle's gallons accumulate, every 50 m it records 50 / (1609.344 (1e-6 + gallons)) and
starts again; values at or above 100 and those before the window's second half dropped;
open segments of vehicles leaving the control range dropped); lane changes = changes of
lane index anywhere on the road (as microsim counts them), per control-range vehicle-km;
vehicles on the road and waiting to enter at the end (SUMO's backlog, which
--max-depart-delay bounds: it drops vehicles that waited 60 s, so its "waiting" is not
microsim's never-dropped queue; the insertion attempts, and so the dynamics, are the same
as with an unbounded backlog). Checks: SUMO's collisions (getCollidingVehiclesNumber), the
overrides above, and slow-limit violations (a vehicle on the slow edge at two readings whose
speed exceeds max(end speed, v_before - 4.5 dt)).

microsim side: for the same cells and methods, `simulate` on `scenarios.get("i210",
{"inflow.rate": q, "road.end_speed": u, "sim.horizon": H, "sim.warmup": W, "sim.seed": seed,
"av.controller": "idm" | "expert"})` (the preset's longitudinal model: limit_model "cap", and no
approach rule, as Flow), and once more with `road.approach` switched to the other setting, all
in one batch on one thread; a metric the installed microsim does not report prints "n/a".

Writes DIR/sumo_twin.json and DIR/sumo_twin.txt (default DIR: out/bench). Without libsumo or
netconvert it prints one line saying what to install, writes a JSON with the `skipped`
reason, and exits 0.
"""
import argparse
import contextlib
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, fmt_value, log
from benchmarks.vs_sumo import (LEADER_RANGE, MAX_DEPART_DELAY, find_sumo, start_libsumo, sumo_options,
                                sumo_scenario)
from controllers.follower_stopper import NO_LEADER_GAP, command_speed
from controllers.idm import idm_accel, idm_free_accel
from microsim.jit_cache import kernel
from microsim import energy, scenarios
from microsim.overrides import known_keys
from microsim.io import write_json, write_text
from microsim.simulate import simulate
from microsim.output.table import render

PRESET = "i210"
DEFAULT_CELLS = ((2100.0, 5.0), (2100.0, 6.0), (2100.0, 7.0))  # (inflow [veh/h/lane], end speed [m/s])
DEFAULT_HORIZON = 1200.0   # [s] the authors' evaluation window (3000 steps)
QUICK = dict(warmup=120.0, horizon=60.0, cells=((1000.0, 5.0),))  # smoke test: seconds of wall time
METHODS = (("baseline", "idm"), ("expert", "expert"))  # (name, microsim av.controller)
INSTALL_HINT = "pip install -e '.[bench]'"

SPEED_MODE = 32            # [-] SUMO speed mode "all checks off": SUMO applies the commanded speed as given
LC_MODE_HUMAN = 1621       # [-] SUMO's default lane-change mode (LC2013 strategic/cooperative/speed gain/keep right)
LC_MODE_NONE = 0           # [-] no lane changes (AVs; everyone with --no-lane-change)
SLOW_DOWN_S = 1e-3         # [s] slowDown duration: shorter than a step, so the speed is reached within it
FS_GAP_RECOVERY = 0.001    # [1/(m s)] the expert's gap-recovery gain c
FS_A_MAX = 1.0             # [m/s^2] bound of the Follower Stopper's lower-level control
APPROACH_ZONE = 200.0      # [m] stretch before the slow segment whose mean speed is `approach_speed`
FUEL_MODEL = "rav4_2019_v2"  # fuel fit of every vehicle (energy setup "rav4")
ENERGY_SETUP = "rav4"      # gallons per g/s of fuel: energy.GASOLINE_GAL_PER_H_PER_G_S
SEGMENT_M = 50.0           # [m] the authors' fuel-economy segment
SEGMENT_MPG_MAX = 100.0    # [mile/gal] segment values at or above this are discarded (the authors' filter)
SEGMENT_EPS_GAL = 1e-6     # [gal] added to a segment's fuel before dividing (the authors' code)
AV_CREDIT_EPS = 1e-9       # [-] so that n vehicles at share 1/n give exactly one AV despite rounding
SPEED_TOL = 1e-6           # [m/s] a speed read back further than this from the command was changed by SUMO
STATE_PRECISION = 12       # [digits] of positions and speeds in the saved state (SUMO's default is 2)
SLOW_EDGE = "slow"         # the slow segment's edge id in vs_sumo.sumo_scenario
VTYPE = "human"            # the vType of every vehicle in vs_sumo.sumo_scenario

# SUMO's variable ids of a vehicle subscription
_SPEED, _POS, _ROAD, _LANE, _LEADER = 0x40, 0x56, 0x50, 0x52, 0x68

# microsim metrics shown, in table order (lane_changes_per_vkm is derived from two of them)
MICROSIM_KEYS = ("outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed", "accel_abs_mean_paper",
                 "accel_abs_mean", "mpg", "mpg_segments", "lane_changes", "distance_m", "vehicles_final",
                 "vehicles_waiting")


# ---- driving: the controllers and Flow's failsafes, vectorised over the vehicles of a step ----

@dataclass(frozen=True)
class Driving:
    """The per-step control of the twin, from the scenario config."""
    dt: float            # time step [s]
    v0: float            # IDM desired speed, the same on every edge [m/s]
    T: float             # IDM time headway [s]
    a: float             # IDM maximum acceleration [m/s^2]
    b: float             # IDM comfortable deceleration [m/s^2]
    delta: float         # IDM exponent [-]
    s0: float            # IDM jam distance [m]
    noise: float         # sigma of the human acceleration noise, added as sqrt(dt)*N(0, sigma) [m/s^2 s^-1/2]
    a_min: float         # lower bound of the applied acceleration [m/s^2]
    a_max: float         # upper bound of the applied acceleration [m/s^2]
    b_safe: float        # deceleration the safe velocity assumes for leader and follower [m/s^2]
    u: float             # the expert's desired speed U = road.end_speed [m/s]
    ctrl_start: float    # control range start [m]
    ctrl_end: float      # control range end = slow segment start [m]
    penetration: float   # AV share [-]

    @classmethod
    def of(cls, cfg):
        i, veh, r = cfg.idm, cfg.vehicle, cfg.road
        x0, x1 = cfg.control_range()
        return cls(dt=cfg.sim.dt, v0=i.v0, T=i.T, a=i.a, b=i.b, delta=i.delta, s0=i.s0, noise=i.noise,
                   a_min=veh.accel_min, a_max=veh.accel_max, b_safe=-veh.accel_min, u=r.end_speed,
                   ctrl_start=x0, ctrl_end=x1, penetration=cfg.av.penetration)


@kernel
def idm_batch(v, has_leader, v_lead, gap, v0, T, a, b, delta, s0, out):
    """Raw IDM acceleration of every vehicle, free road where it has no leader [m/s^2]."""
    for j in range(v.size):
        if has_leader[j]:
            out[j] = idm_accel(v[j], v_lead[j], gap[j], v0, T, a, b, delta, s0)
        else:
            out[j] = idm_free_accel(v[j], v0, a, delta)


def safe_speed(v, has_leader, gap, v_lead, dt, b_safe):
    """The safe_velocity failsafe's v_safe (module docstring): the largest end-of-step speed from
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


def expert_commands(fleet, fs, drv):
    """The Follower Stopper's raw command (after its lower-level +-1 clip) for the vehicles in mask fs [m/s^2]."""
    out = np.empty(int(fs.sum()))
    for k, j in enumerate(np.flatnonzero(fs)):
        v = fleet.v[j]
        h, v_l = (fleet.gap[j], fleet.v_lead[j]) if fleet.has_leader[j] else (NO_LEADER_GAP, v)
        v_cmd = min(command_speed(h, v, v_l, drv.u, FS_GAP_RECOVERY), fleet.limit[j])  # keep within the limit
        out[k] = min(max((v_cmd - v) / drv.dt, -FS_A_MAX), FS_A_MAX)
    return out


class Fleet(NamedTuple):
    """The vehicles on the road at one reading, in SUMO's subscription order."""
    ids: list               # vehicle ids
    index: dict             # id -> row
    v: np.ndarray           # speed [m/s]
    x: np.ndarray           # front bumper position from the road's start [m]
    lane: np.ndarray        # lane index [-]
    limit: np.ndarray       # speed limit of the vehicle's edge [m/s]
    on_slow: np.ndarray     # on the slow edge [-]
    has_leader: np.ndarray  # a leader within LEADER_RANGE [-]
    gap: np.ndarray         # bumper-to-bumper gap to the leader, 0 without one [m]
    v_lead: np.ndarray      # leader's speed, 0 without one [m/s]


def read_fleet(ls, offsets, limits, min_gap):
    """The state of every vehicle on the road, from one getAllSubscriptionResults call.

    The vehicles are SUMO's getIDList: libsumo keeps the last results of vehicles that are gone
    (arrived, or of the run before a loadState or the session before a start) among the fresh ones."""
    res = ls.vehicle.getAllSubscriptionResults()
    try:
        on = [(vid, res[vid]) for vid in ls.vehicle.getIDList()]
    except KeyError as e:
        raise RuntimeError(f"vehicle {e} is on the road but not subscribed; every vehicle is subscribed "
                           "on departure and after loadState") from None
    off = [vid for vid, o in on if o[_ROAD] not in offsets]
    if off:   # teleporting (SUMO's collision action) or on an internal edge, which this network has not
        raise RuntimeError(f"vehicles {off[:5]} are off the road's edges {sorted(offsets)} "
                           f"(roads {sorted({o[_ROAD] for _, o in on if o[_ROAD] not in offsets})})")
    ids = [vid for vid, _ in on]
    obs = [o for _, o in on]
    n = len(ids)
    roads = [o[_ROAD] for o in obs]
    v = np.fromiter((o[_SPEED] for o in obs), np.float64, n)
    x = np.fromiter((o[_POS] for o in obs), np.float64, n) + np.fromiter((offsets[r] for r in roads), np.float64, n)
    limit = np.fromiter((limits[r] for r in roads), np.float64, n)
    on_slow = np.fromiter((r == SLOW_EDGE for r in roads), bool, n)
    lane = np.fromiter((o[_LANE] for o in obs), np.int64, n)
    index = {vid: j for j, vid in enumerate(ids)}
    leaders = [o[_LEADER] for o in obs]   # (id, gap - minGap), ("", -1) without a leader
    try:
        li = np.fromiter((index[l[0]] if l and l[0] else -1 for l in leaders), np.int64, n)
    except KeyError as e:
        raise RuntimeError(f"SUMO reports leader {e} that is not subscribed; every vehicle is subscribed "
                           "on departure and after loadState") from None
    has = li >= 0
    gap = np.where(has, np.fromiter((l[1] if l and l[0] else 0.0 for l in leaders), np.float64, n) + min_gap, 0.0)
    v_lead = np.where(has, v[np.maximum(li, 0)] if n else v, 0.0)
    return Fleet(ids, index, v, x, lane, limit, on_slow, has, gap, v_lead)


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


@dataclass
class Window:
    """Online sums over the evaluation window (module docstring for the definitions)."""
    drv: Driving
    slow_limit: float                 # end speed [m/s]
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
            fuel[ctrl] = energy.fuel_rate(FUEL_MODEL, v, a_clean[ctrl]) * d.dt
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
                    m = SEGMENT_M / (energy.METERS_PER_MILE * (SEGMENT_EPS_GAL + energy.gallons(seg[1], ENERGY_SETUP)))
                    if m < SEGMENT_MPG_MAX:
                        self.seg_sum += m
                        self.seg_n += 1
                seg[0], seg[1] = 0.0, 0.0
            if fleet.x[j] >= x1:   # left the control range: its open segment is dropped
                del self.segments[vid]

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
            "mpg": energy.mpg(self.dist_m, self.fuel_g, ENERGY_SETUP),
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

@contextlib.contextmanager
def _sumo_stdout(log_path):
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


class Session:
    """One libsumo run of one cell: warm-up, saved state, then one window per method."""

    def __init__(self, ls, cfg, scen, lane_change):
        ids = (ls.VAR_SPEED, ls.VAR_LANEPOSITION, ls.VAR_ROAD_ID, ls.VAR_LANE_INDEX, ls.VAR_LEADER)
        if ids != (_SPEED, _POS, _ROAD, _LANE, _LEADER):
            raise RuntimeError(f"this libsumo numbers its vehicle variables {ids}, not as TraCI does")
        self.ls, self.cfg = ls, cfg
        self.drv = Driving.of(cfg)
        self.min_gap = ls.vehicletype.getMinGap(VTYPE)   # SUMO's leader distance leaves it out [m]
        self.offsets = dict(scen["offsets"])
        self.limits = {"main": cfg.road.speed_limit, SLOW_EDGE: cfg.road.end_speed}
        self.lc_human = LC_MODE_HUMAN if lane_change else LC_MODE_NONE
        self.avs = set()
        self.credit = None          # per-lane AV credit of the inflow, None = no AVs
        self.fs_on = False
        self.collisions_total = 0

    # vehicles and their modes

    def attach(self, vid):
        """Subscribe a vehicle and hand its speed to Python; lane changes by LC2013 for humans."""
        ls = self.ls
        ls.vehicle.subscribe(vid, (_SPEED, _POS, _ROAD, _LANE))
        ls.vehicle.subscribeLeader(vid, LEADER_RANGE)
        ls.vehicle.setSpeedMode(vid, SPEED_MODE)
        ls.vehicle.setLaneChangeMode(vid, self.lc_human)

    def make_av(self, vid):
        self.avs.add(vid)
        self.ls.vehicle.setLaneChangeMode(vid, LC_MODE_NONE)

    def departed(self, vid):
        self.attach(vid)
        if self.credit is not None:
            lane = self.ls.vehicle.getLaneIndex(vid)
            self.credit[lane] += self.drv.penetration
            if self.credit[lane] >= 1.0 - AV_CREDIT_EPS:
                self.credit[lane] -= 1.0
                self.make_av(vid)

    def reattach(self):
        """After loadState: TraCI's subscriptions and modes are gone; give them back to every vehicle."""
        ls = self.ls
        ls.simulation.subscribe((ls.VAR_DEPARTED_VEHICLES_IDS, ls.VAR_ARRIVED_VEHICLES_IDS))
        for vid in ls.vehicle.getIDList():
            self.attach(vid)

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
                credit += self.drv.penetration
                if credit >= 1.0 - AV_CREDIT_EPS:
                    credit -= 1.0
                    self.make_av(fleet.ids[j])
            self.credit[l] = credit
        self.fs_on = True
        return len(self.avs)

    def read(self):
        return read_fleet(self.ls, self.offsets, self.limits, self.min_gap)

    # stepping

    def command(self, fleet, rng):
        """(raw command, noise-free command after failsafes, applied next speed, AV mask, safe-velocity mask)."""
        d = self.drv
        n = len(fleet.ids)
        raw = np.empty(n)
        idm_batch(fleet.v, fleet.has_leader, fleet.v_lead, fleet.gap, d.v0, d.T, d.a, d.b, d.delta, d.s0, raw)
        is_av = np.fromiter((vid in self.avs for vid in fleet.ids), bool, n) if self.avs else np.zeros(n, bool)
        fs = is_av & (fleet.x >= d.ctrl_start) & (fleet.x < d.ctrl_end) if self.fs_on else np.zeros(n, bool)
        if fs.any():
            raw[fs] = expert_commands(fleet, fs, d)
        noise = rng.normal(0.0, d.noise, n) * math.sqrt(d.dt) if d.noise > 0 else np.zeros(n)
        noise[fs] = 0.0
        v_safe = safe_speed(fleet.v, fleet.has_leader, fleet.gap, fleet.v_lead, d.dt, d.b_safe)
        a_applied, capped = failsafes(raw + noise, fleet.v, fleet.limit, v_safe, d)
        a_clean, _ = failsafes(raw, fleet.v, fleet.limit, v_safe, d)
        v_next = np.maximum(fleet.v + a_applied * d.dt, 0.0)
        return raw, a_clean, v_next, is_av, capped

    def run(self, n_steps, rng, window=None, first_step=0, desc=""):
        """n_steps steps of Flow-style control; with a window, its sums over every step."""
        ls, slow_down = self.ls, self.ls.vehicle.slowDown
        half = first_step + n_steps // 2
        prev = None
        bar = _bar(n_steps, desc)
        for k in range(n_steps):
            fleet = self.read()
            if prev is not None:
                window.after(fleet, prev)
            raw, a_clean, v_next, is_av, capped = self.command(fleet, rng)
            for vid, s in zip(fleet.ids, v_next.tolist()):
                slow_down(vid, s, SLOW_DOWN_S)
            if window is not None:
                prev = window.before(fleet, raw, a_clean, v_next, is_av, capped, first_step + k >= half)
            ls.simulationStep()
            sim = ls.simulation.getSubscriptionResults()
            for vid in sim[ls.VAR_DEPARTED_VEHICLES_IDS]:
                self.departed(vid)
            hits = ls.simulation.getCollidingVehiclesNumber()
            self.collisions_total += hits
            if window is not None:
                window.exits += len(sim[ls.VAR_ARRIVED_VEHICLES_IDS])
                window.collisions += hits
            if bar is not None and (k + 1) % 250 == 0:
                bar.update(250)
        if bar is not None:
            bar.close()
        if window is not None and prev is not None:
            window.after(self.read(), prev)
        return window

    def on_road(self):
        return self.ls.vehicle.getIDCount(), len(self.ls.simulation.getPendingVehicles())


def _bar(total, desc):
    """A tqdm bar over steps on a terminal, none otherwise (the phase lines say the same)."""
    if not desc or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)


def twin_config(q, u, warmup, horizon, seed):
    return scenarios.get(PRESET, {"inflow.rate": float(q), "road.end_speed": float(u), "sim.warmup": float(warmup),
                                  "sim.horizon": float(horizon), "sim.seed": int(seed)})


def run_cell(tools, cfg, seed, folder, lane_change, log, t_start):
    """Warm-up once, then baseline and expert from the saved state; one row dict per method."""
    ls = tools.libsumo
    folder = Path(folder)
    scen = sumo_scenario(cfg, folder, tools)
    state = folder / "warmup_state.xml"
    sumo_log = folder / "sumo.log"
    opts = [tools.sumo or "sumo"] + sumo_options(cfg, scen, folder / "statistics.xml", seed) + [
        "--save-state.precision", str(STATE_PRECISION), "--save-state.rng", "true"]
    name = f"q{cfg.inflow.rate:g} u{cfg.road.end_speed:g}"
    w, H = cfg.sim.warmup_steps, cfg.sim.horizon_steps
    with _sumo_stdout(sumo_log):
        start_libsumo(tools, opts)
    rows, phases = {}, {}
    try:
        s = Session(ls, cfg, scen, lane_change)
        ls.simulation.subscribe((ls.VAR_DEPARTED_VEHICLES_IDS, ls.VAR_ARRIVED_VEHICLES_IDS))
        t0 = time.perf_counter()
        s.run(w, np.random.default_rng([seed, 0]), desc=f"{name} warm-up")
        phases["warmup_s"] = time.perf_counter() - t0
        on_road, waiting = s.on_road()
        warm_collisions = s.collisions_total
        ls.simulation.saveState(str(state))
        log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: warm-up {cfg.sim.warmup:g} s ({w} steps) in "
            f"{phases['warmup_s']:.1f} s; {on_road} on the road, {waiting} waiting")
        for method, _ in METHODS:
            t0 = time.perf_counter()
            with _sumo_stdout(sumo_log):
                ls.simulation.loadState(str(state))
            s.avs, s.credit, s.fs_on = set(), None, False
            s.reattach()
            n_av = s.place_avs(np.random.default_rng([seed, 1])) if method == "expert" else 0
            win = s.run(H, np.random.default_rng([seed, 2]), Window(s.drv, cfg.road.end_speed), first_step=w,
                        desc=f"{name} {method}")
            wall = time.perf_counter() - t0
            phases[f"{method}_s"] = wall
            row = win.summary(cfg)
            row["vehicles_final"], row["vehicles_waiting"] = s.on_road()
            row.update({"avs_placed": n_av, "avs_total": len(s.avs), "wall_s": wall,
                        "vehicles_end_of_warmup": on_road, "waiting_end_of_warmup": waiting,
                        "collisions_warmup": warm_collisions})
            rows[method] = row
            log(f"[{time.perf_counter() - t_start:7.1f} s] {name}: {method} {cfg.sim.horizon:g} s ({H} steps) in "
                f"{wall:.1f} s; outflow {row['outflow_vph_per_lane']:.0f} veh/h/lane, mean v {row['mean_speed']:.2f} m/s"
                + (f", {n_av} AVs placed, {len(s.avs)} in all" if method == "expert" else ""))
    finally:
        with _sumo_stdout(sumo_log):
            ls.close()
    return rows, phases, scen


# ---- microsim ------------------------------------------------------------------------------

def microsim_variants(lane_change):
    """(label, extra overrides) of the microsim runs: the preset's model, and, where the installed
    config has `road.approach`, the same with the approach rule switched to the other setting."""
    base = {} if lane_change else {"lane_change.enabled": False}
    out = [("microsim", base)]
    if "road.approach" in known_keys():
        flip = not scenarios.get(PRESET).road.approach
        out.append((f"microsim, approach {'on' if flip else 'off'}", {**base, "road.approach": flip}))
    return out


def microsim_model():
    """The preset's longitudinal settings that the twin's semantics depend on ("n/a" where the config lacks them)."""
    r = scenarios.get(PRESET).road
    return {k: getattr(r, k, "n/a") for k in ("limit_model", "approach")}


def run_microsim(cells, warmup, horizon, seed, lane_change):
    """Every (variant, cell, method) in one batch on one thread; rows keyed by (cell, method, label)."""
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
    rows, missing = {}, set()
    for (cell, method, label, ov), m in zip(jobs, res.metrics):
        row = {k: m.get(k) for k in MICROSIM_KEYS}
        missing |= {k for k in MICROSIM_KEYS if k not in m}
        lc, dist = m.get("lane_changes"), m.get("distance_m")
        row["lane_changes_per_vkm"] = lc / (dist / 1000.0) if lc is not None and dist else None
        for k in ("collisions", "safety_interventions", "safety_hard_stops", "av_share", "vehicle_steps_control_range"):
            row[k] = m.get(k)
        row["overrides"] = ov
        rows[(cell, method, label)] = row
    info = {"wall_s": wall, "warmup_wall_s": res.warmup_wall_s, "eval_wall_s": res.wall_s,
            "compile_s": res.compile_s, "warmups_cached": res.warmups_cached, "batch": len(configs), "threads": 1}
    return rows, info, sorted(missing)


# ---- tables --------------------------------------------------------------------------------

def _f(v, digits=2):
    """A table cell; n/a for a metric not reported."""
    return fmt_value(v, digits, missing="n/a")


COLUMNS = (("outflow vph/lane", "outflow_vph_per_lane", 0), ("mean v", "mean_speed", 2), ("std v", "speed_std", 2),
           ("approach v", "approach_speed", 2), ("|a| paper", "accel_abs_mean_paper", 3),
           ("|a| ours", "accel_abs_mean", 3), ("mpg", "mpg", 2), ("mpg seg", "mpg_segments", 2),
           ("LC/veh-km", "lane_changes_per_vkm", 3), ("on road", "vehicles_final", 0),
           ("waiting", "vehicles_waiting", 0))


def comparison_table(rows, cfg_example, lane_change):
    body = [[r["cell"], r["method"], r["simulator"]] + [_f(r.get(k), d) for _, k, d in COLUMNS] for r in rows]
    return render(["cell", "method", "simulator"] + [c[0] for c in COLUMNS], body,
                  title=(f"SUMO twin (LC2013, Flow-style control in Python) vs microsim: control range "
                         f"[{cfg_example.road.entry_length:g}, {cfg_example.road.slow_start:g}) m over the "
                         f"{cfg_example.sim.horizon:g} s after a {cfg_example.sim.warmup:g} s warm-up"
                         f"{'' if lane_change else ', lane changes off on both sides'} "
                         "(speeds m/s, |a| m/s^2, mpg mile/gal; waiting: SUMO's backlog after --max-depart-delay "
                         "drops, microsim's never-dropped queue)"))


def checks_table(twin_rows):
    body = [[r["cell"], r["method"], _f(r["avs_total"]), _f(r["av_share"], 3), _f(r["collisions_warmup"]),
             _f(r["collisions"]), _f(r["sumo_overrides"]), _f(r["slow_limit_violations"]),
             _f(r["safe_velocity_caps"]), _f(r["lane_changes"]), _f(r["wall_s"], 1)] for r in twin_rows]
    return render(["cell", "method", "AVs", "AV share", "collis. warm-up", "collis. window", "SUMO overrides",
                   "slow-limit viol.", "safe-v caps", "lane chg", "wall s"], body,
                  title=("SUMO twin checks (window unless noted; overrides: speeds SUMO did not apply as "
                         "commanded; slow-limit viol.: on the slow edge above max(end speed, v - 4.5 dt); "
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
    ap.add_argument("--keep", action="store_true", help="keep the SUMO files (network, state, log) in DIR/sumo_twin_files")
    return ap


def main(argv=None):
    args = _parser().parse_args(argv)
    t_start = time.perf_counter()
    base = scenarios.get(PRESET)
    cells = args.cells or (QUICK["cells"] if args.quick else DEFAULT_CELLS)
    warmup = args.warmup if args.warmup is not None else (QUICK["warmup"] if args.quick else base.sim.warmup)
    horizon = args.horizon if args.horizon is not None else (QUICK["horizon"] if args.quick else DEFAULT_HORIZON)
    lane_change = not args.no_lane_change
    out = Path(args.out)
    data = {"benchmark": "sumo_twin", "quick": args.quick, "scenario": PRESET, "cells": [list(c) for c in cells],
            "warmup_s": warmup, "horizon_s": horizon, "dt_s": base.sim.dt, "seed": args.seed,
            "lane_changes": lane_change,
            "units": {"speeds": "m/s", "accel": "m/s^2", "mpg": "mile/gal", "outflow_vph_per_lane": "veh/h/lane",
                      "lane_changes_per_vkm": "lane changes per control-range vehicle-km", "distance_m": "m",
                      "wall_s": "s"}}
    tools = find_sumo()
    data["versions"] = tools.versions
    if tools.lib_skip:
        reason = f"install SUMO and libsumo with {INSTALL_HINT} ({tools.lib_skip})"
        log(f"SKIPPED sumo_twin: {reason}")
        data["skipped"] = reason
        write_json(out / "sumo_twin.json", data)
        write_text(out / "sumo_twin.txt", f"SKIPPED sumo_twin: {reason}\n")
        return data
    data["settings"] = {"speed_mode": SPEED_MODE, "lane_change_mode_human": LC_MODE_HUMAN if lane_change else LC_MODE_NONE,
                        "lane_change_mode_av": LC_MODE_NONE, "slow_down_s": SLOW_DOWN_S,
                        "leader_range_m": LEADER_RANGE, "max_depart_delay_s": MAX_DEPART_DELAY,
                        "fs_gap_recovery": FS_GAP_RECOVERY, "fs_amax": FS_A_MAX, "fuel_model": FUEL_MODEL,
                        "energy_setup": ENERGY_SETUP, "approach_zone_m": APPROACH_ZONE,
                        "state_precision": STATE_PRECISION, "speed_tolerance_ms": SPEED_TOL,
                        "safe_velocity_decel": -base.vehicle.accel_min,
                        "failsafes": ["obey_speed_limit", "safe_velocity (a stop at -accel_min fits)",
                                      "clip [accel_min, accel_max]"]}
    keep = out / "sumo_twin_files" if args.keep else None
    tmp = Path(tempfile.mkdtemp(prefix="sumo_twin_"))
    twin, sumo_runs = {}, []
    try:
        for q, u in cells:
            cfg = twin_config(q, u, warmup, horizon, args.seed)
            folder = (keep or tmp) / f"q{q:g}_u{u:g}"
            rows, phases, scen = run_cell(tools, cfg, args.seed, folder, lane_change, log, t_start)
            for method, row in rows.items():
                twin[((q, u), method)] = row
            sumo_runs.append({"cell": [q, u], "phases_s": phases, "edges": scen["edges"],
                              "offsets": scen["offsets"], "end_s": scen["end"],
                              "sumo_log_tail": _tail(folder / "sumo.log")})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    sumo_wall = sum(sum(r["phases_s"].values()) for r in sumo_runs)
    log(f"[{time.perf_counter() - t_start:7.1f} s] SUMO twin done: {sumo_wall:.1f} s; running microsim "
        f"({len(cells)} cells x {len(METHODS)} methods x {len(microsim_variants(lane_change))} variants, 1 thread) ...")
    ms_rows, ms_info, missing = run_microsim(cells, warmup, horizon, args.seed, lane_change)
    log(f"[{time.perf_counter() - t_start:7.1f} s] microsim done: {ms_info['wall_s']:.1f} s "
        f"(warm-up loop {ms_info['warmup_wall_s']:.1f} s, window {ms_info['eval_wall_s']:.1f} s, "
        f"compile {ms_info['compile_s']:.1f} s, {ms_info['warmups_cached']} warm-ups cached)")
    if missing:
        log(f"NOTE: the installed microsim does not report {', '.join(missing)} (shown as n/a)")

    rows = []
    labels = [label for label, _ in microsim_variants(lane_change)]
    for q, u in cells:
        for method, _ in METHODS:
            cell = f"q{q:g} u{u:g}"
            rows.append({"cell": cell, "inflow": q, "end_speed": u, "method": method, "simulator": "SUMO twin",
                         **twin[((q, u), method)]})
            for label in labels:
                rows.append({"cell": cell, "inflow": q, "end_speed": u, "method": method, "simulator": label,
                             **ms_rows[((q, u), method, label)]})
    data.update({"rows": rows, "sumo_runs": sumo_runs, "sumo_wall_s": sumo_wall, "microsim": ms_info,
                 "microsim_model": microsim_model(), "microsim_missing_keys": missing})
    data["machine"] = machine_info([1])
    example = twin_config(cells[0][0], cells[0][1], warmup, horizon, args.seed)
    twin_rows = [r for r in rows if r["simulator"] == "SUMO twin"]
    tables = [comparison_table(rows, example, lane_change), checks_table(twin_rows)]
    model = microsim_model()
    notes = [f"{tools.versions.get('libsumo_api', ['', 'SUMO ?'])[1]} via libsumo, speed mode {SPEED_MODE}, "
             f"lane-change mode {LC_MODE_HUMAN if lane_change else LC_MODE_NONE} (humans) / {LC_MODE_NONE} (AVs); "
             f"SUMO phases {sumo_wall:.1f} s, microsim {ms_info['wall_s']:.1f} s",
             f"microsim rows: the preset's road.limit_model={model['limit_model']}, "
             f"road.approach={model['approach']}; the twin is Flow's: hard cap, no approach rule"]
    if missing:
        notes.append(f"microsim does not report {', '.join(missing)}: n/a")
    finish(out, "sumo_twin", data, tables, t_start, notes=notes)
    return data


def _tail(path, lines=12):
    try:
        return Path(path).read_text(errors="replace").strip().splitlines()[-lines:]
    except OSError:
        return None


if __name__ == "__main__":
    main()
