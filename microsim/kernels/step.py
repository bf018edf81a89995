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
from microsim.kernels.longitudinal import av_accel, clip_accel, human_accel
from microsim.params import (B_EMERG, CTRL_END, CTRL_START, DT, LC_ON, LEN, LENGTH, NOISE, RING, WARMUP_STEPS)
from microsim.rng import normal


@nb.njit(cache=True)
def _in_control(P, b, xw):
    return P[b, CTRL_START] <= xw < P[b, CTRL_END]


@nb.njit(cache=True)
def _wrapped(P, b, x):
    return x % P[b, LENGTH] if P[b, RING] > 0.0 else x


@nb.njit(cache=True)
def _leader(P, b, st, l, k, n):
    """(has_leader, leader slot, leader position offset): on a ring the front vehicle follows the last one a lap ahead."""
    if k > 0:
        return True, st.order[b, l, k - 1], 0.0
    if P[b, RING] > 0.0:
        return True, st.order[b, l, n - 1], P[b, LENGTH]
    return False, -1, 0.0


@nb.njit(cache=True)
def accelerations(P, b, st, wk, n_lanes):
    """Phase 2: commanded noise-free accelerations a_cmd and applied a_tot (noise for humans)."""
    dt = P[b, DT]
    sig = P[b, NOISE] * np.sqrt(dt)
    rs = st.rng[b]
    ring = P[b, RING] > 0.0
    for i in range(st.x.shape[1]):
        noisy = st.active[b, i] and sig > 0.0 and not (
            st.is_av[b, i] and _in_control(P, b, _wrapped(P, b, st.x[b, i]) if ring else st.x[b, i]))
        wk.noise[b, i] = sig * normal(rs) if noisy else 0.0
    length = P[b, LEN]
    for l in range(n_lanes):
        n = st.count[b, l]
        for k in range(n):
            i = st.order[b, l, k]
            x, v = st.x[b, i], st.v[b, i]
            has, j, off = _leader(P, b, st, l, k, n)
            v_l, gap = 0.0, 0.0
            if has:
                v_l = st.v[b, j]
                gap = st.x[b, j] + off - length - x
            xw = _wrapped(P, b, x) if ring else x
            if st.is_av[b, i] and _in_control(P, b, xw):
                a = av_accel(P, b, xw, v, has, v_l, gap)
            else:
                a = human_accel(P, b, xw, v, has, v_l, gap)
            wk.a_cmd[b, i] = a
            wk.a_tot[b, i] = clip_accel(P, b, a + wk.noise[b, i])


@nb.njit(cache=True)
def integrate(P, b, st, wk, n_lanes, energy_models, coeffs):
    """Phase 4: front to back in each lane, safety bound + ballistic update, and the accumulators."""
    dt, length, b_e = P[b, DT], P[b, LEN], P[b, B_EMERG]
    eval_window = st.step[b] >= P[b, WARMUP_STEPS]
    ring = P[b, RING] > 0.0
    acc = st.acc[b]
    for l in range(n_lanes):
        n = st.count[b, l]
        acc[ACC.VEH_UPDATES] += n
        for k in range(n):
            i = st.order[b, l, k]
            x, v = st.x[b, i], st.v[b, i]
            has, j, off = _leader(P, b, st, l, k, n)
            x_l, v_l = 0.0, 0.0
            if has:
                x_l, v_l = st.x[b, j] + off, st.v[b, j]
            x_new, v_new, code = safe_step(x, v, wk.a_tot[b, i], dt, has, x_l, v_l, length, b_e)
            a_metric = wk.a_cmd[b, i]
            if code > 0:
                acc[ACC.SAFETY] += 1.0
                a_metric = min(a_metric, (v_new - v) / dt)
                if code == 2:
                    acc[ACC.COLLISIONS] += 1.0
            if eval_window:
                xw = _wrapped(P, b, x) if ring else x
                if _in_control(P, b, xw):
                    av = 1 if st.is_av[b, i] else 0
                    acc[ACC.VEH_STEPS] += 1.0
                    acc[ACC.AV_STEPS] += av
                    acc[ACC.SUM_V] += v
                    acc[ACC.SUM_V2] += v * v
                    acc[ACC.DIST] += x_new - x
                    acc[ACC.SUM_ABS_A] += abs(a_metric)
                    acc[ACC.SUM_ABS_A_REAL] += abs((v_new - v) / dt)
                    acc[ACC.FUEL_RAV4] += fuel_rate_kernel(coeffs[energy_models[0, av]], v, a_metric) * dt
                    acc[ACC.FUEL_PAPER] += fuel_rate_kernel(coeffs[energy_models[1, av]], v, a_metric) * dt
            st.x[b, i], st.v[b, i], st.a[b, i] = x_new, v_new, a_metric


@nb.njit(cache=True)
def record_frame(P, b, st, f, rec_x, rec_v, rec_lane, rec_av):
    ring = P[b, RING] > 0.0
    for i in range(st.x.shape[1]):
        if st.active[b, i]:
            rec_x[b, f, i] = _wrapped(P, b, st.x[b, i]) if ring else st.x[b, i]
            rec_v[b, f, i] = st.v[b, i]
            rec_lane[b, f, i] = st.lane[b, i]
            rec_av[b, f, i] = st.is_av[b, i]
        else:
            rec_lane[b, f, i] = -1


@nb.njit(cache=True)
def step_scenario(P, b, st, wk, n_lanes, energy_models, coeffs, rec_every, rec_x, rec_v, rec_lane, rec_av):
    s = st.step[b]
    w = int(P[b, WARMUP_STEPS])
    if s == w and av_mode(P, b):
        place_avs(P, b, st, n_lanes)
    if rec_every > 0 and s >= w and (s - w) % rec_every == 0:
        f = (s - w) // rec_every
        if f < rec_x.shape[1]:
            record_frame(P, b, st, f, rec_x, rec_v, rec_lane, rec_av)
    accelerations(P, b, st, wk, n_lanes)
    if P[b, LC_ON] > 0.0:
        lane_changes(P, b, st, wk, n_lanes)
    integrate(P, b, st, wk, n_lanes, energy_models, coeffs)
    if P[b, RING] == 0.0:
        eval_window = s >= w
        exits(P, b, st, n_lanes, eval_window)
        inflow(P, b, st, n_lanes, (s + 1) * P[b, DT], eval_window)
    st.step[b] = s + 1


@nb.njit(parallel=True, cache=True)
def run_batch(P, st, wk, n_steps, energy_models, coeffs, rec_every, rec_x, rec_v, rec_lane, rec_av):
    """Advance every scenario of the batch by n_steps; scenarios are independent, so prange is race-free."""
    n_lanes = st.order.shape[1]
    for b in nb.prange(st.x.shape[0]):
        for _ in range(n_steps):
            step_scenario(P, b, st, wk, n_lanes, energy_models, coeffs, rec_every,
                          rec_x, rec_v, rec_lane, rec_av)
