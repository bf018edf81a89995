"""Slow, obviously correct reference for one simulation step of one scenario (the test oracle).

Written from docs/model.md and the documented semantics of `microsim.kernels`, not from the
kernels' data structures: leaders and followers come from sorting the active vehicles of
each lane by position afresh at every phase, the free stack is a Python list, the models
(IDM, posted-limit cap, Follower Stopper, MOBIL, ballistic update with its safety bound, the
fuel polynomials) are spelled out below in plain Python, and the fuel coefficients are copied
from the table of docs/model.md section 7 rather than imported. Only the scalar random draws of
`microsim.rng` are shared, so that the reference consumes the same stream in the same order:

    1. at the warm-up step (AV mode only): one uniform per lane, lanes ascending (AV offsets)
    2. one normal per noisy vehicle, in lane order (lanes ascending, front vehicle first)
    3. one uniform per human who might reconsider its lane (only if frequency*dt < 1),
       lanes ascending, front vehicle first
    4. inflow: one exponential per arrival (Poisson headways only), lanes ascending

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

Not covered: the learned-policy controller (refused below) and the AV observation history and
data collection (State.hist, hist_n), which never feed back into the dynamics of the others.

Usage::

    ref = from_state(state, b)                 # copies row b of a microsim.state.State
    ref = reference_step(P[b], ref)            # returns a new RefState, `ref` is untouched
"""
import math
from dataclasses import dataclass, replace

import numpy as np

from controllers.follower_stopper import NO_LEADER_GAP
from controllers.idm import GAP_FLOOR
from microsim import accumulators as ACC
from microsim import params as PP
from microsim.modes import Controller, Headways, LimitModel, RoadKind
from microsim.kernels.boundaries import AV_CREDIT_EPS
from microsim.rng import exponential, normal, uniform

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
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    lane: np.ndarray
    active: np.ndarray
    is_av: np.ndarray
    free: list
    rng: np.ndarray
    step: int
    next_arrival: np.ndarray
    waiting: np.ndarray
    av_credit: np.ndarray
    acc: np.ndarray
    seg: np.ndarray  # (N, 3) open fuel segment per slot: distance [m], fuel rav4 [g], fuel paper-code [g]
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
        free=[int(s) for s in st.free[b, :int(st.n_free[b])]], rng=st.rng[b].copy(), step=int(st.step[b]),
        next_arrival=st.next_arrival[b].astype(np.float64).copy(), waiting=st.waiting[b].astype(np.int64).copy(),
        av_credit=st.av_credit[b].astype(np.float64).copy(), acc=st.acc[b].astype(np.float64).copy(),
        seg=st.seg[b].astype(np.float64).copy(),
    )


def lane_order(x, lane, active, l):
    """Active slots of lane l sorted front (largest x) first; ties by slot index."""
    idx = np.flatnonzero(active & (lane == l))
    return [int(i) for i in idx[np.lexsort((idx, -x[idx]))]]


# ---- models ----------------------------------------------------------------------------------

class _Par:
    """Named view of one packed parameter row (microsim.params)."""

    def __init__(self, P):
        names = getattr(PP, "NAMES", None) or PP._NAMES  # column names, in row order
        for k, name in enumerate(names):
            setattr(self, name.lower(), float(P[k]))
        self.ring = int(self.road_kind) == RoadKind.RING
        self.ctrl = Controller(int(self.controller))
        self.poisson = int(self.headways) == Headways.POISSON
        self.limit_cap = int(self.limit_model) == LimitModel.CAP
        self.warmup_steps = int(self.warmup_steps)


