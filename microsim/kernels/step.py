"""One simulation step of one scenario, and the batched run loop (prange over scenarios only).

Phases (DESIGN.md): 1 order (lane lists are kept sorted), 2 accelerations, 3 lane changes,
4 safety bound + ballistic integration with the online accumulators, 5 boundaries.
Random draws, in this order each step: one normal per noisy vehicle in slot order, then one
uniform per human who might reconsider its lane, in lane order front first; then inflow.
"""
import numba as nb
import numpy as np

from microsim import accumulators as ACC
from microsim.energy import fuel_rate_kernel
from microsim.kernels.boundaries import av_mode, exits, inflow, place_avs
from microsim.kernels.integrate import safe_step
from microsim.kernels.lane_change import lane_changes
from microsim.kernels.longitudinal import av_accel, cap_accel, clip_accel, free_accel, human_accel_parts
from microsim.params import read
from microsim.rng import normal


@nb.njit(cache=True)
def _in_control(p, xw):
    return p.CTRL_START <= xw < p.CTRL_END


@nb.njit(cache=True)
def _wrapped(p, x):
    return x % p.LENGTH if p.RING > 0.0 else x


@nb.njit(cache=True)
def draw_noise(p, x, active, is_av, noise, rs):
    """One normal per noisy vehicle (humans, and AVs outside the control range), in slot order."""
    sig = p.NOISE * np.sqrt(p.DT)
    ring = p.RING > 0.0
    for i in range(x.shape[0]):
        noisy = False
        if active[i] and sig > 0.0:
            noisy = not (is_av[i] and _in_control(p, _wrapped(p, x[i]) if ring else x[i]))
        noise[i] = sig * normal(rs) if noisy else 0.0


@nb.njit(cache=True)
def accelerations(p, x, v, is_av, order, count, noise, free_out, cap_out, a_cmd, a_tot, n_lanes):
    """Phase 2: commanded noise-free accelerations a_cmd, applied a_tot (noise added for humans),
    and each vehicle's IDM free term and limit cap, which MOBIL reuses."""
    length = p.LEN
    ring = p.RING > 0.0
    for l in range(n_lanes):
        n = count[l]
        for k in range(n):
            i = order[l, k]
            xi, vi = x[i], v[i]
            # leader: the vehicle ahead; on a ring the front one follows the last one a lap ahead
            has = k > 0 or ring
            v_l, gap = 0.0, 0.0
            if has:
                j = order[l, k - 1] if k > 0 else order[l, n - 1]
                off = 0.0 if k > 0 else p.LENGTH
                v_l = v[j]
                gap = x[j] + off - length - xi
            xw = _wrapped(p, xi) if ring else xi
            free, cap = free_accel(p, xw, vi), cap_accel(p, xw, vi)
            free_out[i], cap_out[i] = free, cap
            if is_av[i] and _in_control(p, xw):
                a = av_accel(p, xw, vi, has, v_l, gap)
            else:
                a = human_accel_parts(p, vi, free, cap, has, v_l, gap)
            a_cmd[i] = a
            a_tot[i] = clip_accel(p, a + noise[i])


