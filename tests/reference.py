"""Slow, obviously correct reference for one simulation step of one scenario (the test oracle).

Written from docs/model.md and the documented semantics of `microsim.kernels`, not from the
kernels' data structures: leaders and followers come from sorting the active vehicles of
each lane by position afresh at every phase, the free stack is a Python list, the models
(IDM, posted-limit cap, Follower Stopper, MOBIL, ballistic update with its safety bound, the
fuel polynomials) are spelled out below in plain Python, and the fuel coefficients are copied
from the table of docs/model.md section 7 rather than imported. Only the scalar random draws of
`microsim.rng` are shared, and the reference works out where each comes from on its own:

    1. each noisy vehicle's normal and each human's lane-change look (only if frequency*dt < 1):
       the vehicle's own draw at the step, from the scenario key and its id (not the kernels'
       stored seed), in any order
    2. the scenario stream, in order: at the warm-up step (AV mode only) one uniform per lane,
       lanes ascending (AV offsets); inflow, one exponential per arrival (Poisson headways only),
       lanes ascending

The step is one plain function per phase of docs/architecture.md ("Phases of one step"), each
taking its inputs as arguments, and `reference_step` calls them in the kernel's order:
`place_avs` (0, at the warm-up step), `lane_orders` (1), `accelerations` (2),
`lane_change_proposals` (`lane_change_proposals_geo` on a road of segments) and
`apply_lane_changes` (3), `move` and `paper_metrics` (4), `exits` and `inflow` (`inflow_segments`)
(5, open roads).

Semantics mirrored from the kernels where docs/model.md leaves a choice (each is a decision of
the kernels, documented in their docstrings):

- Ring positions are unwrapped; the lane's front vehicle (largest x) follows its last vehicle
  one lap ahead. Integration runs front to back, each vehicle seeing its leader's state after
  the leader's update, except the front vehicle of a ring lane, whose leader (the last
  vehicle) has not been integrated yet: it sees that leader's state before the step.
- Accelerations are computed once per step from the state before lane changes; a vehicle that
  changes lanes takes the acceleration MOBIL computed for it in the target lane; nobody else
  is recomputed.
- MOBIL evaluates every other vehicle's acceleration with the noise-free human rule (also for
  AVs), on the lanes as they were before any change of this step.
- Under road.limit_model = "cap" the hard cap (limit - v)/dt applies after the noise, to the
  noisy and to the noise-free acceleration alike, and the bounds are applied again after it.
- Fuel and |accel| metrics use the commanded noise-free acceleration, lowered to the realized
  one where the safety bound intervened, and the speed at the start of the step. The paper's
  |accel| reads the raw command (before noise and failsafes); its segment mpg gathers each
  evaluated vehicle's distance and fuel in the order the vehicles are integrated.
- On a road of segments (each pinned down in docs/model.md's "Road geometry" paragraph): whether a
  leader is in its follower's interval is judged by where it was before the step, also in the
  safety bound; the second step of the bound, behind the lane's end, starts again from the applied
  acceleration; MOBIL's accelerations, also an AV changer's own and AVs' as followers, are human
  commands under the lane ends of their intervals, a follower's present one making room for a
  changer if it does; an insertion's leader is the most upstream vehicle of the interval it
  enters; the wait timer is judged after the step.

Roads of segments (`road.segments`, docs/model.md section 4, "Road geometry"): each lane's
intervals [S, E) and inflow are read from the packed row's layout block (after the scalars,
`microsim.params.GEO`); `segment_layout` works the same out from the `road.segments` text on its
own, and a test checks that the two agree. On such a road (the `geo` flag of the row) a leader
counts only within its follower's interval, the lane's end is a standing obstacle in the IDM and
in the safety bound, vehicles within `lane_change.mandatory_distance` of their lane's end must
change (the urgency formula), discretionary changes keep out of the closer half of a target's
mandatory zone (and, with lane_change.into_ending off, out of lanes that end), humans make room
for the vehicles that must change (`cooperation`), AVs that must change drive as humans, the
on-ramps insert behind the last vehicle of the interval they enter, and the wait timer
(State.wait) and LANE_END_WAITS are kept.
Every vehicle must lie inside its lane's interval; the reference asserts it whenever it looks one
up. The posted limit is piecewise on every road (lim_x1..3, lim_v1..3 of the row; +inf, unused, on
a straight road and a ring).

Not covered: the learned-policy controller (refused below), the external controller, and the AV
observation history and data collection (State.hist, hist_n), which never feed back into the
dynamics of the others; the wait timer's use at the end of a run (`vehicles_stuck`, read off
State.wait by microsim.simulate).

Usage::

    ref = from_state(state, b)                 # copies row b of a microsim.state.State
    ref = reference_step(P[b], ref)            # returns a new RefState, `ref` is untouched
"""
import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from controllers.follower_stopper import NO_LEADER_GAP
from controllers.idm import GAP_FLOOR
from microsim import accumulators as ACC
from microsim import geometry as GEO  # only the column layout of the packed row's road block
from microsim import params as PP
from microsim.modes import Controller, Headways, LimitModel, RoadKind
from microsim.kernels.boundaries import AV_CREDIT_EPS
from microsim.rng import LOOK, NOISE, exponential, normal, step_word, uniform, unit, vehicle_draw

# ---- fuel fits, copied from docs/model.md section 7 -------------------------------------------
# (C0, C1, C2, C3, p0, p1, p2, q0, q1)
FUEL_FITS = {
    "rav4_2019_v1": (0.2451048741649357, 0.0038917402957447927, 0.0, 3.300502213720286e-05,
                     0.014702037699569862, 0.05120281741913924, 0.0018737840688257043, 0.0,
                     0.018538661491841867),
    "rav4_2019_v2": (0.14631964767035743, 0.012179045946260292, 0.0, 2.7432588728174234e-05,
                     0.04553801347643801, 0.047436831067050676, 0.0018022443124799303, 0.0,
                     0.02609037187916979),
    "midsize_sedan_v1": (0.26765108208781063, 0.012474568173697364, 0.0, 2.863176152397707e-05,
                         0.024237042640865628, 0.06237034371868556, 0.0019643226534758955, 0.0,
                         0.01889090942571041),
}
# fleet set-ups of microsim.energy, (human model, AV model), in the order of the acc columns
FUEL_SETUPS = ((ACC.FUEL_RAV4, "rav4_2019_v2", "rav4_2019_v2"),
               (ACC.FUEL_PAPER, "midsize_sedan_v1", "rav4_2019_v1"))