def idm(p, v, v_lead, gap, v0):
    """a*[1 - (v/v0)^delta - (s*/s)^2], s* = s0 + max(0, v T + v (v - v_l) / (2 sqrt(a b))); s floored."""
    s = max(gap, GAP_FLOOR)
    s_star = p.s0 + max(0.0, v * p.t + v * (v - v_lead) / (2.0 * math.sqrt(p.a * p.b)))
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
    return p.end_speed if x >= p.slow_start else p.speed_limit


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
    if vs > 0.0:
        return x + (v + vs) * dt / 2.0, vs, 1
    if G >= v * dt / 2.0:
        return x + v * dt / 2.0, 0.0, 1
    if G >= 0.0:
        return x + G, 0.0, (1 if v * v <= 2.0 * b_e * G + 1e-9 * v * v else 2)  # integrate.HARD_STOP_RTOL
    return x, 0.0, 3


# ---- the step --------------------------------------------------------------------------------

def reference_step(P, state):
    """Advance one scenario by one step. P: its packed parameter row; state: a RefState (not modified)."""
    p = _Par(P)
    s = state.copy()
    L = s.n_lanes
    N = len(s.x)
    step = s.step
    eval_window = step >= p.warmup_steps
    av_mode = p.ctrl != Controller.IDM and p.pen > 0.0
    if p.ctrl == Controller.POLICY and (av_mode or s.is_av.any()):
        raise NotImplementedError("the reference step does not evaluate learned policies")
    rng = s.rng

    # 0. end of warm-up: every (1/p)-th vehicle upstream of the slow segment becomes an AV
    if step == p.warmup_steps and av_mode:
        for l in range(L):
            credit = uniform(rng)
            for i in lane_order(s.x, s.lane, s.active, l):
                if s.x[i] >= p.slow_start:
                    continue
                credit += p.pen
                if credit >= 1.0 - AV_CREDIT_EPS:
                    credit -= 1.0
                    s.is_av[i] = True
            s.av_credit[l] = credit

    # 1. lanes, sorted afresh
    orders = [lane_order(s.x, s.lane, s.active, l) for l in range(L)]

    def leader_of(order, k, x, v):
        """(x_lead incl. lap offset, v_lead) of the vehicle at rank k, or None."""
        if k > 0:
            j = order[k - 1]
            return x[j], v[j]
        if p.ring:
            j = order[-1]
            return x[j] + p.length, v[j]
        return None

    def pos(i):
        return s.x[i] % p.length if p.ring else s.x[i]

    def controlled(i):
        return bool(s.is_av[i]) and p.ctrl_start <= pos(i) < p.ctrl_end

    # 2. accelerations
    sig = p.noise * math.sqrt(p.dt)
    noise = np.zeros(N)
    a_cmd = np.zeros(N)
    a_tot = np.zeros(N)
    a_raw = np.zeros(N)
    for l in range(L):
        o = orders[l]
        for k, i in enumerate(o):
            if sig > 0.0 and not controlled(i):  # one normal per noisy vehicle, in lane order, front first
                noise[i] = sig * normal(rng)
            ld = leader_of(o, k, s.x, s.v)
            leader = None if ld is None else (ld[1], ld[0] - p.len - s.x[i])
            if controlled(i):
                a_raw[i], a_cmd[i] = av(p, pos(i), s.v[i], leader)
            else:
                a_raw[i], a_cmd[i] = human_raw(p, pos(i), s.v[i], leader), human(p, pos(i), s.v[i], leader)
            a_tot[i] = clip(p, a_cmd[i] + noise[i])

    # 3. lane changes (open multi-lane roads): proposals from the snapshot, first claim of a gap wins
    lc_on = p.lc_on > 0.0
    if lc_on:
        x, v = s.x, s.v

        def accel_behind(f, lead):
            if lead is None:
                return human(p, x[f], v[f], None)
            return human(p, x[f], v[f], (v[lead], x[lead] - p.len - x[f]))

        def nl_of(i, tl):
            ahead = [q for q in orders[tl] if x[q] > x[i]]
            return min(ahead, key=lambda q: x[q]) if ahead else None

        def mobil(l, k, tl):
            o, ot = orders[l], orders[tl]
            i = o[k]
            ahead = [q for q in ot if x[q] > x[i]]
            behind = [q for q in ot if x[q] <= x[i]]
            j = len(ahead)
            nl = min(ahead, key=lambda q: x[q]) if ahead else None
            nf = max(behind, key=lambda q: x[q]) if behind else None
            if nl is not None and x[nl] - p.len - x[i] <= 0.0:
                return -np.inf, j, None, 0.0
            if nf is not None and x[i] - p.len - x[nf] <= 0.0:
                return -np.inf, j, None, 0.0
            a_new = accel_behind(i, nl)
            if a_new < -p.lc_bsafe:
                return -np.inf, j, None, 0.0
            d_n = 0.0
            if nf is not None:
                a_n_new = accel_behind(nf, i)
                if a_n_new < -p.lc_bsafe:
                    return -np.inf, j, None, 0.0
                d_n = a_n_new - accel_behind(nf, nl)
            d_o = 0.0
            if k + 1 < len(o):
                of = o[k + 1]
                ol = o[k - 1] if k > 0 else None
                d_o = accel_behind(of, ol) - accel_behind(of, i)
            incentive = (a_new - a_cmd[i]) + p.lc_polite * (d_n + d_o)
            threshold = p.lc_thresh + (p.lc_bias if tl > l else -p.lc_bias)
            return incentive - threshold, j, nf, a_new

        p_look = p.lc_freq * p.dt
        proposals = []
        for l in range(L):
            for k, i in enumerate(orders[l]):
                if s.is_av[i]:
                    continue
                if p_look < 1.0 and uniform(rng) >= p_look:
                    continue
                best = None
                for tl in (l - 1, l + 1):  # right first: it wins a tie
                    if 0 <= tl < L:
                        margin, j, nf, a_new = mobil(l, k, tl)
                        if margin > (0.0 if best is None else best[0]):
                            best = (margin, tl, j, nf, a_new)
                if best is not None:
                    proposals.append((i, best[1], best[2], best[3], best[4]))
        claimed, pinned, moved = set(), set(), set()
        accepted = []
        for i, tl, j, nf, a_new in proposals:
            # a gap once; the new follower a check relied on stays; a change whose new follower left is refused
            if (tl, j) in claimed or i in pinned or (nf is not None and nf in moved):
                if eval_window:
                    s.acc[ACC.LC_CONFLICTS] += 1.0
                continue
            claimed.add((tl, j))
            moved.add(i)
            if nf is not None:
                pinned.add(nf)
            accepted.append((i, tl, a_new, nl_of(i, tl)))
        for i, tl, a_new, nl in accepted:
            s.lane[i] = tl
            a_cmd[i] = a_new
            a_raw[i] = human_raw(p, x[i], v[i], None if nl is None else (v[nl], x[nl] - p.len - x[i]))
            a_tot[i] = clip(p, a_new + noise[i])
        if eval_window:
            s.acc[ACC.LANE_CHANGES] += len(accepted)

    def pos_of(x):
        return x % p.length if p.ring else x

    # 4. safety bound + ballistic integration, front to back, with the accumulators
    orders = [lane_order(s.x, s.lane, s.active, l) for l in range(L)]
    x0, v0 = s.x.copy(), s.v.copy()
    evaluated = []  # (slot, |raw|, distance, fuel rav4, fuel paper-code) of this step's evaluated vehicles
    for l in range(L):
        o = orders[l]
        s.acc[ACC.VEH_UPDATES] += len(o)
        for k, i in enumerate(o):
            if k > 0:
                ld = (s.x[o[k - 1]], s.v[o[k - 1]])       # already integrated
            elif p.ring:
                ld = (x0[o[-1]] + p.length, v0[o[-1]])    # not yet integrated: its state before the step
            else:
                ld = None
            x, v = x0[i], v0[i]
            # limit_model "cap": the hard cap after the noise, then the vehicle bounds again
            a_t = clip(p, hard_cap(p, pos_of(x), v, a_tot[i]))
            x1, v1, code = safe_update(x, v, a_t, p.dt, ld, p.len, p.b_emerg)
            a_m = clip(p, hard_cap(p, pos_of(x), v, a_cmd[i]))
            if code in (1, 2) and ld is not None and 0.0 <= ld[0] - p.len - x < v * p.dt / 2.0:
                G = ld[0] - p.len - x
                if abs(v * v - 2.0 * p.b_emerg * G) <= HARD_STOP_TIE_RTOL * v * v:
                    s.hard_stop_ties += 1
            if code > 0:
                s.acc[ACC.SAFETY] += 1.0
                a_m = min(a_m, (v1 - v) / p.dt)
                if code == 2:
                    s.acc[ACC.HARD_STOPS] += 1.0
                elif code == 3:
                    s.acc[ACC.COLLISIONS] += 1.0
            if eval_window and p.ctrl_start <= (x % p.length if p.ring else x) < p.ctrl_end:
                is_av = bool(s.is_av[i])
                s.acc[ACC.VEH_STEPS] += 1.0
                s.acc[ACC.AV_STEPS] += float(is_av)
                s.acc[ACC.SUM_V] += v
                s.acc[ACC.SUM_V2] += v * v
                s.acc[ACC.DIST] += x1 - x
                s.acc[ACC.SUM_ABS_A] += abs(a_m)
                s.acc[ACC.SUM_ABS_A_REAL] += abs((v1 - v) / p.dt)
                fuel = []
                for col, human_model, av_model in FUEL_SETUPS:
                    fuel.append(fuel_rate(av_model if is_av else human_model, v, a_m) * p.dt)
                    s.acc[col] += fuel[-1]
                if p.approach_start <= x:
                    s.acc[ACC.N_APPROACH] += 1.0
                    s.acc[ACC.SUM_V_APPROACH] += v
                evaluated.append((i, abs(a_raw[i]), x1 - x, fuel[0], fuel[1]))
            s.x[i], s.v[i], s.a[i] = x1, v1, a_m
    if evaluated:
        paper_metrics(p, s, step, evaluated)

    if p.ring:
        s.step = step + 1
        return s

    # 5a. exits at the downstream end; freed slots pushed lane by lane, front first
    for l in range(L):
        gone = [i for i in lane_order(s.x, s.lane, s.active, l) if s.x[i] > p.length]
        for i in gone:
            s.active[i] = False
            s.is_av[i] = False
            s.free.append(i)
        s.acc[ACC.EXITED] += len(gone)
        if eval_window:
            s.acc[ACC.EXITS] += len(gone)

    # 5b. inflow: arrivals up to the end of this step queue up; at most one insertion per lane
    if p.rate > 0.0:
        headway = 3600.0 / p.rate
        t_next = (step + 1) * p.dt
        avs = av_mode and step + 1 > p.warmup_steps
        for l in range(L):
            while s.next_arrival[l] <= t_next:
                s.waiting[l] += 1
                s.next_arrival[l] += exponential(rng, headway) if p.poisson else headway
            if s.waiting[l] == 0 or not s.free:
                continue
            o = lane_order(s.x, s.lane, s.active, l)
            if o:
                tail = o[-1]
                gap = s.x[tail] - p.len
                if gap <= 0.0 or human(p, 0.0, p.depart_speed, (s.v[tail], gap)) < -p.b:
                    continue
            i = s.free.pop()
            s.x[i], s.v[i], s.a[i] = 0.0, p.depart_speed, 0.0
            s.lane[i] = l
            s.active[i] = True
            new_av = False
            if avs:
                s.av_credit[l] += p.pen
                if s.av_credit[l] >= 1.0 - AV_CREDIT_EPS:
                    s.av_credit[l] -= 1.0
                    new_av = True
            s.is_av[i] = new_av
            s.seg[i] = 0.0
            s.waiting[l] -= 1
            s.acc[ACC.ENTERED] += 1.0

    s.step = step + 1
    return s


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


def reference_run(P, state, n_steps):
    """n_steps reference steps; returns the list of states after each step."""
    out = []
    for _ in range(n_steps):
        state = reference_step(P, state)
        out.append(state)
    return out
