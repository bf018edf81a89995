"""Accelerations: IDM humans under the posted limits, and AV controllers by kind."""
import math

import numpy as np

from controllers.follower_stopper import NO_LEADER_GAP, fs_command_speed, track_speed
from controllers.idm import idm_free_accel, idm_interaction
from controllers.kernel import kernel
from microsim.params import CTRL_EXPERT, CTRL_FS


@kernel
def cap_accel(p, x, v):
    """Upper bound on acceleration from the posted limits: approaching the slow segment a driver
    never exceeds sqrt(u^2 + 2*b*d) at distance d before it, so it slows at about b rather than
    braking hard at its first metre. +inf where no limit lies ahead [m/s^2]."""
    d = p.SLOW_START - x
    if d > 0.0 and d < 1e12:
        u = p.END_SPEED
        return (math.sqrt(u * u + 2.0 * p.B * d) - v) / p.DT
    return np.inf


@kernel
def desired_speed(p, x):
    """IDM v0 under the local speed limit [m/s]."""
    lim = p.END_SPEED if x >= p.SLOW_START else p.SPEED_LIMIT
    return min(p.V0, lim)


@kernel
def clip_accel(p, acc):
    return min(max(acc, p.A_MIN), p.A_MAX)


@kernel
def free_accel(p, x, v):
    """IDM free-road term under the local speed limit [m/s^2]."""
    return idm_free_accel(v, desired_speed(p, x), p.A, p.DELTA)


@kernel
def human_accel_parts(p, v, free, cap, has_leader, v_lead, gap):
    """Noise-free commanded human acceleration from a vehicle's free term and limit cap:
    IDM, posted limits, vehicle bounds [m/s^2]. MOBIL reuses the two parts for each candidate leader."""
    acc = free
    if has_leader:
        acc = free - idm_interaction(v, v_lead, gap, p.T, p.A, p.B, p.S0)
    return clip_accel(p, min(acc, cap))


@kernel
def human_accel(p, x, v, has_leader, v_lead, gap):
    """Noise-free commanded human acceleration at position x [m/s^2]."""
    return human_accel_parts(p, v, free_accel(p, x, v), cap_accel(p, x, v), has_leader, v_lead, gap)


@kernel
def fs_accel(p, u, x, v, has_leader, v_lead, gap):
    """Follower Stopper with desired speed u through its lower-level control, posted limits and bounds [m/s^2]."""
    if not has_leader:
        v_lead, gap = v, NO_LEADER_GAP
    v_cmd = fs_command_speed(gap, v, v_lead, u, p.FS_C, p.FS_DX10, p.FS_DX20, p.FS_DX30, p.FS_D1, p.FS_D2, p.FS_D3)
    # the gap-recovery term is unbounded; keep the command within the road's limit
    v_cmd = min(v_cmd, p.SPEED_LIMIT)
    return bounded_av_accel(p, x, v, track_speed(v_cmd, v, p.DT, p.FS_AMAX))


@kernel
def bounded_av_accel(p, x, v, acc):
    """An AV command through the lower-level bound a_max, the posted limits and the vehicle bounds [m/s^2]."""
    acc = min(max(acc, -p.FS_AMAX), p.FS_AMAX)
    return clip_accel(p, min(acc, cap_accel(p, x, v)))


@kernel
def expert_accel(p, x, v, has_leader, v_lead, gap):
    """The non-local expert: the Follower Stopper with U = the scenario's end speed [m/s^2]."""
    return fs_accel(p, p.END_SPEED, x, v, has_leader, v_lead, gap)


@kernel
def av_accel(p, x, v, has_leader, v_lead, gap):
    """Commanded acceleration of a model-based AV inside the control range, by controller kind [m/s^2]."""
    kind = int(p.CTRL)
    if kind == CTRL_EXPERT:
        return expert_accel(p, x, v, has_leader, v_lead, gap)
    if kind == CTRL_FS:
        return fs_accel(p, p.FS_U, x, v, has_leader, v_lead, gap)
    return human_accel(p, x, v, has_leader, v_lead, gap)