def fuel_rate(model, v, a):
    """Fuel rate [g/s] from docs/model.md section 7 (grade 0), with each model's floor."""
    C0, C1, C2, C3, p0, p1, p2, q0, q1 = FUEL_FITS[model]
    ap = max(a, 0.0)
    f = (C0 + C1 * v + C2 * v ** 2 + C3 * v ** 3
         + p0 * a + p1 * a * v + p2 * a * v ** 2
         + q0 * ap ** 2 + q1 * ap ** 2 * v)
    if model == "rav4_2019_v1":
        floor = 0.19446296304000468
    elif model == "rav4_2019_v2":
        floor = 0.013111753095302022 if v <= 5.98 else 0.0
    else:
        floor = 0.0
    return max(f, floor)


# A vehicle the bound slowed to v^2 = 2 bE g behind a stopped leader reaches the stop-at-bumper
# case of the next step with v^2 == 2 bE G up to rounding, so whether that stop "needs more than
# bE" is decided by the last bits; the reference counts such ties, and a comparison must allow them.
HARD_STOP_TIE_RTOL = 1e-9

# ---- state -----------------------------------------------------------------------------------

@dataclass
class RefState:
    """One scenario's state as plain arrays (N slots, L lanes). `free` is the free-slot stack, top last."""
    # duplicates: the fields repeat microsim.state.State's names on purpose, one scenario's worth,
    # so the comparison in tests/test_reference.py goes field by field
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    lane: np.ndarray
    active: np.ndarray
    is_av: np.ndarray
    free: list
    rng: np.ndarray
    vid: np.ndarray  # (N,) each slot's vehicle id
    step: int
    next_arrival: np.ndarray
    waiting: np.ndarray
    av_credit: np.ndarray
    acc: np.ndarray
    seg: np.ndarray  # (N, 3) open fuel segment per slot: distance [m], fuel rav4 [g], fuel paper-code [g]
    wait: np.ndarray  # (N,) time stopped at the lane's end [s]
    hard_stop_ties: int = 0  # hard-stop classifications decided by rounding (see HARD_STOP_TIE_RTOL)

    def copy(self):
        return replace(self, **{k: (list(getattr(self, k)) if k == "free" else
                                    getattr(self, k).copy() if isinstance(getattr(self, k), np.ndarray)
                                    else getattr(self, k)) for k in self.__dataclass_fields__})

    @property
    def n_lanes(self):
        return len(self.next_arrival)


def from_state(st, b):
    """Copy scenario b of a microsim.state.State into a RefState (the kernel's `order` is not read)."""
    return RefState(
        x=st.x[b].astype(np.float64).copy(), v=st.v[b].astype(np.float64).copy(),
        a=st.a[b].astype(np.float64).copy(), lane=st.lane[b].astype(np.int64).copy(),
        active=st.active[b].astype(bool).copy(), is_av=st.is_av[b].astype(bool).copy(),
        free=[int(s) for s in st.free[b, :int(st.n_free[b])]], rng=st.rng[b].copy(), vid=st.vid[b].copy(), step=int(st.step[b]),
        next_arrival=st.next_arrival[b].astype(np.float64).copy(), waiting=st.waiting[b].astype(np.int64).copy(),
        av_credit=st.av_credit[b].astype(np.float64).copy(), acc=st.acc[b].astype(np.float64).copy(),
        seg=st.seg[b].T.astype(np.float64).copy(),  # (N, 3) here: a row per slot
        wait=st.wait[b].astype(np.float64).copy(),
    )


def lane_order(x, lane, active, l):
    """Active slots of lane l sorted front (largest x) first; ties by slot index."""
    idx = np.flatnonzero(active & (lane == l))
    return [int(i) for i in idx[np.lexsort((idx, -x[idx]))]]


# ---- models ----------------------------------------------------------------------------------

class _Par:
    """Named view of one packed parameter row (microsim.params)."""

    def __init__(self, P):
        names = PP.NAMES  # column names, in row order
        for k, name in enumerate(names):
            setattr(self, name, float(P[k]))
        self.ring = int(self.road_kind) == RoadKind.RING
        self.ctrl = Controller(int(self.controller))
        self.poisson = int(self.headways) == Headways.POISSON
        self.limit_cap = int(self.limit_model) == LimitModel.CAP
        self.warmup_steps = int(self.warmup_steps)
        self.segmented = self.geo > 0.0  # a road of segments (docs/model.md section 4, "Road geometry")
        # the numeric limit's changes along the road: from x on, the limit is v (x = +inf: unused)
        self.limit_changes = ((self.lim_x1, self.lim_v1), (self.lim_x2, self.lim_v2), (self.lim_x3, self.lim_v3))
        # the road's layout block after the scalars: per lane, its intervals and its inflow
        row = np.asarray(P, dtype=np.float64)[PP.GEO:]
        self.stretches, self.inflows = [], []
        for l in range(GEO.MAX_LANES):
            c = l * GEO.GEO_LANE_COLS
            n = int(row[c + GEO.GEO_N])
            iv = c + GEO.GEO_IV
            self.stretches.append([(float(row[iv + 2 * q]), float(row[iv + 2 * q + 1])) for q in range(n)])
            self.inflows.append((float(row[c + GEO.GEO_RATE]), float(row[c + GEO.GEO_START])))


def idm(p, v, v_lead, gap, v0):
    """a*[1 - (v/v0)^delta - (s*/s)^2], s* = s0 + max(0, v T + v (v - v_l) / (2 sqrt(a b))); s floored."""
    s = max(gap, GAP_FLOOR)
    s_star = p.s0 + max(0.0, v * p.T + v * (v - v_lead) / (2.0 * math.sqrt(p.a * p.b)))
    return p.a * (1.0 - (v / v0) ** p.delta - (s_star / s) ** 2)


def idm_free(p, v, v0):
    return p.a * (1.0 - (v / v0) ** p.delta)


def clip(p, acc):
    return min(max(acc, p.a_min), p.a_max)


