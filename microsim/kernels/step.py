"""One simulation step of one scenario, and the batched run loop (prange over scenarios only).

Phases (docs/architecture.md): 1 order (lane lists are kept sorted), 2 accelerations, 3 lane changes,
4 safety bound + ballistic integration with the online accumulators, 5 boundaries. Without
lane changes, 2 and 4 run in one pass over the lanes (`sweep`).
Random draws, in this order each step: at the warm-up step only, one uniform per lane for the
AV placement offset; one normal per noisy vehicle, in lane order front first; one uniform per
human who might reconsider its lane, in the same order; then inflow (Poisson headways only).
"""
import numba as nb
import numpy as np

from microsim.jit_cache import kernel
from microsim import accumulators as ACC
from microsim.energy import METERS_PER_MILE, coeff_tuple, fuel_rates
from microsim.kernels.boundaries import av_mode, exits, inflow, place_avs
from microsim.kernels.integrate import safe_step
from microsim.kernels.lane_change import lane_changes
from controllers.observations import build_input, observe, push
from controllers.policy import forward
from microsim.kernels.longitudinal import (av_accel, bound_human, bounded_av_accel, cap_accel, clip_accel, expert_accel,
                                           free_accel, human_raw, limit_cap)
from microsim.modes import Controller, RoadKind
from microsim.params import read
from microsim.rng import normal_r, splitmix64
from microsim.state import RNG_PAD


@kernel
def _in_control(p, x):
    """Inside the control range; a ring is one all round, so its unwrapped x needs no modulo."""
    return int(p.road_kind) == RoadKind.RING or (p.ctrl_start <= x < p.ctrl_end)


@kernel
def keep_pair(p, s, i):
    """Deterministic keep decision for the (step, slot) pair, from a hash: no random stream is consumed,
    so recording data never changes the dynamics."""
    h = np.uint64(np.int64(p.salt)) ^ (np.uint64(s) << np.uint64(21)) ^ np.uint64(i)
    _, z = splitmix64(h)
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0) < p.keep


