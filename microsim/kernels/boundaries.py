"""Open-road boundaries: exits at the downstream end, inflow arrivals and insertion, AV placement."""

from microsim.jit_cache import kernel
from microsim import accumulators as ACC
from microsim.kernels.lane_ends import inflow_of, interval
from microsim.kernels.lanes import drop_front
from microsim.kernels.longitudinal import human_accel
from microsim.rng import exponential, uniform, vehicle_seed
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
        _arrivals(p, b, st, l, headway, t_next, rs)
        if st.waiting[b, l] == 0 or st.n_free[b] == 0 or not insertion_safe(p, b, st, l, v_in):
            continue
        _insert(p, b, st, l, 0.0, v_in, st.count[b, l], avs)


@kernel
def _arrivals(p, b, st, l, headway, t_next, rs):
    while st.next_arrival[b, l] <= t_next:
        st.waiting[b, l] += 1
        st.next_arrival[b, l] += exponential(rs, headway) if int(p.headways) == Headways.POISSON else headway


@kernel
def inflow_lanes(p, geo, b, st, n_lanes, t_next, eval_window, rs):
    """inflow on a road of segments (docs/model.md section 4): each lane with an inflow, the first
    segment's lanes at p.rate from x = 0, an on-ramp's added lane at its own rate from its start,
    inserting at most one vehicle per step behind the last vehicle of the interval it enters."""
    avs = av_mode(p) and st.step[b] + 1 > p.warmup_steps
    length = p.veh_length
    for l in range(n_lanes):
        rate, x_in = inflow_of(geo, l)
        if rate <= 0.0:
            continue
        _arrivals(p, b, st, l, 3600.0 / rate, t_next, rs)
        if st.waiting[b, l] == 0 or st.n_free[b] == 0:
            continue
        v_in = p.depart_speed if x_in <= 0.0 else p.ramp_speed
        n = st.count[b, l]
        m = n  # the vehicles ahead of the entry point are ranks 0..m-1 (those behind it are on another stretch)
        while m > 0 and st.x[b, st.order[b, l, m - 1]] < x_in:
            m -= 1
        # the newcomer's leader is the last of those only if it is on the stretch it enters: an empty
        # stretch lets it in whatever stands on the lane's next one
        if m > 0 and st.x[b, st.order[b, l, m - 1]] < interval(geo, l, x_in)[1]:
            tail = st.order[b, l, m - 1]
            gap = st.x[b, tail] - length - x_in
            if gap <= 0.0 or human_accel(p, x_in, v_in, True, st.v[b, tail], gap) < -p.b:
                continue
        _insert(p, b, st, l, x_in, v_in, m, avs)


@kernel
def _insert(p, b, st, l, x_in, v_in, m, avs):
    """A vehicle from lane l's queue enters at x_in, speed v_in, at rank m of the lane (the ranks behind
    it move down one); an AV whenever the lane's credit reaches 1 (avs: the window has begun)."""
    st.n_free[b] -= 1
    i = st.free[b, st.n_free[b]]
    st.x[b, i], st.v[b, i], st.a[b, i] = x_in, v_in, 0.0
    st.lane[b, i] = l
    st.active[b, i] = True
    st.vid[b, i] = int(st.acc[b, ACC.ENTERED])
    st.vseed[b, i] = vehicle_seed(st.rng[b, 0], st.vid[b, i])
    is_av = False
    if avs:
        st.av_credit[b, l] += p.penetration
        if st.av_credit[b, l] >= 1.0 - AV_CREDIT_EPS:
            st.av_credit[b, l] -= 1.0
            is_av = True
    st.is_av[b, i] = is_av
    st.hist_n[b, i] = 0
    st.wait[b, i] = 0.0
    st.seg[b, 0, i], st.seg[b, 1, i], st.seg[b, 2, i] = 0.0, 0.0, 0.0  # the slot's last fuel segment was dropped
    n = st.count[b, l]
    for k in range(n, m, -1):
        st.order[b, l, k] = st.order[b, l, k - 1]
    st.order[b, l, m] = i
    st.count[b, l] = n + 1
    st.waiting[b, l] -= 1
    st.acc[b, ACC.ENTERED] += 1