def posted_cap(p, x, v, acc):
    """The approach rule (if on): before the slow segment, speed stays below sqrt(u^2 + 2 b d) at distance d ahead of it."""
    d = p.slow_start - x
    if p.approach > 0.0 and math.isfinite(d) and d > 0.0:
        v_cap = math.sqrt(p.end_speed ** 2 + 2.0 * p.b * d)
        acc = min(acc, (v_cap - v) / p.dt)
    return acc


def limit_at(p, x):
    """The posted limit at x: road.speed_limit, then the value of the last change of the numeric limit at
    or before x (roads of segments), and road.end_speed on the slow segment (docs/model.md section 4)."""
    if x >= p.slow_start:
        return p.end_speed
    lim = p.speed_limit
    for x_k, v_k in p.limit_changes:
        if x >= x_k:
            lim = v_k
    return lim


def hard_cap(p, x, v, acc):
    """limit_model "cap" (Flow's obey_speed_limit): the step may not end above the limit at x."""
    if p.limit_cap and v + acc * p.dt > limit_at(p, x):
        return (limit_at(p, x) - v) / p.dt
    return acc


def human_raw(p, x, v, leader):
    """Raw IDM at position x; v0 is lowered to the local limit only under limit_model "desired"."""
    v0 = p.v0 if p.limit_cap else min(p.v0, limit_at(p, x))
    return idm_free(p, v, v0) if leader is None else idm(p, v, leader[0], leader[1], v0)


def human(p, x, v, leader):
    """Noise-free human acceleration at position x; leader = (v_lead, gap) or None."""
    return clip(p, posted_cap(p, x, v, human_raw(p, x, v, leader)))


def follower_stopper(p, gap, v, v_lead, u):
    """Stern et al. 2018 v_cmd with the gap-recovery term c (docs/model.md section 5)."""
    # duplicates: written again from docs/model.md on purpose; the oracle shares no model code with the kernels
    dv = min(v_lead - v, 0.0)
    dx1 = p.fs_dx10 + dv ** 2 / (2.0 * p.fs_d1)
    dx2 = p.fs_dx20 + dv ** 2 / (2.0 * p.fs_d2)
    dx3 = p.fs_dx30 + dv ** 2 / (2.0 * p.fs_d3)
    v_bar = min(max(v_lead, 0.0), u)
    if gap <= dx1:
        return 0.0
    if gap <= dx2:
        return v_bar * (gap - dx1) / (dx2 - dx1)
    if gap <= dx3:
        return v_bar + (u - v_bar) * (gap - dx2) / (dx3 - dx2)
    return u + p.fs_c * (gap - dx3) ** 2


def av(p, x, v, leader):
    """(raw, commanded) of an AV inside the control range: Follower Stopper ("fs": U = av.u;
    "expert": U = end speed); raw is its output after its own +-a_max clip."""
    if p.ctrl in (Controller.FS, Controller.EXPERT):
        u = p.end_speed if p.ctrl == Controller.EXPERT else p.fs_u
        v_lead, gap = (v, NO_LEADER_GAP) if leader is None else leader
        v_cmd = min(follower_stopper(p, gap, v, v_lead, u), p.speed_limit)
        acc = min(max((v_cmd - v) / p.dt, -p.fs_amax), p.fs_amax)
        return acc, clip(p, posted_cap(p, x, v, acc))
    return human_raw(p, x, v, leader), human(p, x, v, leader)


# ---- roads of segments (docs/model.md section 4, "Road geometry") -----------------------------

def segment_layout(text):
    """The road described by a `road.segments` text, worked out from docs/model.md alone (not with
    microsim.geometry): segments `LENGTH:LANES:FIRST:LIMIT[:RAMP]`, entry first; positions are the
    running sums of the lengths from 0; lane l exists on a segment if FIRST <= l < FIRST + LANES, and
    each maximal run of segments holding it is one interval [S, E), E = +inf for a run that reaches
    the road's end. Returns a dict: lanes, length, entry_end, slow_start, intervals (per lane),
    limits ([(x, limit)]: where the numeric limit changes, the first at 0), inflow_lanes (the first
    segment's), ramps ([(lane, S, rate)]: the lane a RAMP segment adds on its right)."""
    segs = []
    for part in text.split(","):
        f = [t.strip() for t in part.split(":")]
        segs.append(dict(length=float(f[0]), lanes=int(float(f[1])), first=int(float(f[2])),
                         limit=None if f[3] == "end" else float(f[3]), ramp=float(f[4]) if len(f) > 4 else 0.0))
    starts = [0.0]
    for sg in segs:
        starts.append(starts[-1] + sg["length"])
    lanes = max(sg["first"] + sg["lanes"] for sg in segs)
    intervals = []
    for l in range(lanes):
        here = [sg["first"] <= l < sg["first"] + sg["lanes"] for sg in segs]
        runs, k = [], 0
        while k < len(segs):
            if not here[k]:
                k += 1
                continue
            m = k
            while m < len(segs) and here[m]:
                m += 1
            runs.append((starts[k], starts[m] if m < len(segs) else math.inf))
            k = m
        intervals.append(runs)
    limits = []
    for k, sg in enumerate(segs):
        if sg["limit"] is not None and (not limits or limits[-1][1] != sg["limit"]):
            limits.append((starts[k], sg["limit"]))
    slow = segs[-1]["limit"] is None
    return dict(lanes=lanes, length=starts[-1], entry_end=starts[1], slow_start=starts[-2] if slow else starts[-1],
                intervals=intervals, limits=limits,
                inflow_lanes=list(range(segs[0]["first"], segs[0]["first"] + segs[0]["lanes"])),
                ramps=[(sg["first"], starts[k], sg["ramp"]) for k, sg in enumerate(segs) if sg["ramp"] > 0.0])


def stretch(p, l, x):
    """(S, E) of lane l's interval holding position x (S <= x < E), or None where lane l is absent."""
    for S, E in p.stretches[l]:
        if S <= x < E:
            return S, E
    return None


def stretch_of(p, s, i):
    """(S, E) of the interval vehicle i occupies; every vehicle lies inside one: S <= x, and its gap to the
    end E - length - x >= 0 (the safety bound's bumper, so rounding may put x + length an ulp past E)."""
    iv = stretch(p, int(s.lane[i]), s.x[i])
    assert iv is not None and iv[1] - p.veh_length - s.x[i] >= 0.0, \
        f"slot {i} at x={s.x[i]!r} in lane {s.lane[i]} lies outside the lane's intervals {p.stretches[s.lane[i]]}"
    return iv