@kernel
def sweep(p, b, s, st, wk, n_lanes, rs, pol, data, energy_models, coeffs, do_accel, do_move):
    """One pass over every lane, front to back, doing phase 2 (do_accel), phase 4 (do_move) or
    both in one go, which is how a step runs when no lane changes sit between them.

    Phase 2: commanded noise-free accelerations, and applied ones with the noise
    sqrt(dt)*N(0, sigma) drawn here, in lane order, for humans and for AVs outside the control
    range. AVs build their local observation: the policy acts on it, the expert's action at that
    state is recorded with it when collecting, and it enters the AV's history every HIST_EVERY
    steps. Each vehicle's raw command (before the approach rule, bounds and noise) is kept for
    the paper's |accel|. With lane changes to come, it stores the accelerations in wk (and each
    vehicle's IDM free term, approach cap and noise, which MOBIL reuses).

    Phase 4: under road.limit_model = cap, the hard speed cap on the noisy and on the noise-free
    acceleration; then the safety bound and the ballistic update, and the online accumulators,
    summed in locals and added to st.acc once. The evaluated vehicles' speeds, metric and raw
    accelerations, distances and slots go to wk.eval_* (the AVs' positions among them to
    eval_av_at), and the sums over them are taken afterwards (`_add_evaluation`,
    `_add_paper_metrics`).

    Each vehicle's leader is the one before it in the lane, so the loop carries the leader's
    state before and after its update instead of looking it up; on a ring the front vehicle
    follows the lane's last one a lap ahead, not yet updated, which is conservative."""
    x, v, a_out, is_av, order, count = st.x[b], st.v[b], st.a[b], st.is_av[b], st.order[b], st.count[b]
    hist, hist_n, acc = st.hist[b], st.hist_n[b], st.acc[b]
    a_cmd, a_tot, a_raw, noise = wk.a_cmd[b], wk.a_tot[b], wk.a_raw[b], wk.noise[b]
    free_out, cap_out = wk.free[b], wk.cap[b]
    obs_in, mlp_a, mlp_b, ext_a = wk.obs_in[b], wk.mlp_a[b], wk.mlp_b[b], wk.ext_a[b]
    ev_v, ev_a, ev_r, ev_d, ev_i, ev_av_at = wk.eval_v[b], wk.eval_a[b], wk.eval_raw[b], wk.eval_d[b], wk.eval_i[b], wk.eval_av_at[b]
    data_obs, data_act = data.obs[b], data.act[b]
    dt, length, b_e = p.dt, p.len, p.b_emerg
    ring = int(p.road_kind) == RoadKind.RING
    sig = p.noise * np.sqrt(p.dt)
    lc_on = p.lc_on > 0.0
    keep = do_accel and not do_move  # phase 4 runs later and reads the accelerations back
    kind = int(p.controller)
    k_pol = int(p.pol)
    eval_window = s >= p.warmup_steps
    collect = p.collect > 0.0 and eval_window
    push_now = hist.shape[1] > 0 and s % int(p.hist_every) == 0
    n_data = data.n[b]
    r0, r1, r2, r3 = rs[0], rs[1], rs[2], rs[3]  # the stream, in registers for the loop
    n_upd, n_safe, n_hard, n_coll = 0, 0, 0, 0
    n_ctrl, n_av, s_d, s_ar = 0, 0, 0.0, 0.0
    n_appr, s_appr = 0, 0.0
    for l in range(n_lanes):
        n = count[l]
        n_upd += n
        # the leader's (x, v) before (xo, vo) and after (xn, vn) its update
        xo_l, vo_l = 0.0, 0.0
        if ring and n > 0:
            last = order[l, n - 1]
            xo_l, vo_l = x[last] + p.length, v[last]
        xn_l, vn_l = xo_l, vo_l
        for k in range(n):
            i = np.uint32(order[l, k])  # unsigned: no wraparound code for negative indices on each access
            xi, vi = x[i], v[i]
            has = k > 0 or ring
            if do_accel:
                gap = xo_l - length - xi if has else 0.0
                v_l = vo_l if has else 0.0
                # posted limits depend on x only on open roads (a ring has no slow segment)
                free, cap = free_accel(p, xi, vi), cap_accel(p, xi, vi)
                if lc_on:  # only MOBIL reads them back
                    free_out[i], cap_out[i] = free, cap
                if is_av[i]:
                    o0, o1, o2 = observe(vi, has, v_l, gap)
                    if _in_control(p, xi):
                        if kind == Controller.POLICY or collect:
                            build_input(obs_in, o0, o1, o2, hist[i], hist_n[i])
                        if kind == Controller.POLICY:
                            out = forward(pol.sizes, pol.weights[k_pol], pol.biases[k_pol], obs_in, mlp_a, mlp_b)
                            r = min(max(out, -p.fs_amax), p.fs_amax)  # the same lower-level bound as the expert's
                            a = bounded_av_accel(p, xi, vi, r)
                        elif kind == Controller.EXTERNAL:
                            r = min(max(ext_a[i], -p.fs_amax), p.fs_amax)  # the caller's, through the policy's bounds
                            a = bounded_av_accel(p, xi, vi, r)
                        else:
                            r, a = av_accel(p, xi, vi, has, v_l, gap)
                        if collect and keep_pair(p, s, i):
                            if n_data < data_obs.shape[0]:
                                for q in range(obs_in.shape[0]):
                                    data_obs[n_data, q] = obs_in[q]
                                data_act[n_data] = a if kind == Controller.EXPERT else expert_accel(p, xi, vi, has, v_l, gap)
                            n_data += 1
                    else:
                        r = human_raw(p, vi, free, has, v_l, gap)
                        a = bound_human(p, r, cap)
                    if push_now:
                        hist_n[i] = push(hist[i], hist_n[i], o0, o1, o2)
                else:
                    r = human_raw(p, vi, free, has, v_l, gap)
                    a = bound_human(p, r, cap)
                eps = 0.0
                if sig > 0.0 and not (is_av[i] and _in_control(p, xi)):
                    z, r0, r1, r2, r3 = normal_r(r0, r1, r2, r3)
                    eps = sig * z
                if lc_on:
                    noise[i] = eps
                a_c, a_t = a, clip_accel(p, a + eps)
                if keep:
                    a_cmd[i], a_tot[i], a_raw[i] = a_c, a_t, r
            else:
                a_c, a_t, r = a_cmd[i], a_tot[i], a_raw[i]
            if do_move:
                # the hard cap (limit_model = cap) after the noise, then the vehicle bounds again, as
                # Flow's failsafes; +inf under "desired", where both lines change nothing
                lim = limit_cap(p, xi, vi)
                a_t, a_c = clip_accel(p, min(a_t, lim)), clip_accel(p, min(a_c, lim))
                x_new, v_new, code = safe_step(xi, vi, a_t, dt, has, xn_l, vn_l, length, b_e)
                a_metric = a_c
                if code > 0:
                    n_safe += 1
                    a_metric = min(a_metric, (v_new - vi) / dt)
                    n_hard += code == 2
                    n_coll += code == 3
                if eval_window and _in_control(p, xi):
                    ev_v[n_ctrl], ev_a[n_ctrl], ev_r[n_ctrl], ev_d[n_ctrl], ev_i[n_ctrl] = vi, a_metric, r, x_new - xi, i
                    if is_av[i]:
                        ev_av_at[n_av] = n_ctrl
                        n_av += 1
                    n_ctrl += 1
                    s_d += x_new - xi
                    s_ar += abs((v_new - vi) / dt)
                    if xi >= p.approach_start:  # the control range ends where the slow segment starts
                        n_appr += 1
                        s_appr += vi
                x[i], v[i], a_out[i] = x_new, v_new, a_metric
                xn_l, vn_l = x_new, v_new
            xo_l, vo_l = xi, vi
    rs[0], rs[1], rs[2], rs[3] = r0, r1, r2, r3
    data.n[b] = n_data
    if do_move:
        acc[ACC.VEH_UPDATES] += n_upd
        acc[ACC.SAFETY] += n_safe
        acc[ACC.HARD_STOPS] += n_hard
        acc[ACC.COLLISIONS] += n_coll
        if eval_window:
            acc[ACC.VEH_STEPS] += n_ctrl
            acc[ACC.AV_STEPS] += n_av
            acc[ACC.DIST] += s_d
            acc[ACC.SUM_ABS_A_REAL] += s_ar
            acc[ACC.N_APPROACH] += n_appr
            acc[ACC.SUM_V_APPROACH] += s_appr
            _add_evaluation(acc, dt, n_ctrl, ev_v, ev_a, ev_av_at, n_av, wk.eval_f[b], energy_models, coeffs)
            if n_ctrl > 0:
                _add_paper_metrics(p, acc, s, n_ctrl, ev_r, ev_d, ev_i, wk.eval_f[b], st.seg[b])


