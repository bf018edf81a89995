"""Open-road boundaries: exits at the downstream end, inflow arrivals and insertion, AV placement."""

from microsim.jit_cache import kernel
from microsim import accumulators as ACC
from microsim.kernels.lanes import drop_front
from microsim.kernels.longitudinal import human_accel
from microsim.rng import exponential, uniform
from microsim.modes import Controller, Headways

AV_CREDIT_EPS = 1e-9  # [-] so that n vehicles at share 1/n give exactly one AV despite rounding


@kernel
def av_mode(p):
    return int(p.controller) != Controller.IDM and p.penetration > 0.0


@kernel
def place_avs(p, b, st, n_lanes, rs):
    """End of warm-up: in each lane, every (1/p)-th vehicle upstream of the slow segment becomes an AV,
    counted front to back from a random offset; the same per-lane credit then drives the inflow."""
    pen = p.penetration
    for l in range(n_lanes):
        credit = uniform(rs)
        for k in range(st.count[b, l]):
            i = st.order[b, l, k]
            if st.x[b, i] >= p.slow_start:
                continue
            credit += pen
            if credit >= 1.0 - AV_CREDIT_EPS:
                credit -= 1.0
                st.is_av[b, i] = True
                st.hist_n[b, i] = 0
        st.av_credit[b, l] = credit


@kernel
def exits(p, b, st, n_lanes, eval_window):
    """Vehicles past the downstream end leave; their slots return to the free stack."""
    for l in range(n_lanes):
        n = st.count[b, l]
        m = 0
        while m < n and st.x[b, st.order[b, l, m]] > p.length:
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


@kernel
def insertion_safe(p, b, st, l, v_in):
    """Entering at v_in is safe if the newcomer's IDM acceleration behind the lane's last vehicle
    is no harsher than the comfortable deceleration b."""
    n = st.count[b, l]
    if n == 0:
        return True
    tail = st.order[b, l, n - 1]
    gap = st.x[b, tail] - p.veh_length
    if gap <= 0.0:
        return False
    return human_accel(p, 0.0, v_in, True, st.v[b, tail], gap) >= -p.b


@kernel
def inflow(p, b, st, n_lanes, t_next, eval_window, rs):
    """Arrivals up to time t_next join per-lane queues; each lane inserts at most one vehicle per step."""
    rate = p.rate
    if rate <= 0.0:
        return
    headway = 3600.0 / rate
    v_in = p.depart_speed
    avs = av_mode(p) and st.step[b] + 1 > p.warmup_steps
    for l in range(n_lanes):
        while st.next_arrival[b, l] <= t_next:
            st.waiting[b, l] += 1
            st.next_arrival[b, l] += exponential(rs, headway) if int(p.headways) == Headways.POISSON else headway
        if st.waiting[b, l] == 0 or st.n_free[b] == 0 or not insertion_safe(p, b, st, l, v_in):
            continue
        st.n_free[b] -= 1
        i = st.free[b, st.n_free[b]]
        st.x[b, i], st.v[b, i], st.a[b, i] = 0.0, v_in, 0.0
        st.lane[b, i] = l
        st.active[b, i] = True
        st.vid[b, i] = int(st.acc[b, ACC.ENTERED])
        is_av = False
        if avs:
            st.av_credit[b, l] += p.penetration
            if st.av_credit[b, l] >= 1.0 - AV_CREDIT_EPS:
                st.av_credit[b, l] -= 1.0
                is_av = True
        st.is_av[b, i] = is_av
        st.hist_n[b, i] = 0
        st.seg[b, 0, i], st.seg[b, 1, i], st.seg[b, 2, i] = 0.0, 0.0, 0.0  # the slot's last fuel segment was dropped
        st.order[b, l, st.count[b, l]] = i
        st.count[b, l] += 1
        st.waiting[b, l] -= 1
        st.acc[b, ACC.ENTERED] += 1
