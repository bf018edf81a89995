"""Open-road boundaries: exits at the downstream end, inflow arrivals and insertion, AV placement."""
import numba as nb

from microsim import accumulators as ACC
from microsim.kernels.lanes import drop_front
from microsim.kernels.longitudinal import human_accel
from microsim.params import (B, CTRL, CTRL_IDM, DEPART_SPEED, DT, LENGTH, LEN, PEN, POISSON, RATE, SLOW_START,
                             WARMUP_STEPS)
from microsim.rng import exponential, uniform

AV_CREDIT_EPS = 1e-9  # [-] so that n vehicles at share 1/n give exactly one AV despite rounding


@nb.njit(cache=True)
def av_mode(P, b):
    return int(P[b, CTRL]) != CTRL_IDM and P[b, PEN] > 0.0


@nb.njit(cache=True)
def place_avs(P, b, st, n_lanes):
    """End of warm-up: in each lane, every (1/p)-th vehicle upstream of the slow segment becomes an AV,
    counted front to back from a random offset; the same per-lane credit then drives the inflow."""
    rs = st.rng[b]
    pen = P[b, PEN]
    for l in range(n_lanes):
        credit = uniform(rs)
        for k in range(st.count[b, l]):
            i = st.order[b, l, k]
            if st.x[b, i] >= P[b, SLOW_START]:
                continue
            credit += pen
            if credit >= 1.0 - AV_CREDIT_EPS:
                credit -= 1.0
                st.is_av[b, i] = True
        st.av_credit[b, l] = credit


@nb.njit(cache=True)
def exits(P, b, st, n_lanes, eval_window):
    """Vehicles past the downstream end leave; their slots return to the free stack."""
    for l in range(n_lanes):
        n = st.count[b, l]
        m = 0
        while m < n and st.x[b, st.order[b, l, m]] > P[b, LENGTH]:
            i = st.order[b, l, m]
            st.active[b, i] = False
            st.is_av[b, i] = False
            st.free[b, st.n_free[b]] = i
            st.n_free[b] += 1
            m += 1
        if m > 0:
            st.count[b, l] = drop_front(st.order[b, l], n, m)
            st.acc[b, ACC.EXITED] += m
            if eval_window:
                st.acc[b, ACC.EXITS] += m


@nb.njit(cache=True)
def insertion_safe(P, b, st, l, v_in):
    """Entering at v_in is safe if the newcomer's IDM acceleration behind the lane's last vehicle
    is no harsher than the comfortable deceleration b."""
    n = st.count[b, l]
    if n == 0:
        return True
    tail = st.order[b, l, n - 1]
    gap = st.x[b, tail] - P[b, LEN]
    if gap <= 0.0:
        return False
    return human_accel(P, b, 0.0, v_in, True, st.v[b, tail], gap) >= -P[b, B]


@nb.njit(cache=True)
def inflow(P, b, st, n_lanes, t_next, eval_window):
    """Arrivals up to time t_next join per-lane queues; each lane inserts at most one vehicle per step."""
    rate = P[b, RATE]
    if rate <= 0.0:
        return
    headway = 3600.0 / rate
    rs = st.rng[b]
    v_in = P[b, DEPART_SPEED]
    avs = av_mode(P, b) and st.step[b] + 1 > P[b, WARMUP_STEPS]
    for l in range(n_lanes):
        while st.next_arrival[b, l] <= t_next:
            st.waiting[b, l] += 1
            st.next_arrival[b, l] += exponential(rs, headway) if P[b, POISSON] > 0.0 else headway
        if st.waiting[b, l] == 0 or st.n_free[b] == 0 or not insertion_safe(P, b, st, l, v_in):
            continue
        st.n_free[b] -= 1
        i = st.free[b, st.n_free[b]]
        st.x[b, i], st.v[b, i], st.a[b, i] = 0.0, v_in, 0.0
        st.lane[b, i] = l
        st.active[b, i] = True
        is_av = False
        if avs:
            st.av_credit[b, l] += P[b, PEN]
            if st.av_credit[b, l] >= 1.0 - AV_CREDIT_EPS:
                st.av_credit[b, l] -= 1.0
                is_av = True
        st.is_av[b, i] = is_av
        st.order[b, l, st.count[b, l]] = i
        st.count[b, l] += 1
        st.waiting[b, l] -= 1
        st.acc[b, ACC.ENTERED] += 1