def human_raw_end(p, x, v, leader, E, room=None):
    """A human's raw IDM under its lane's end at E: min(raw behind its leader (or free), raw behind a
    standing leader at E, gap E - length - x); the plain raw IDM where E = +inf. room = (x, v) of the
    changer it makes room for (cooperation), if any: then also min(., max(raw behind it, -b_safe))."""
    r = human_raw(p, x, v, leader)
    if E < math.inf:
        r = min(r, human_raw(p, x, v, (0.0, E - p.veh_length - x)))
    if room is not None:
        r = min(r, max(human_raw(p, x, v, (room[1], room[0] - p.veh_length - x)), -p.lc_bsafe))
    return r


def human_end(p, x, v, leader, E, room=None):
    """The noise-free human command under the lane's end: approach rule and vehicle bounds on human_raw_end."""
    return clip(p, posted_cap(p, x, v, human_raw_end(p, x, v, leader, E, room)))


YIELD_URGENCY = 0.5  # [-] the closer half of the mandatory zone: changers there are made room for


def cooperation(p, s, orders):
    """{slot: (x, v) of the changer it makes room for} (docs/model.md section 4, "Cooperation"): each
    vehicle in the closer half of its mandatory zone (u >= 1/2) names, in each neighbour lane it may
    change to (there under its whole length, continuing past its end), the first human behind it
    there on the same stretch that has room to slow for it (more than s0 behind it) or could let it
    in now (its noise-free command behind the changer >= -b_safe); one named by several changers
    makes room for the nearest ahead of it. From the lanes at the start of the step."""
    x, v, L = s.x, s.v, p.veh_length
    named = {}
    for l, o in enumerate(orders):
        for c in o:
            S_c, E_c = stretch_of(p, s, c)
            if not (E_c < math.inf and urgency(p, x[c], E_c) >= YIELD_URGENCY):
                continue
            for tl in (l - 1, l + 1):
                target = stretch(p, tl, x[c]) if 0 <= tl < s.n_lanes else None
                if target is None or not (x[c] + L < target[1] and target[1] > E_c):
                    continue
                for f in orders[tl]:  # front first: the first one behind the changer, then the next
                    if x[f] >= x[c] or s.is_av[f]:
                        continue
                    if x[f] < target[0]:  # on an earlier stretch of that lane
                        break
                    g = x[c] - L - x[f]
                    if g > 0.0 and (g > p.s0 or human(p, x[f], v[f], (v[c], g)) >= -p.lc_bsafe):
                        if f not in named or x[c] < named[f][0]:
                            named[f] = (x[c], v[c])
                        break
    return named


def must_change(p, x, E):
    """Within lane_change.mandatory_distance D of its lane's end: d = E - (x + length) < D."""
    return E < math.inf and E - (x + p.veh_length) < p.lc_mand


def urgency(p, x, E):
    """u = min(1, max(0, 1 - d/D)) at d = E - (x + length); 0 where the lane does not end."""
    if not E < math.inf:
        return 0.0
    return min(1.0, max(0.0, 1.0 - (E - (x + p.veh_length)) / p.lc_mand))


def ballistic(x, v, acc, dt):
    """docs/model.md section 2: the vehicle stops inside the step if its speed would turn negative."""
    if v + acc * dt < 0.0:
        return x - v * v / (2.0 * acc), 0.0
    return x + v * dt + 0.5 * acc * dt * dt, v + acc * dt


def safe_update(x, v, acc, dt, leader_new, length, b_e):
    """Ballistic step under the safety bound (microsim.kernels.integrate): returns (x', v', code).

    After the step the follower must satisfy g' >= 0 and v'^2 <= v_l'^2 + 2 bE g'; otherwise the
    largest v' meeting both under a constant acceleration within the step is taken (code 1).
    If that v' is 0, the vehicle stops: after v dt / 2 if that fits (code 1), else at the
    leader's bumper, which needs v^2 / (2 G): code 1 if that is at most bE, else 2 (hard stop).
    A vehicle already overlapping its leader (G < 0) stays put: code 3 (collision)."""
    x1, v1 = ballistic(x, v, acc, dt)
    if leader_new is None:
        return x1, v1, 0
    x_l, v_l = leader_new
    g1 = x_l - length - x1
    if g1 >= 0.0 and v1 ** 2 <= v_l ** 2 + 2.0 * b_e * g1:
        return x1, v1, 0
    G = x_l - length - x
    # g' = G - (v + v') dt / 2 >= 0                     =>  v' <= 2 G / dt - v
    # v'^2 <= v_l^2 + 2 bE (G - (v + v') dt / 2)       =>  v' <= largest root of
    #     v'^2 + (bE dt) v' - (v_l^2 + 2 bE G - bE dt v) = 0
    q = v_l ** 2 + 2.0 * b_e * G - b_e * dt * v
    disc = (b_e * dt) ** 2 + 4.0 * q
    root = (-(b_e * dt) + math.sqrt(disc)) / 2.0 if disc > 0.0 else 0.0
    vs = min(root, 2.0 * G / dt - v, v1)
    bumper = x_l - length  # no bounded step ends inside the leader, not even by rounding
    if vs > 0.0:
        return min(x + (v + vs) * dt / 2.0, bumper), vs, 1
    if G >= v * dt / 2.0:
        return min(x + v * dt / 2.0, bumper), 0.0, 1
    if G >= 0.0:
        return min(x + G, bumper), 0.0, (1 if v * v <= 2.0 * b_e * G + 1e-9 * v * v else 2)  # integrate.HARD_STOP_RTOL
    return x, 0.0, 3


# ---- the step, one function per phase (docs/architecture.md, "Phases of one step") -------------

class Accels(NamedTuple):
    """One step's per-slot accelerations [m/s^2]; a lane change rewrites its changer's (docs/model.md section 4)."""
    noise: np.ndarray  # sqrt(dt) sigma z; 0 where nothing was drawn
    raw: np.ndarray    # the raw command (IDM, or the AV controller's output), for the paper's |accel|
    cmd: np.ndarray    # noise-free: approach rule and vehicle bounds applied
    tot: np.ndarray    # applied: clip(cmd + noise), before the hard cap