@nb.njit(cache=True)
def integrate(p, eval_window, x, v, a_out, is_av, order, count, a_cmd, a_tot, acc, n_lanes, energy_models, coeffs):
    """Phase 4: front to back in each lane, safety bound + ballistic update, and the accumulators."""
    dt, length, b_e = p.DT, p.LEN, p.B_EMERG
    ring = p.RING > 0.0
    c_rav4 = coeffs[energy_models[0, 0]], coeffs[energy_models[0, 1]]
    c_paper = coeffs[energy_models[1, 0]], coeffs[energy_models[1, 1]]
    for l in range(n_lanes):
        n = count[l]
        acc[ACC.VEH_UPDATES] += n
        for k in range(n):
            i = order[l, k]
            xi, vi = x[i], v[i]
            has = k > 0 or ring
            x_l, v_l = 0.0, 0.0
            if has:
                # leaders are already integrated; on a ring the last vehicle is not yet, which is conservative
                j = order[l, k - 1] if k > 0 else order[l, n - 1]
                x_l = x[j] + (0.0 if k > 0 else p.LENGTH)
                v_l = v[j]
            x_new, v_new, code = safe_step(xi, vi, a_tot[i], dt, has, x_l, v_l, length, b_e)
            a_metric = a_cmd[i]
            if code > 0:
                acc[ACC.SAFETY] += 1.0
                a_metric = min(a_metric, (v_new - vi) / dt)
                if code == 2:
                    acc[ACC.HARD_STOPS] += 1.0
                elif code == 3:
                    acc[ACC.COLLISIONS] += 1.0
            if eval_window:
                xw = _wrapped(p, xi) if ring else xi
                if _in_control(p, xw):
                    av = is_av[i]
                    acc[ACC.VEH_STEPS] += 1.0
                    acc[ACC.AV_STEPS] += 1.0 if av else 0.0
                    acc[ACC.SUM_V] += vi
                    acc[ACC.SUM_V2] += vi * vi
                    acc[ACC.DIST] += x_new - xi
                    acc[ACC.SUM_ABS_A] += abs(a_metric)
                    acc[ACC.SUM_ABS_A_REAL] += abs((v_new - vi) / dt)
                    acc[ACC.FUEL_RAV4] += fuel_rate_kernel(c_rav4[1] if av else c_rav4[0], vi, a_metric) * dt
                    acc[ACC.FUEL_PAPER] += fuel_rate_kernel(c_paper[1] if av else c_paper[0], vi, a_metric) * dt
            x[i], v[i], a_out[i] = x_new, v_new, a_metric


@nb.njit(cache=True)
def record_frame(p, b, st, f, rec_x, rec_v, rec_lane, rec_av):
    ring = p.RING > 0.0
    for i in range(st.x.shape[1]):
        if st.active[b, i]:
            rec_x[b, f, i] = _wrapped(p, st.x[b, i]) if ring else st.x[b, i]
            rec_v[b, f, i] = st.v[b, i]
            rec_lane[b, f, i] = st.lane[b, i]
            rec_av[b, f, i] = st.is_av[b, i]
        else:
            rec_lane[b, f, i] = -1


@nb.njit(cache=True)
def step_scenario(P, b, st, wk, n_lanes, energy_models, coeffs, rec_every, rec_x, rec_v, rec_lane, rec_av):
    p = read(P, b)
    s = st.step[b]
    w = int(p.WARMUP_STEPS)
    if s == w and av_mode(p):
        place_avs(p, b, st, n_lanes)
    if rec_every > 0 and s >= w and (s - w) % rec_every == 0:
        f = (s - w) // rec_every
        if f < rec_x.shape[1]:
            record_frame(p, b, st, f, rec_x, rec_v, rec_lane, rec_av)
    draw_noise(p, st.x[b], st.active[b], st.is_av[b], wk.noise[b], st.rng[b])
    accelerations(p, st.x[b], st.v[b], st.is_av[b], st.order[b], st.count[b], wk.noise[b], wk.free[b], wk.cap[b],
                  wk.a_cmd[b], wk.a_tot[b], n_lanes)
    if p.LC_ON > 0.0:
        lane_changes(p, b, st, wk, n_lanes)
    integrate(p, s >= w, st.x[b], st.v[b], st.a[b], st.is_av[b], st.order[b], st.count[b], wk.a_cmd[b], wk.a_tot[b],
              st.acc[b], n_lanes, energy_models, coeffs)
    if p.RING == 0.0:
        eval_window = s >= w
        exits(p, b, st, n_lanes, eval_window)
        inflow(p, b, st, n_lanes, (s + 1) * p.DT, eval_window)
    st.step[b] = s + 1


@nb.njit(parallel=True, cache=True)
def run_batch(P, st, wk, n_steps, energy_models, coeffs, rec_every, rec_x, rec_v, rec_lane, rec_av):
    """Advance every scenario of the batch by n_steps; scenarios are independent, so prange is race-free."""
    n_lanes = st.order.shape[1]
    for b in nb.prange(st.x.shape[0]):
        for _ in range(n_steps):
            step_scenario(P, b, st, wk, n_lanes, energy_models, coeffs, rec_every,
                          rec_x, rec_v, rec_lane, rec_av)
