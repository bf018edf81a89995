"""Lanes that end (docs/model.md section 4, "Road geometry"): where a lane is, its end as a standing
obstacle in the IDM and in the safety bound, and the waits at it.

A road of segments (`road.segments`) packs each lane's intervals [S, E) after the scalars of the
parameter row (microsim/geometry.py); the kernels read them through `geo`, that row's tail. Only the
lanes with an end anywhere (`has_end`) take the passes here, so the straight road and the ring,
whose lanes run from end to end, step exactly as before.
"""
import numpy as np

from microsim.geometry import GEO_IV, GEO_LANE_COLS, GEO_N, GEO_RATE, GEO_START
from microsim.jit_cache import kernel
from microsim.kernels.integrate import safe_step
from microsim.kernels.longitudinal import human_raw

STOPPED = 0.1  # [m/s] below this a vehicle at its lane's end is waiting for a gap


@kernel
def interval(geo, l, x):
    """(S, E) of lane l's interval holding position x, E = +inf where it runs to the road's end;
    (nan, nan) where lane l does not exist at x [m]."""
    c = l * GEO_LANE_COLS
    for j in range(int(geo[c + GEO_N])):
        s, e = geo[c + GEO_IV + 2 * j], geo[c + GEO_IV + 2 * j + 1]
        if s <= x < e:
            return s, e
    return np.nan, np.nan


@kernel
def has_end(geo, l):
    """Lane l ends somewhere before the road's end."""
    c = l * GEO_LANE_COLS
    for j in range(int(geo[c + GEO_N])):
        if geo[c + GEO_IV + 2 * j + 1] < np.inf:
            return True
    return False


@kernel
def full_lane(geo, l):
    """Lane l runs the whole road, one stretch [0, +inf): on it a road of segments is the straight road."""
    c = l * GEO_LANE_COLS
    return int(geo[c + GEO_N]) == 1 and geo[c + GEO_IV] <= 0.0 and geo[c + GEO_IV + 1] == np.inf


@kernel
def inflow_of(geo, l):
    """(rate [veh/h], where it enters [m]) of lane l's inflow; rate 0 where none enters."""
    c = l * GEO_LANE_COLS
    return geo[c + GEO_RATE], geo[c + GEO_START]


@kernel
def fill_ends(geo, l, xs, n, ends):
    """ends[k]: the end E of the interval of lane l that holds vehicle k (+inf: none ahead) [m]."""
    for k in range(n):
        ends[k] = interval(geo, l, xs[k])[1]


@kernel
def raw_under_end(p, v, free, has, v_l, gap, x, e):
    """A human's raw IDM acceleration behind its leader (if any) and its lane's end at e: the smaller
    of the two, the end a standing leader [m/s^2]."""
    r = human_raw(p, v, free, has, v_l, gap)
    if e < np.inf:
        r = min(r, human_raw(p, v, free, True, 0.0, e - p.veh_length - x))
    return r


@kernel
def end_accels(p, xs, vs, n, has0, x0, v0, free, raw, ends):
    """The raw IDM accelerations of a lane with an end (after `lane_passes.human_accels`): a vehicle's
    leader counts only if it is in the same interval (its x below the vehicle's end), and the end
    is a standing leader. Vehicle 0's leader is (x0, v0) if has0."""
    length = p.veh_length
    for k in range(n):
        has, x_l, v_l = (True, xs[k - 1], vs[k - 1]) if k > 0 else (has0, x0, v0)
        has = has and x_l < ends[k]
        raw[k] = raw_under_end(p, vs[k], free[k], has, v_l, x_l - length - xs[k], xs[k], ends[k])


@kernel
def mandatory(p, x, e):
    """A vehicle at x with its lane ending at e is within lc_mand of the end: it must change."""
    return e < np.inf and e - (x + p.veh_length) < p.lc_mand


@kernel
def urgency(p, x, e):
    """u = min(1, max(0, 1 - d/D)) at d = e - (x + length) from the lane's end, D = lc_mand [-]."""
    if not e < np.inf:
        return 0.0
    return min(1.0, max(0.0, 1.0 - (e - (x + p.veh_length)) / p.lc_mand))


@kernel
def settle_ends(p, xs, vs, at, ac, n, has0, x0_pre, x0, v0, xn, vn, am, code, ends):
    """The safety bound of a lane with an end, every vehicle in lane order: first behind its leader
    (if in the same interval, after the leader's step), then, if that step breaks the bound behind
    its lane's end, again behind the end instead (a standing leader at ends[k]). Returns the counts
    of bounded steps, hard stops and collisions, as `lane_passes.settle`."""
    dt, length, b_e = p.dt, p.veh_length, p.b_emerg
    n_safe, n_hard, n_coll = 0, 0, 0
    for k in range(n):
        e = ends[k]
        if k > 0:
            has, x_l, v_l = xs[k - 1] < e, xn[k - 1], vn[k - 1]
        else:
            has, x_l, v_l = has0 and x0_pre < e, x0, v0
        x_new, v_new, c = safe_step(xs[k], vs[k], at[k], dt, has, x_l, v_l, length, b_e)
        if e < np.inf:
            g = e - length - x_new
            if not (g >= 0.0 and v_new * v_new <= 0.0 * 0.0 + 2.0 * b_e * g):
                x_new, v_new, c = safe_step(xs[k], vs[k], at[k], dt, True, e, 0.0, length, b_e)
        xn[k], vn[k] = x_new, v_new
        a_m = ac[k]
        if c > 0:
            n_safe += 1
            a_m = min(a_m, (v_new - vs[k]) / dt)
            n_hard += c == 2
            n_coll += c == 3
        am[k], code[k] = a_m, c
    return n_safe, n_hard, n_coll


@kernel
def waits(p, order_l, n, xn, vn, ends, wait):
    """Each vehicle stopped at its lane's end (front within one length of it, below STOPPED) waits
    dt longer; any other starts again from 0. Returns how many wait this step."""
    length = p.veh_length
    n_wait = 0
    for k in range(n):
        i = np.uint32(order_l[k])
        at_end = ends[k] < np.inf and vn[k] < STOPPED and ends[k] - (xn[k] + length) <= length
        wait[i] = wait[i] + p.dt if at_end else 0.0
        n_wait += at_end
    return n_wait