def road_pos(p, x):
    """Road position of an unwrapped x: modulo the length on a ring (docs/model.md section 4)."""
    return x % p.length if p.ring else x


def in_control(p, x):
    """Whether x lies in the control range [ctrl_start, ctrl_end) (docs/model.md section 4)."""
    return p.ctrl_start <= road_pos(p, x) < p.ctrl_end


def controlled(p, s, i):
    """Slot i is an AV inside the control range, so it runs its controller (docs/model.md section 4)."""
    return bool(s.is_av[i]) and in_control(p, s.x[i])


def lane_orders(s):
    """Phase 1: every lane's active slots sorted afresh, front first (docs/model.md section 2)."""
    return [lane_order(s.x, s.lane, s.active, l) for l in range(s.n_lanes)]


def leader_of(p, order, k, x, v):
    """(x_lead incl. a ring's lap, v_lead) of the vehicle at rank k of a lane, or None (docs/model.md section 2)."""
    if k > 0:
        j = order[k - 1]
        return x[j], v[j]
    if p.ring:
        j = order[-1]
        return x[j] + p.length, v[j]
    return None


def own_draw(s, i, purpose):
    """Slot i's vehicle's 64-bit draw of this purpose at the state's step (docs/architecture.md, "Random numbers")."""
    word = np.uint64(step_word(np.uint64(s.step), purpose))  # uint64 throughout: numba types an int above 2^63 as int64
    return np.uint64(vehicle_draw(s.rng[0], np.uint64(s.vid[i]), word))


def place_avs(p, s):
    """Phase 0, end of warm-up: per-lane credits mark AVs upstream of the slow segment (docs/model.md section 4)."""
    for l in range(s.n_lanes):
        credit = uniform(s.rng)
        for i in lane_order(s.x, s.lane, s.active, l):
            if s.x[i] >= p.slow_start:
                continue
            credit += p.penetration
            if credit >= 1.0 - AV_CREDIT_EPS:
                credit -= 1.0
                s.is_av[i] = True
        s.av_credit[l] = credit


def accelerations(p, s, orders, named=None):
    """Phase 2: raw, commanded and applied accelerations, with the noise (docs/model.md sections 1, 4, 5);
    named: cooperation's {slot: changer it makes room for} on a road of segments."""
    named = named or {}
    N = len(s.x)
    sig = p.noise * math.sqrt(p.dt)
    accels = Accels(noise=np.zeros(N), raw=np.zeros(N), cmd=np.zeros(N), tot=np.zeros(N))
    for o in orders:
        for k, i in enumerate(o):
            if sig > 0.0 and not controlled(p, s, i):  # one normal per noisy vehicle, in lane order, front first
                accels.noise[i] = sig * normal(own_draw(s, i, NOISE))
            ld = leader_of(p, o, k, s.x, s.v)
            E = math.inf  # the end of the vehicle's lane interval (roads of segments)
            if p.segmented:
                E = stretch_of(p, s, i)[1]
                if ld is not None and not ld[0] < E:  # the next vehicle of the lane is on a later interval
                    ld = None
            leader = None if ld is None else (ld[1], ld[0] - p.veh_length - s.x[i])
            x = road_pos(p, s.x[i])
            # an AV that must leave its ending lane drives as a human (IDM under the end, no noise)
            if controlled(p, s, i) and not must_change(p, x, E):
                accels.raw[i], accels.cmd[i] = av(p, x, s.v[i], leader)
            else:
                room = named.get(i)
                accels.raw[i] = human_raw_end(p, x, s.v[i], leader, E, room)
                accels.cmd[i] = human_end(p, x, s.v[i], leader, E, room)
            accels.tot[i] = clip(p, accels.cmd[i] + accels.noise[i])
    return accels


def accel_behind(p, x, v, f, lead):
    """MOBIL's noise-free human acceleration of slot f behind slot lead, None: none (docs/model.md section 3)."""
    if lead is None:
        return human(p, x[f], v[f], None)
    return human(p, x[f], v[f], (v[lead], x[lead] - p.veh_length - x[f]))


def nearest_ahead(x, order, i):
    """The slot of lane list `order` nearest ahead of slot i, or None: its new leader (docs/model.md section 3)."""
    ahead = [q for q in order if x[q] > x[i]]
    return min(ahead, key=lambda q: x[q]) if ahead else None


def mobil(p, x, v, orders, a_cmd, l, k, tl):
    """(margin, insertion index, new follower, a~_c) of rank k of lane l moving to lane tl (docs/model.md section 3)."""
    o, ot = orders[l], orders[tl]
    i = o[k]
    ahead = [q for q in ot if x[q] > x[i]]
    behind = [q for q in ot if x[q] <= x[i]]
    j = len(ahead)
    nl = min(ahead, key=lambda q: x[q]) if ahead else None
    nf = max(behind, key=lambda q: x[q]) if behind else None
    if nl is not None and x[nl] - p.veh_length - x[i] <= 0.0:
        return -np.inf, j, None, 0.0
    if nf is not None and x[i] - p.veh_length - x[nf] <= 0.0:
        return -np.inf, j, None, 0.0
    a_new = accel_behind(p, x, v, i, nl)
    if a_new < -p.lc_bsafe:
        return -np.inf, j, None, 0.0
    d_n = 0.0
    if nf is not None:
        a_n_new = accel_behind(p, x, v, nf, i)
        if a_n_new < -p.lc_bsafe:
            return -np.inf, j, None, 0.0
        d_n = a_n_new - accel_behind(p, x, v, nf, nl)
    d_o = 0.0
    if k + 1 < len(o):
        of = o[k + 1]
        ol = o[k - 1] if k > 0 else None
        d_o = accel_behind(p, x, v, of, ol) - accel_behind(p, x, v, of, i)
    incentive = (a_new - a_cmd[i]) + p.lc_polite * (d_n + d_o)
    threshold = p.lc_thresh + (p.lc_bias if tl > l else -p.lc_bias)
    return incentive - threshold, j, nf, a_new


