"""Accelerations: IDM humans under the posted limits, and AV controllers by kind (docs/model.md sections 1, 4, 5).

Each command exists in two forms: the raw one (IDM's value for humans, the Follower Stopper's
output after its own +-a_max clip for AVs), which the paper's |accel| metric reads, and the
bounded one, after the approach rule and the vehicle bounds. The hard speed cap of
`road.limit_model = cap` comes last, after the noise (`limit_cap`, applied in the step), as
Flow's `obey_speed_limit` was.
"""
import math

import numpy as np

from controllers.follower_stopper import NO_LEADER_GAP, fs_command_speed, track_speed
from controllers.idm import idm_free_accel, idm_interaction
from microsim.jit_cache import kernel
from microsim.params import CTRL_EXPERT, CTRL_FS


@kernel
def posted_limit(p, x):
    """The speed limit at position x [m/s]."""
    return p.END_SPEED if x >= p.SLOW_START else p.SPEED_LIMIT


@kernel
def cap_accel(p, x, v):
    """The approach rule (road.approach): approaching the slow segment a driver never exceeds
    sqrt(u^2 + 2*b*d) at distance d before it, so it slows at about b rather than braking hard
    at its first metre. +inf where no limit lies ahead or the rule is off [m/s^2]."""
    d = p.SLOW_START - x
    if p.APPROACH > 0.0 and d > 0.0 and d < 1e12:
        u = p.END_SPEED
        return (math.sqrt(u * u + 2.0 * p.B * d) - v) / p.DT
    return np.inf


@kernel
def limit_cap(p, x, v):
    """The hard cap of road.limit_model = cap: the largest acceleration that ends the step at
    the limit of the vehicle's position, (limit - v)/dt; +inf under "desired" [m/s^2]."""
    if p.LIMIT_CAP > 0.0:
        return (posted_limit(p, x) - v) / p.DT
    return np.inf


@kernel
def desired_speed(p, x):
    """IDM v0: kept everywhere under "cap", lowered to the local limit under "desired" [m/s]."""
    if p.LIMIT_CAP > 0.0:
        return p.V0
    return min(p.V0, posted_limit(p, x))


@kernel
def clip_accel(p, acc):
    return min(max(acc, p.A_MIN), p.A_MAX)


@kernel
def free_accel(p, x, v):
    """IDM free-road term with the v0 of the limit model [m/s^2]."""
    return idm_free_accel(v, desired_speed(p, x), p.A, p.DELTA)


@kernel
def human_raw(p, v, free, has_leader, v_lead, gap):
    """The raw IDM acceleration from a vehicle's free term [m/s^2]."""
    if has_leader:
        return free - idm_interaction(v, v_lead, gap, p.T, p.A, p.B, p.S0)
    return free


@kernel
def bound_human(p, raw, cap):
    """A human's raw command under the approach rule and the vehicle bounds [m/s^2]."""
    return clip_accel(p, min(raw, cap))


@kernel
def human_accel_parts(p, v, free, cap, has_leader, v_lead, gap):
    """Noise-free commanded human acceleration from a vehicle's free term and approach cap:
    IDM, approach rule, vehicle bounds [m/s^2]. MOBIL reuses the two parts for each candidate leader."""
    return bound_human(p, human_raw(p, v, free, has_leader, v_lead, gap), cap)


@kernel
def human_accel(p, x, v, has_leader, v_lead, gap):
    """Noise-free commanded human acceleration at position x [m/s^2]."""
    return human_accel_parts(p, v, free_accel(p, x, v), cap_accel(p, x, v), has_leader, v_lead, gap)


@kernel
def fs_raw(p, u, v, has_leader, v_lead, gap):
    """The Follower Stopper with desired speed u through its lower-level control (+-a_max) [m/s^2]."""
    if not has_leader:
        v_lead, gap = v, NO_LEADER_GAP
    v_cmd = fs_command_speed(gap, v, v_lead, u, p.FS_C, p.FS_DX10, p.FS_DX20, p.FS_DX30, p.FS_D1, p.FS_D2, p.FS_D3)
    # the gap-recovery term is unbounded; keep the command within the road's limit
    v_cmd = min(v_cmd, p.SPEED_LIMIT)
    return track_speed(v_cmd, v, p.DT, p.FS_AMAX)


@kernel
def bounded_av_accel(p, x, v, acc):
    """An AV command through the lower-level bound a_max, the approach rule and the vehicle bounds [m/s^2]."""
    acc = min(max(acc, -p.FS_AMAX), p.FS_AMAX)
    return clip_accel(p, min(acc, cap_accel(p, x, v)))


@kernel
def expert_accel(p, x, v, has_leader, v_lead, gap):
    """The non-local expert: the Follower Stopper with U = the scenario's end speed [m/s^2]."""
    return bounded_av_accel(p, x, v, fs_raw(p, p.END_SPEED, v, has_leader, v_lead, gap))


@kernel
def av_accel(p, x, v, has_leader, v_lead, gap):
    """(raw, bounded) command of a model-based AV inside the control range, by controller kind [m/s^2]."""
    kind = int(p.CTRL)
    if kind == CTRL_EXPERT or kind == CTRL_FS:
        raw = fs_raw(p, p.END_SPEED if kind == CTRL_EXPERT else p.FS_U, v, has_leader, v_lead, gap)
        return raw, bounded_av_accel(p, x, v, raw)
    raw = human_raw(p, v, free_accel(p, x, v), has_leader, v_lead, gap)
    return raw, bound_human(p, raw, cap_accel(p, x, v))