@kernel
def _add_evaluation(acc, dt, n, ev_v, ev_a, av_at, n_av, ev_f, energy_models, coeffs):
    """The speed, acceleration and fuel sums over this step's n evaluated vehicle-steps. The fuel
    rates are worked out in vectorised loops first; every sum then runs in the order of the
    integration, as if taken there."""
    fuel_rates(coeff_tuple(coeffs, energy_models[0, 0]), coeff_tuple(coeffs, energy_models[0, 1]),
               coeff_tuple(coeffs, energy_models[1, 0]), coeff_tuple(coeffs, energy_models[1, 1]),
               ev_v, ev_a, n, av_at, n_av, ev_f)
    s_v, s_v2, s_a, f_rav4, f_pap = 0.0, 0.0, 0.0, 0.0, 0.0
    for k in range(n):
        vk = ev_v[k]
        s_v += vk
        s_v2 += vk * vk
        s_a += abs(ev_a[k])
        f_rav4 += ev_f[0, k]
        f_pap += ev_f[1, k]
    acc[ACC.SUM_V] += s_v
    acc[ACC.SUM_V2] += s_v2
    acc[ACC.SUM_ABS_A] += s_a
    acc[ACC.FUEL_RAV4] += f_rav4 * dt
    acc[ACC.FUEL_PAPER] += f_pap * dt


SEGMENT_M = 50.0        # [m] the authors' fuel-economy segment
SEGMENT_MPG_MAX = 100.0  # [mile/gal] recorded segment values at or above this are discarded (the authors' filter)
SEGMENT_EPS_GAL = 1e-6  # [gal] added to a segment's fuel before dividing (the authors' code)