def mobil_geo(p, s, orders, a_cmd, l, k, tl, named):
    """(margin, insertion index, new follower, a~_c, its raw IDM) of rank k of lane l moving to lane tl
    on a road of segments (docs/model.md section 4): the target lane must exist under the whole
    vehicle and, for a mandatory change, continue past the changer's lane end; neighbours count only
    within their interval; lane ends are standing leaders; a discretionary change never enters the
    closer half of the target lane's mandatory zone, nor (lane_change.into_ending off) a lane that
    ends; the urgency u weighs MOBIL's margin down and lane_change.urgency B up:

        gain   = (a~_c - a_c) + p * [(a~_n - a_n) + (a~_o - a_o)]
        margin = (1 - u) * (gain - (th +- bias)) + u * B

    a_n and a_o are the followers' commands now, making room for a changer if they do (cooperation)."""
    x, v, L = s.x, s.v, p.veh_length
    o, ot = orders[l], orders[tl]
    i = o[k]
    S_c, E_c = stretch_of(p, s, i)
    u = urgency(p, x[i], E_c)
    no = (-np.inf, 0, None, 0.0, 0.0)
    target = stretch(p, tl, x[i])
    if target is None:
        return no
    S_t, E_t = target
    must = must_change(p, x[i], E_c)
    if not x[i] + L < E_t or (must and not E_t > E_c):
        return no
    # by choice, never into the closer half of the target's mandatory zone, nor (into_ending off) into an ending lane
    if not must and (urgency(p, x[i], E_t) >= YIELD_URGENCY or (E_t < math.inf and p.lc_into_end == 0.0)):
        return no
    ahead = [q for q in ot if x[q] > x[i]]
    behind = [q for q in ot if x[q] <= x[i]]
    j = len(ahead)
    nl = min(ahead, key=lambda q: x[q]) if ahead else None
    nf = max(behind, key=lambda q: x[q]) if behind else None
    nl = nl if nl is not None and x[nl] < E_t else None    # only within the target interval
    nf = nf if nf is not None and x[nf] >= S_t else None
    if nl is not None and x[nl] - L - x[i] <= 0.0:
        return no
    if nf is not None and x[i] - L - x[nf] <= 0.0:
        return no

    def behind_of(f, lead, E, room=None):  # slot f's noise-free human command behind slot lead (None: none) under E
        return human_end(p, x[f], v[f], None if lead is None else (v[lead], x[lead] - L - x[f]), E, room)

    leader = None if nl is None else (v[nl], x[nl] - L - x[i])
    raw_new, a_new = human_raw_end(p, x[i], v[i], leader, E_t), human_end(p, x[i], v[i], leader, E_t)
    if a_new < -p.lc_bsafe:
        return no
    d_n = 0.0
    if nf is not None:
        E_f = stretch(p, tl, x[nf])[1]
        a_n_new = behind_of(nf, i, E_f)
        if a_n_new < -p.lc_bsafe:
            return no
        d_n = a_n_new - behind_of(nf, nl, E_f, named.get(nf))  # now: its command, making room if it does
    d_o = 0.0
    if k + 1 < len(o) and x[o[k + 1]] >= S_c:  # the old follower gains only on the changer's interval
        of = o[k + 1]
        ol = o[k - 1] if k > 0 and x[o[k - 1]] < E_c else None
        d_o = behind_of(of, ol, E_c) - behind_of(of, i, E_c, named.get(of))
    th = p.lc_thresh + (p.lc_bias if tl > l else -p.lc_bias)
    gain = (a_new - a_cmd[i]) + p.lc_polite * (d_n + d_o)
    margin = (1.0 - u) * (gain - th) + u * p.lc_urgency
    return margin, j, nf, a_new, raw_new


def lane_change_proposals_geo(p, s, orders, a_cmd, named):
    """Phase 3, generate, on a road of segments (docs/model.md section 4): lanes in order, front first,
    each human draws its uniform (if frequency*dt < 1); it is evaluated if it looks or must change
    (within D of its lane's end), and an AV (no draw) only if it must; the better side wins, right first."""
    p_look = p.lc_freq * p.dt
    proposals = []  # (slot, target lane, insertion index, new follower, a~_c, raw), in lane order, front first
    for l, o in enumerate(orders):
        for k, i in enumerate(o):
            look = False
            if not s.is_av[i]:
                look = p_look >= 1.0 or unit(own_draw(s, i, LOOK)) < p_look
            if not look and not must_change(p, s.x[i], stretch_of(p, s, i)[1]):
                continue
            best = None
            for tl in (l - 1, l + 1):  # right first: it wins a tie
                if 0 <= tl < s.n_lanes:
                    margin, j, nf, a_new, raw = mobil_geo(p, s, orders, a_cmd, l, k, tl, named)
                    if margin > (0.0 if best is None else best[0]):
                        best = (margin, tl, j, nf, a_new, raw)
            if best is not None:
                proposals.append((i,) + best[1:])
    return proposals


def lane_change_proposals(p, s, orders, a_cmd):
    """Phase 3, generate: each human that looks proposes its better worthwhile side (docs/model.md section 3)."""
    p_look = p.lc_freq * p.dt
    proposals = []  # (slot, target lane, insertion index, new follower, a~_c), in lane order, front first
    for l, o in enumerate(orders):
        for k, i in enumerate(o):
            if s.is_av[i]:
                continue
            if p_look < 1.0 and unit(own_draw(s, i, LOOK)) >= p_look:
                continue
            best = None
            for tl in (l - 1, l + 1):  # right first: it wins a tie
                if 0 <= tl < s.n_lanes:
                    margin, j, nf, a_new = mobil(p, s.x, s.v, orders, a_cmd, l, k, tl)
                    if margin > (0.0 if best is None else best[0]):
                        best = (margin, tl, j, nf, a_new)
            if best is not None:
                proposals.append((i, best[1], best[2], best[3], best[4]))
    return proposals


