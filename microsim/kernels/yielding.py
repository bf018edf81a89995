"""Humans who make room for a vehicle that must leave its lane (docs/model.md section 4, "Road
geometry": cooperation), as SUMO's LC2013 does for a blocked strategic change: without it a
vehicle stopped at a lane's end could wait forever beside a lane that moves fast.

Before the accelerations, every vehicle in the second half of its mandatory zone (urgency
u >= YIELD_URGENCY) names, in each neighbour lane it may change to, the first human wholly behind
it there (its front behind the changer's rear) on the same stretch that has room to slow for it
(more than s0 behind it) or could let it in now (behind it, its noise-free command would be at least
-b_safe, MOBIL's test of a new follower): an AV keeps its controller, and a human closer and too
fast drives on, so the next one behind is named. That follower takes the changer as a
leader too, braking no harder than lane_change.safe_decel for it, the most MOBIL asks of a new
follower: raw = min(raw, max(raw behind the changer, -b_safe)). A follower named by several
changers yields to the nearest ahead of it.
"""
import numpy as np

from microsim.jit_cache import kernel
from microsim.kernels import lane_ends as LE
from microsim.kernels.longitudinal import human_accel, human_raw

YIELD_URGENCY = 0.5  # [-] a changer this urgent (the closer half of lane_change.mandatory_distance) is let in


@kernel
def name_followers(p, geo, x, v, is_av, order, count, n_lanes, yield_x, yield_v):
    """yield_x[i], yield_v[i]: the changer slot i makes room for (position [m], speed [m/s]), +inf where
    none; only slots of the lanes next to a lane that ends are touched, and reset first."""
    length = p.veh_length
    for l in range(n_lanes):  # all resets first: a lane can be next to two lanes that end
        if LE.has_end(geo, l):
            for tl in (l - 1, l + 1):
                if 0 <= tl < n_lanes:
                    for k in range(count[tl]):
                        yield_x[order[tl, k]] = np.inf
    for l in range(n_lanes):
        if not LE.has_end(geo, l):
            continue
        for k in range(count[l]):
            c = order[l, k]
            xc = x[c]
            s_c, e_c = LE.interval(geo, l, xc)
            if not (e_c < np.inf and LE.urgency(p, xc, e_c) >= YIELD_URGENCY):
                continue
            for tl in (l - 1, l + 1):
                if tl < 0 or tl >= n_lanes:
                    continue
                s_t, e_t = LE.interval(geo, tl, xc)
                if not (xc + length < e_t and e_t > e_c):  # the changer may go there (nan fails)
                    continue
                j = 0  # the first vehicle there wholly behind the changer (one alongside it cannot make room)
                while j < count[tl] and x[order[tl, j]] > xc - length:
                    j += 1
                # the first human from there on the same stretch that has room to slow for the changer (more
                # than s0 behind it) or could let it in now (MOBIL's test of a new follower) is named; an AV
                # keeps its controller, and a human closer and too fast drives on: the next one is named
                while j < count[tl] and x[order[tl, j]] >= s_t:
                    f = order[tl, j]
                    g = xc - length - x[f]
                    if not is_av[f] and g > 0.0 and (g > p.s0 or
                                                     human_accel(p, x[f], v[f], True, v[c], g) >= -p.lc_bsafe):
                        if xc < yield_x[f]:  # named by several, it makes room for the nearest ahead of it
                            yield_x[f], yield_v[f] = xc, v[c]
                        break
                    j += 1


@kernel
def make_room(p, order_l, xs, vs, n, free, raw, yield_x, yield_v):
    """The raw accelerations of a lane's vehicles named by a changer: min(raw, max(raw behind it, -b_safe))."""
    length = p.veh_length
    for k in range(n):
        i = np.uint32(order_l[k])
        xc = yield_x[i]
        if xc < np.inf:
            behind = human_raw(p, vs[k], free[k], True, yield_v[i], xc - length - xs[k])
            raw[k] = min(raw[k], max(behind, -p.lc_bsafe))