@kernel
def _add_paper_metrics(p, acc, s, n, ev_r, ev_d, ev_i, ev_f, seg):
    """The paper's metric definitions (docs/model.md section 7), beside ours. |accel|: this step's
    mean over the n evaluated vehicles of |raw command|, summed over steps. mpg: each vehicle's
    open segment gathers distance and fuel; every SEGMENT_M metres it records
    SEGMENT_M / (1609.344 * (1e-6 + gallons)) per set-up, kept if below SEGMENT_MPG_MAX and taken
    in the window's second half, and starts again. A vehicle's open segment is dropped when it
    leaves the control range (it never accumulates again) and cleared when its slot is reused."""
    late = s >= p.half_step
    dt = p.dt
    s_r = 0.0
    for k in range(n):
        s_r += abs(ev_r[k])
        i = np.uint32(ev_i[k])  # no row view per vehicle: ring 1,000 34.1 -> 37.9 Mvups
        d = seg[i, 0] + ev_d[k]
        g1 = seg[i, 1] + ev_f[0, k] * dt
        g2 = seg[i, 2] + ev_f[1, k] * dt
        if d >= SEGMENT_M:
            if late:
                m_rav4 = SEGMENT_M / (METERS_PER_MILE * (SEGMENT_EPS_GAL + g1 * p.gal_rav4))
                m_pap = SEGMENT_M / (METERS_PER_MILE * (SEGMENT_EPS_GAL + g2 * p.gal_paper))
                if m_rav4 < SEGMENT_MPG_MAX:
                    acc[ACC.SEG_MPG_RAV4] += m_rav4
                    acc[ACC.SEG_N_RAV4] += 1.0
                if m_pap < SEGMENT_MPG_MAX:
                    acc[ACC.SEG_MPG_PAPER] += m_pap
                    acc[ACC.SEG_N_PAPER] += 1.0
            d, g1, g2 = 0.0, 0.0, 0.0
        seg[i, 0], seg[i, 1], seg[i, 2] = d, g1, g2
    acc[ACC.EVAL_STEPS] += 1.0
    acc[ACC.SUM_STEP_A_PAPER] += s_r / n


@kernel
def record_frame(p, b, st, f, rec_x, rec_v, rec_lane, rec_av):
    ring = int(p.road_kind) == RoadKind.RING
    for i in range(st.x.shape[1]):
        if st.active[b, i]:
            rec_x[b, f, i] = st.x[b, i] % p.length if ring else st.x[b, i]
            rec_v[b, f, i] = st.v[b, i]
            rec_lane[b, f, i] = st.lane[b, i]
            rec_av[b, f, i] = st.is_av[b, i]
        else:
            rec_lane[b, f, i] = -1


@kernel
def run_scenario(P, b, st, wk, n_steps, n_lanes, energy_models, coeffs, rec, pol, data, rs):
    """Advance scenario b by n_steps. The step loop is in here, not around a call per step: the
    call would pass every array of the state and the buffers each step (measured: about 0.3 us
    a step, 47 -> 34 ns per update on a 22-vehicle ring)."""
    p = read(P, b)
    w = int(p.warmup_steps)
    for _ in range(n_steps):
        s = st.step[b]
        if s == w and av_mode(p) and not st.placed[b]:
            place_avs(p, b, st, n_lanes, rs)
            st.placed[b] = True
        if rec.every > 0 and s >= w and (s - w) % rec.every == 0:
            f = (s - w) // rec.every
            if f < rec.x.shape[1]:
                record_frame(p, b, st, f, rec.x, rec.v, rec.lane, rec.av)
        if p.lc_on > 0.0:
            sweep(p, b, s, st, wk, n_lanes, rs, pol, data, energy_models, coeffs, True, False)
            lane_changes(p, b, st, wk, n_lanes, rs)
            sweep(p, b, s, st, wk, n_lanes, rs, pol, data, energy_models, coeffs, False, True)
        else:
            sweep(p, b, s, st, wk, n_lanes, rs, pol, data, energy_models, coeffs, True, True)
        if int(p.road_kind) != RoadKind.RING:
            eval_window = s >= w
            exits(p, b, st, n_lanes, eval_window)
            inflow(p, b, st, n_lanes, (s + 1) * p.dt, eval_window, rs)
        st.step[b] = s + 1


@kernel
def _copy_words(src, dst):
    # an explicit loop in its own function: a slice assignment into st.rng written directly in
    # the prange body was silently dropped (numba 0.68 parfor lowering)
    for q in range(src.shape[0]):
        dst[q] = src[q]


@kernel(parallel=True)
def run_batch(P, st, wk, n_steps, energy_models, coeffs, rec, pol, data):
    """Advance every scenario of the batch by n_steps; scenarios are independent, so prange is race-free."""
    n_lanes = st.order.shape[1]
    for b in nb.prange(st.x.shape[0]):
        # the stream lives in a padded copy while stepping: rows of st.rng share cache lines,
        # and two threads drawing from neighbouring scenarios would fight over them
        rs = wk.rng_pad[b, RNG_PAD:RNG_PAD + 4]
        _copy_words(st.rng[b], rs)
        run_scenario(P, b, st, wk, n_steps, n_lanes, energy_models, coeffs, rec, pol, data, rs)
        _copy_words(rs, st.rng[b])
