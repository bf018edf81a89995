"""Intelligent Driver Model (Treiber, Hennecke, Helbing 2000), docs/model.md section 1."""
import math

from controllers.kernel import kernel

GAP_FLOOR = 0.01  # [m] smallest gap the IDM formula sees; keeps (s*/s)^2 finite at contact


@kernel
def desired_gap(v, v_lead, T, a, b, s0):
    """s* = s0 + max(0, v*T + v*(v - v_lead) / (2*sqrt(a*b))) [m]."""
    return s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))


@kernel
def free_term(v, v0, delta):
    """(v/v0)^delta, with the common delta = 4 done by two squarings (pow is the slow path)."""
    r = v / v0
    if delta == 4.0:
        r2 = r * r
        return r2 * r2
    return r ** delta


@kernel
def idm_free_accel(v, v0, a, delta):
    """IDM with no leader ahead: a*[1 - (v/v0)^delta] [m/s^2]."""
    return a * (1.0 - free_term(v, v0, delta))


@kernel
def idm_interaction(v, v_lead, gap, T, a, b, s0):
    """The braking term a*(s*/s)^2 [m/s^2]; gap is bumper to bumper [m]."""
    ss = desired_gap(v, v_lead, T, a, b, s0) / max(gap, GAP_FLOOR)
    return a * ss * ss


@kernel
def idm_accel(v, v_lead, gap, v0, T, a, b, delta, s0):
    """a_idm = a*[1 - (v/v0)^delta - (s*/s)^2], evaluated as free term minus interaction term [m/s^2].

    Split this way so a caller may cache the free term of a vehicle and reuse it for several
    candidate leaders (MOBIL) with bit-identical results."""
    return idm_free_accel(v, v0, a, delta) - idm_interaction(v, v_lead, gap, T, a, b, s0)


def equilibrium_gap(v, p):
    """s_e(v) = (s0 + v*T) / sqrt(1 - (v/v0)^delta) [m], the gap at which IDM holds speed v; p has
    IDM's fields (microsim.config.IDMParams)."""
    return (p.s0 + v * p.T) / math.sqrt(1.0 - (v / p.v0) ** p.delta)


def equilibrium_speed(gap, p, tol=1e-12):
    """The speed v with s_e(v) = gap, by bisection on [0, v0) [m/s]."""
    if gap <= p.s0:
        return 0.0
    lo, hi = 0.0, p.v0 * (1.0 - 1e-15)
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if equilibrium_gap(mid, p) < gap:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
