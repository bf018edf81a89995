"""Accelerations: IDM humans under the posted limits, and AV controllers by kind."""
import math

import numba as nb

from controllers.follower_stopper import NO_LEADER_GAP, fs_command_speed, track_speed
from controllers.idm import idm_accel, idm_free_accel
from microsim.params import (A, A_MAX, A_MIN, B, CTRL, CTRL_EXPERT, CTRL_FS, DELTA, DT, END_SPEED, FS_AMAX, FS_C,
                             FS_D1, FS_D2, FS_D3, FS_DX10, FS_DX20, FS_DX30, FS_U, S0, SLOW_START, SPEED_LIMIT, T, V0)


@nb.njit(cache=True)
def limit_cap(P, b, x, v, acc):
    """Apply the posted limits to an acceleration: approaching the slow segment a driver never
    exceeds sqrt(u^2 + 2*b*d) at distance d before it, so it slows at about b, not at its first metre."""
    d = P[b, SLOW_START] - x
    if d > 0.0 and d < 1e12:
        u = P[b, END_SPEED]
        v_cap = math.sqrt(u * u + 2.0 * P[b, B] * d)
        acc = min(acc, (v_cap - v) / P[b, DT])
    return acc


@nb.njit(cache=True)
def desired_speed(P, b, x):
    """IDM v0 under the local speed limit [m/s]."""
    lim = P[b, END_SPEED] if x >= P[b, SLOW_START] else P[b, SPEED_LIMIT]
    return min(P[b, V0], lim)


@nb.njit(cache=True)
def clip_accel(P, b, acc):
    return min(max(acc, P[b, A_MIN]), P[b, A_MAX])


@nb.njit(cache=True)
def human_accel(P, b, x, v, has_leader, v_lead, gap):
    """Noise-free commanded human acceleration: IDM, posted limits, vehicle bounds [m/s^2]."""
    v0 = desired_speed(P, b, x)
    if has_leader:
        acc = idm_accel(v, v_lead, gap, v0, P[b, T], P[b, A], P[b, B], P[b, DELTA], P[b, S0])
    else:
        acc = idm_free_accel(v, v0, P[b, A], P[b, DELTA])
    return clip_accel(P, b, limit_cap(P, b, x, v, acc))


@nb.njit(cache=True)
def av_accel(P, b, x, v, has_leader, v_lead, gap):
    """Commanded AV acceleration inside the control range, by controller kind [m/s^2]."""
    kind = int(P[b, CTRL])
    if kind == CTRL_FS or kind == CTRL_EXPERT:
        u = P[b, END_SPEED] if kind == CTRL_EXPERT else P[b, FS_U]
        if not has_leader:
            v_lead, gap = v, NO_LEADER_GAP
        v_cmd = fs_command_speed(gap, v, v_lead, u, P[b, FS_C], P[b, FS_DX10], P[b, FS_DX20], P[b, FS_DX30],
                                 P[b, FS_D1], P[b, FS_D2], P[b, FS_D3])
        # the gap-recovery term is unbounded; keep the command within the road's limit
        v_cmd = min(v_cmd, P[b, SPEED_LIMIT])
        acc = track_speed(v_cmd, v, P[b, DT], P[b, FS_AMAX])
        return clip_accel(P, b, limit_cap(P, b, x, v, acc))
    return human_accel(P, b, x, v, has_leader, v_lead, gap)