def apply_lane_changes(p, s, orders, proposals, accels, eval_window):
    """Phase 3, apply: conflict-free proposals change lanes and take MOBIL's acceleration (docs/model.md section 3).
    A geo proposal carries the changer's raw IDM in the target lane (under its end); a changer's wait
    timer starts again from 0 (docs/model.md section 4)."""
    x, v = s.x, s.v
    claimed, pinned, moved = set(), set(), set()
    accepted = []
    for prop in proposals:
        i, tl, j, nf, a_new = prop[:5]
        # a gap once; the new follower a check relied on stays; a change whose new follower left is refused
        if (tl, j) in claimed or i in pinned or (nf is not None and nf in moved):
            if eval_window:
                s.acc[ACC.LC_CONFLICTS] += 1.0
            continue
        claimed.add((tl, j))
        moved.add(i)
        if nf is not None:
            pinned.add(nf)
        raw = prop[5] if len(prop) > 5 else None
        accepted.append((i, tl, a_new, raw, nearest_ahead(x, orders[tl], i)))
    for i, tl, a_new, raw, nl in accepted:
        s.lane[i] = tl
        accels.cmd[i] = a_new
        if raw is None:
            raw = human_raw(p, x[i], v[i], None if nl is None else (v[nl], x[nl] - p.veh_length - x[i]))
        accels.raw[i] = raw
        accels.tot[i] = clip(p, a_new + accels.noise[i])
        s.wait[i] = 0.0
    if eval_window:
        s.acc[ACC.LANE_CHANGES] += len(accepted)


def capped(p, x, v, acc):
    """limit_model "cap": the hard cap at x's road position, then the vehicle bounds again (docs/model.md section 4)."""
    return clip(p, hard_cap(p, road_pos(p, x), v, acc))


def count_safety(p, s, x, v, ld, v1, code, a_m):
    """Count the safety bound's interventions; returns a_metric, lowered where it acted (docs/model.md section 2)."""
    if code in (1, 2) and ld is not None and 0.0 <= ld[0] - p.veh_length - x < v * p.dt / 2.0:
        G = ld[0] - p.veh_length - x
        if abs(v * v - 2.0 * p.b_emerg * G) <= HARD_STOP_TIE_RTOL * v * v:
            s.hard_stop_ties += 1
    if code > 0:
        s.acc[ACC.SAFETY] += 1.0
        a_m = min(a_m, (v1 - v) / p.dt)
        if code == 2:
            s.acc[ACC.HARD_STOPS] += 1.0
        elif code == 3:
            s.acc[ACC.COLLISIONS] += 1.0
    return a_m


def fixed_point(x, wide=False):
    """x >= 0 on the sums' grid (docs/model.md section 7): a whole number of 2^-32 (wide: 2^-26) rounded half
    up, after clipping at 2^10 (wide: 2^16); NaN counts as the clip."""
    bits, top = (26, 2.0**16) if wide else (32, 2.0**10)
    x = top if x != x else min(x, top)
    return math.floor(x * 2.0**bits + 0.5) * 2.0**-bits


def accumulate(p, s, i, x, v, x1, v1, a_m, raw):
    """Add an evaluated vehicle-step to the network metrics, each value on the sums' fixed-point grid;
    returns paper_metrics' tuple (docs/model.md section 7)."""
    is_av = bool(s.is_av[i])
    s.acc[ACC.VEH_STEPS] += 1.0
    s.acc[ACC.AV_STEPS] += float(is_av)
    s.acc[ACC.SUM_V] += fixed_point(v)
    s.acc[ACC.SUM_V2] += fixed_point(v * v, wide=True)
    s.acc[ACC.DIST] += fixed_point(x1 - x)
    s.acc[ACC.SUM_ABS_A] += fixed_point(abs(a_m))
    s.acc[ACC.SUM_ABS_A_REAL] += fixed_point(abs((v1 - v) / p.dt))
    fuel = []
    for col, human_model, av_model in FUEL_SETUPS:
        rate = fuel_rate(av_model if is_av else human_model, v, a_m)
        fuel.append(rate * p.dt)  # the segments take the rate as it is
        s.acc[col] += fixed_point(rate) * p.dt
    if p.approach_start <= x:
        s.acc[ACC.N_APPROACH] += 1.0
        s.acc[ACC.SUM_V_APPROACH] += fixed_point(v)
    return i, fixed_point(abs(raw), wide=True), x1 - x, fuel[0], fuel[1]


def move(p, s, accels, eval_window):
    """Phase 4: hard cap, safety bound, ballistic update and accumulators (docs/model.md sections 2, 4, 7)."""
    orders = lane_orders(s)  # afresh: lane changes moved vehicles
    x0, v0 = s.x.copy(), s.v.copy()
    evaluated = []  # accumulate's tuples, in the order the vehicles are integrated
    for o in orders:
        s.acc[ACC.VEH_UPDATES] += len(o)
        for k, i in enumerate(o):
            if k > 0:
                ld = (s.x[o[k - 1]], s.v[o[k - 1]])       # already integrated
            elif p.ring:
                ld = (x0[o[-1]] + p.length, v0[o[-1]])    # not yet integrated: its state before the step
            else:
                ld = None
            x, v = x0[i], v0[i]
            a_tot = capped(p, x, v, accels.tot[i])
            E = math.inf
            if p.segmented:
                E = stretch_of(p, s, i)[1]  # s.x[i] is still x: vehicle i has not moved yet
                if k > 0 and not x0[o[k - 1]] < E:  # the leader (where it was) lies on a later interval
                    ld = None
            x1, v1, code = safe_update(x, v, a_tot, p.dt, ld, p.veh_length, p.b_emerg)
            if E < math.inf:
                # the lane's end, a standing leader: if the step behind the leader breaks the bound
                # behind the end, the vehicle is stepped again behind the end instead
                g1 = E - p.veh_length - x1
                if not (g1 >= 0.0 and v1 ** 2 <= 0.0 ** 2 + 2.0 * p.b_emerg * g1):
                    ld = (E, 0.0)
                    x1, v1, code = safe_update(x, v, a_tot, p.dt, ld, p.veh_length, p.b_emerg)
            a_m = count_safety(p, s, x, v, ld, v1, code, capped(p, x, v, accels.cmd[i]))
            if eval_window and in_control(p, x):
                evaluated.append(accumulate(p, s, i, x, v, x1, v1, a_m, accels.raw[i]))
            s.x[i], s.v[i], s.a[i] = x1, v1, a_m
            if p.segmented:
                # stopped with its front within one length of its lane's end: waiting for a gap
                waits = E < math.inf and v1 < 0.1 and E - (x1 + p.veh_length) <= p.veh_length
                s.wait[i] = s.wait[i] + p.dt if waits else 0.0
                if waits and eval_window:
                    s.acc[ACC.LANE_END_WAITS] += 1.0
    return evaluated


def paper_metrics(p, s, step, evaluated):
    """The paper's |accel| (a mean over the step's evaluated vehicles, summed over steps) and its
    per-vehicle 50 m fuel segments (docs/model.md section 7)."""
    s.acc[ACC.EVAL_STEPS] += 1.0
    s.acc[ACC.SUM_STEP_A_PAPER] += sum(e[1] for e in evaluated) / len(evaluated)
    for i, _, d, g_rav4, g_paper in evaluated:
        s.seg[i] += (d, g_rav4, g_paper)
        if s.seg[i, 0] >= 50.0:
            if step >= p.half_step:
                for grams, gal_per_g, col in ((s.seg[i, 1], p.gal_rav4, ACC.SEG_MPG_RAV4),
                                              (s.seg[i, 2], p.gal_paper, ACC.SEG_MPG_PAPER)):
                    value = 50.0 / (1609.344 * (1e-6 + grams * gal_per_g))
                    if value < 100.0:
                        s.acc[col] += value
                        s.acc[col + 1] += 1.0
            s.seg[i] = 0.0


def exits(p, s, eval_window):
    """Phase 5: exits past the downstream end; freed slots go on the stack lane by lane (docs/model.md section 4)."""
    for l in range(s.n_lanes):
        gone = [i for i in lane_order(s.x, s.lane, s.active, l) if s.x[i] > p.length]
        for i in gone:
            s.active[i] = False
            s.is_av[i] = False
            s.free.append(i)
        s.acc[ACC.EXITED] += len(gone)
        if eval_window:
            s.acc[ACC.EXITS] += len(gone)


def inflow(p, s, step, av_mode):
    """Phase 5: arrivals queue per lane; at most one insertion per lane and step (docs/model.md section 4)."""
    headway = 3600.0 / p.rate
    t_next = (step + 1) * p.dt
    avs = av_mode and step + 1 > p.warmup_steps
    for l in range(s.n_lanes):
        while s.next_arrival[l] <= t_next:
            s.waiting[l] += 1
            s.next_arrival[l] += exponential(s.rng, headway) if p.poisson else headway
        if s.waiting[l] == 0 or not s.free:
            continue
        o = lane_order(s.x, s.lane, s.active, l)
        if o:
            tail = o[-1]
            gap = s.x[tail] - p.veh_length
            if gap <= 0.0 or human(p, 0.0, p.depart_speed, (s.v[tail], gap)) < -p.b:
                continue
        enter(p, s, l, 0.0, p.depart_speed, avs)


def inflow_segments(p, s, step, av_mode):
    """Phase 5 on a road of segments (docs/model.md section 4): every lane with an inflow (the first
    segment's lanes at inflow.rate from x = 0, an on-ramp's added lane at its RAMP rate from its start
    S) queues its arrivals, lanes ascending, and inserts at most one vehicle a step, at its entry and
    inflow.depart_speed (ramp: inflow.ramp_speed), if the newcomer's noise-free human acceleration behind
    the last vehicle of the interval it enters is at least -idm.b (no vehicle there: always)."""
    t_next = (step + 1) * p.dt
    avs = av_mode and step + 1 > p.warmup_steps
    for l in range(s.n_lanes):
        rate, x_in = p.inflows[l]
        if not rate > 0.0:
            continue
        headway = 3600.0 / rate
        while s.next_arrival[l] <= t_next:
            s.waiting[l] += 1
            s.next_arrival[l] += exponential(s.rng, headway) if p.poisson else headway
        if s.waiting[l] == 0 or not s.free:
            continue
        v_in = p.depart_speed if x_in == 0.0 else p.ramp_speed
        S, E = stretch(p, l, x_in)
        there = [q for q in lane_order(s.x, s.lane, s.active, l) if S <= s.x[q] < E]
        if there:
            tail = there[-1]
            gap = s.x[tail] - p.veh_length - x_in
            if gap <= 0.0 or human(p, x_in, v_in, (s.v[tail], gap)) < -p.b:
                continue
        enter(p, s, l, x_in, v_in, avs)


def enter(p, s, l, x_in, v_in, avs):
    """A vehicle from lane l's queue takes the top of the free stack at x_in, speed v_in; an AV whenever
    the lane's credit reaches 1 (avs: the evaluation window has begun)."""
    i = s.free.pop()
    s.x[i], s.v[i], s.a[i] = x_in, v_in, 0.0
    s.lane[i] = l
    s.active[i] = True
    new_av = False
    if avs:
        s.av_credit[l] += p.penetration
        if s.av_credit[l] >= 1.0 - AV_CREDIT_EPS:
            s.av_credit[l] -= 1.0
            new_av = True
    s.is_av[i] = new_av
    s.vid[i] = int(s.acc[ACC.ENTERED])
    s.seg[i] = 0.0
    s.wait[i] = 0.0
    s.waiting[l] -= 1
    s.acc[ACC.ENTERED] += 1.0


def reference_step(P, state):
    """One step of one scenario, phase by phase. P: its packed parameter row; state: a RefState (not modified)."""
    p = _Par(P)
    s = state.copy()
    step = s.step
    eval_window = step >= p.warmup_steps
    av_mode = p.ctrl != Controller.IDM and p.penetration > 0.0
    if p.ctrl == Controller.POLICY and (av_mode or s.is_av.any()):
        raise NotImplementedError("the reference step does not evaluate learned policies")
    if step == p.warmup_steps and av_mode:
        place_avs(p, s)
    orders = lane_orders(s)
    named = cooperation(p, s, orders) if p.segmented else {}
    accels = accelerations(p, s, orders, named)
    if p.lc_on > 0.0:
        proposals = (lane_change_proposals_geo(p, s, orders, accels.cmd, named) if p.segmented
                     else lane_change_proposals(p, s, orders, accels.cmd))
        apply_lane_changes(p, s, orders, proposals, accels, eval_window)
    evaluated = move(p, s, accels, eval_window)
    if evaluated:
        paper_metrics(p, s, step, evaluated)
    if not p.ring:
        exits(p, s, eval_window)
        if p.segmented:
            inflow_segments(p, s, step, av_mode)
        elif p.rate > 0.0:
            inflow(p, s, step, av_mode)
    s.step = step + 1
    return s


def reference_run(P, state, n_steps):
    """n_steps reference steps; returns the list of states after each step."""
    out = []
    for _ in range(n_steps):
        state = reference_step(P, state)
        out.append(state)
    return out
