"""One simulation step of one scenario, and the batched run loop (prange over scenarios only).

Phases (docs/architecture.md): 1 order (lane lists are kept sorted), 2 accelerations, 3 lane changes,
4 safety bound + ballistic integration with the online accumulators, 5 boundaries. Without
lane changes, 2 and 4 run in one pass over the lanes (`advance_lanes`).
Random draws are counter-based (microsim/rng.py): each noisy vehicle's normal and each human's
lane-change look are functions of (scenario key, vehicle id, step), in no order; the AV placement
offsets (one per lane, at the warm-up step) and the Poisson headways (one per arrival, lanes
ascending) come from the scenario stream, which no vehicle drives.
"""
import numba as nb
import numpy as np

from microsim.jit_cache import kernel
from microsim import accumulators as ACC
from microsim.energy import METERS_PER_MILE, coeff_tuple, fuel_rates
from microsim.kernels.boundaries import av_mode, exits, inflow, inflow_lanes, place_avs
from microsim.kernels import lane_ends as LE
from microsim.kernels import yielding as YL
from microsim.kernels import lane_passes as LP
from microsim.kernels.lane_change import lane_changes
from controllers.observations import build_input, observe, push
from controllers.policy import forward
from microsim.kernels.longitudinal import av_accel, bounded_av_accel, expert_accel
from microsim.modes import Controller, RoadKind
from microsim.params import GEO, read
from microsim.rng import NOISE, splitmix64, step_word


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


@kernel(inline="always")  # inlined: a call would pass every array (A/B against a call: inconclusive, within noise)
def av_command(p, s, k, i, xs, vs, has, x_l, v_l, rw, ac, hist, hist_n, obs_in, pol, mlp_a, mlp_b, ext_a, data, b,
               n_data, changing):
    """An AV's local observation, and inside the control range its controller's command, which
    replaces the human one in rw[k] (raw) and ac[k] (bounded): the policy acts on the observation,
    and the expert's action at that state is recorded with it when collecting. The observation
    enters the AV's history every HIST_EVERY steps. An AV `changing` out of a lane that ends keeps the
    human command it was given (docs/model.md section 4) and records no pair. Returns the pairs recorded so far."""
    kind = int(p.controller)
    collect = p.collect > 0.0 and s >= p.warmup_steps
    xi, vi = xs[k], vs[k]
    gap = x_l - p.veh_length - xi if has else 0.0
    v_l = v_l if has else 0.0
    o0, o1, o2 = observe(vi, has, v_l, gap)
    if _in_control(p, xi) and not changing:
        if kind == Controller.POLICY or collect:
            build_input(obs_in, o0, o1, o2, hist[i], hist_n[i])
        if kind == Controller.POLICY:
            k_pol = int(p.policy_index)
            out = forward(pol.sizes, pol.weights[k_pol], pol.biases[k_pol], obs_in, mlp_a, mlp_b)
            r = min(max(out, -p.fs_amax), p.fs_amax)  # the same lower-level bound as the expert's
            a = bounded_av_accel(p, xi, vi, r)
        elif kind == Controller.EXTERNAL:
            r = min(max(ext_a[i], -p.fs_amax), p.fs_amax)  # the caller's, through the policy's bounds
            a = bounded_av_accel(p, xi, vi, r)
        else:
            r, a = av_accel(p, xi, vi, has, v_l, gap)
        if collect and keep_pair(p, s, i):
            data_obs = data.obs[b]
            if n_data < data_obs.shape[0]:
                for q in range(obs_in.shape[0]):
                    data_obs[n_data, q] = obs_in[q]
                data.act[b, n_data] = a if kind == Controller.EXPERT else expert_accel(p, xi, vi, has, v_l, gap)
            n_data += 1
        rw[k], ac[k] = r, a
    if hist.shape[1] > 0 and s % int(p.hist_every) == 0:
        hist_n[i] = push(hist[i], hist_n[i], o0, o1, o2)
    return n_data


@kernel
def advance_lanes(p, geo, b, s, st, wk, n_lanes, pol, data, energy_models, coeffs, do_accel, do_move, full):
    """One pass over every lane, front to back, doing phase 2 (do_accel), phase 4 (do_move) or
    both in one go, which is how a step runs when no lane changes sit between them.

    A lane's positions, speeds and AV flags are loaded into lane order (Work.rows: gathered, or
    copied where its slots are consecutive) and the step runs as passes over them
    (microsim.kernels.lane_passes): the uniform work vectorised, the sequential work (the noise,
    the AVs, the safety bound) in small loops of its own. Between split phases a lane that fits
    in one run keeps its own rows, and the move reuses them unless the lane changes rebuilt it.

    Phase 2: commanded noise-free accelerations (IDM under the approach rule and the vehicle
    bounds for humans and for AVs outside the control range, the controller's inside: av_command),
    and applied ones with the noise sqrt(dt)*N(0, sigma) drawn in lane order for all but the AVs
    inside the control range. Each vehicle's raw command (before the approach rule, bounds and
    noise) is kept for the paper's |accel|. With lane changes to come, it stores the
    accelerations in wk by slot (and each vehicle's IDM free term, approach cap and noise,
    which MOBIL reuses).

    Phase 4: under road.limit_model = cap, the hard speed cap on the noisy and on the noise-free
    acceleration; then the safety bound and the ballistic update, and the counters, summed in
    locals and added to st.acc once; for the vehicles evaluated (those in the control range, a
    run of each lane), the fuel rates, the sums of the metrics in lane order (the order of the
    integration) and the paper's fuel-economy segments, lane by lane.

    Each vehicle's leader is the one before it in the lane; on a ring the front vehicle follows
    the lane's last one a lap ahead, not yet updated, which is conservative. On a lane that ends
    (a road of segments: geo, microsim/kernels/lane_ends.py) the leader counts only within the
    vehicle's interval, the end is a standing leader in the IDM and the safety bound, and the
    vehicles stopped at it count their wait."""
    x, v, a_out, is_av, order, count = st.x[b], st.v[b], st.a[b], st.is_av[b], st.order[b], st.count[b]
    acc = st.acc[b]
    run = wk.rows.shape[3]  # vehicles per run of a lane (lane_passes.LANE_RUN unless a test asks for fewer)
    shared = wk.rows.shape[1] - 1  # the rows of lanes that do not keep their own
    ring = int(p.road_kind) == RoadKind.RING
    sig = p.noise * np.sqrt(p.dt)
    keep = do_accel and not do_move  # lane changes come between: phase 4 runs later and reads the accelerations back
    eval_window = s >= p.warmup_steps
    n_data = data.n[b]
    noise_word = step_word(s, NOISE)  # this step's position in every vehicle's stream (microsim.rng)
    n_upd, n_safe, n_hard, n_coll = 0, 0, 0, 0
    n_ctrl, n_av, n_appr, n_wait = 0, 0, 0, 0
    geo_on = p.geo > 0.0
    sums = wk.eval_sums[b]
    sums[:] = 0
    late = s >= p.half_step
    c1_h, c1_av = coeff_tuple(coeffs, energy_models[0, 0]), coeff_tuple(coeffs, energy_models[0, 1])
    c2_h, c2_av = coeff_tuple(coeffs, energy_models[1, 0]), coeff_tuple(coeffs, energy_models[1, 1])
    if geo_on and do_accel:
        YL.name_followers(p, geo, x, v, is_av, order, count, n_lanes, wk.yield_x[b], wk.yield_v[b])
    for l in range(n_lanes):
        n_l = count[l]
        if n_l == 0:
            continue
        n_upd += n_l
        ends_here = geo_on and LE.has_end(geo, l)
        makes_room = geo_on and ((l > 0 and LE.has_end(geo, l - 1)) or (l + 1 < n_lanes and LE.has_end(geo, l + 1)))
        # with lane changes between the phases, a lane that fits in one run keeps its own rows from
        # the accelerations to the move; if the lane changes left it as it was (most lanes, most
        # steps), the move reuses them rather than gathering its vehicles and their records again
        own = do_accel != do_move and n_l <= run and l < shared
        kept = own and do_move and not wk.lane_moved[b, l]
        ln, fl = wk.rows[b, l if own else shared], wk.row_flags[b, l if own else shared]
        xs, vs, fr, cp, rw, ac, at, eps = (ln[LP.X], ln[LP.V], ln[LP.FREE], ln[LP.CAP], ln[LP.RAW], ln[LP.A_CMD],
                                           ln[LP.A_TOT], ln[LP.EPS])
        xn, vn, am, ar, f1, f2 = ln[LP.X_NEW], ln[LP.V_NEW], ln[LP.A_MET], ln[LP.A_REAL], ln[LP.FUEL1], ln[LP.FUEL2]
        ed = ln[LP.END]
        avs, ok, code = fl[LP.AV], fl[LP.OK], fl[LP.CODE]
        # the lane's first vehicle's leader: on a ring the lane's last vehicle a lap ahead, before its
        # update, both for its command (pre) and for the safety bound (post); on an open road none
        has_pre = has_post = ring
        last = np.uint32(order[l, n_l - 1])
        x_pre = x_post = x[last] + p.length if ring else 0.0
        v_pre = v_post = v[last] if ring else 0.0
        for c0 in range(0, n_l, run):  # in runs short enough for their rows to stay in the core's caches
            n = min(run, n_l - c0)
            order_l = order[l, c0:]
            x_lead = x_pre  # the previous run's last vehicle before its update (x_pre moves on below)
            run_slots = LP.is_run(order_l, n) if kept else LP.load(order_l, n, x, v, is_av, xs, vs, avs)
            if do_accel:
                LP.human_accels(p, xs, vs, n, has_pre, x_pre, v_pre, fr, rw)
                if ends_here:
                    LE.fill_ends(geo, l, xs, n, ed)
                    LE.end_accels(p, xs, vs, n, has_pre, x_pre, v_pre, fr, rw, ed)
                if makes_room:
                    YL.make_room(p, order_l, xs, vs, n, fr, rw, wk.yield_x[b], wk.yield_v[b])
                LP.approach_caps(p, xs, vs, n, cp)
                LP.bounded(p, rw, cp, n, ac)
                for k in range(n):
                    if avs[k]:
                        x_l, v_l = (xs[k - 1], vs[k - 1]) if k > 0 else (x_pre, v_pre)
                        has = k > 0 or has_pre
                        changing = False
                        if ends_here:
                            has = has and x_l < ed[k]
                            changing = LE.mandatory(p, xs[k], ed[k])
                        n_data = av_command(p, s, k, np.uint32(order_l[k]), xs, vs, has, x_l, v_l, rw,
                                            ac, st.hist[b], st.hist_n[b], wk.obs_in[b], pol, wk.mlp_a[b], wk.mlp_b[b],
                                            wk.ext_a[b], data, b, n_data, changing)
                if sig > 0.0:
                    seeds = LP.stream_seeds(order_l, n, run_slots, st.vseed[b], wk.row_seeds[b, l if own else shared])
                    LP.noise_draws(p, xs, avs, seeds, n, sig, noise_word, eps, fl[LP.MISS])
                else:
                    eps[:n] = 0.0
                if keep:  # what MOBIL reads, and what the move after the lane changes starts from
                    LP.scatter_record(order_l, n, fr, cp, eps, ac, rw, wk.slot_rec[b])
            elif not kept:
                LP.gather_record(order_l, n, wk.slot_rec[b], ac, eps, rw)
            has_pre, x_pre, v_pre = True, xs[n - 1], vs[n - 1]  # the next run's leader, before its update
            if do_move:
                LP.applied(p, ac, eps, n, at)
                LP.capped(p, xs, vs, n, ac, at)
                LP.moves(p, xs, vs, at, n, xn, vn)
                if ends_here:
                    LE.fill_ends(geo, l, xs, n, ed)  # the rows may have been gathered again since the accelerations
                    c_safe, c_hard, c_coll = LE.settle_ends(p, xs, vs, at, ac, n, has_post, x_lead, x_post, v_post,
                                                            xn, vn, am, code, ed)
                else:
                    LP.bound_holds(p, xn, vn, n, has_post, x_post, v_post, ok)
                    c_safe, c_hard, c_coll = LP.settle(p, xs, vs, at, ac, ok, n, has_post, x_post, v_post, xn, vn, am,
                                                       code)
                n_safe += c_safe
                n_hard += c_hard
                n_coll += c_coll
                has_post, x_post, v_post = True, xn[n - 1], vn[n - 1]  # and after it
                if eval_window:
                    k0, k1 = LP.control_range(p, xs, n)
                    m = k1 - k0
                    if m > 0:
                        # views from k0: the passes index from 0, which needs no wraparound code
                        xs_e, vs_e, xn_e, am_e, f1_e, f2_e, avs_e = (xs[k0:], vs[k0:], xn[k0:], am[k0:], f1[k0:],
                                                                     f2[k0:], avs[k0:])
                        fuel_rates(c1_h, c1_av, c2_h, c2_av, vs_e, am_e, avs_e, m, f1_e, f2_e)
                        if full is not None:
                            LP.realised(p, vs_e, vn[k0:], m, ar[k0:])
                        c_av, c_appr = LP.evaluation_sums(p, m, xs_e, vs_e, xn_e, ar[k0:], am_e, rw[k0:], avs_e, f1_e,
                                                          f2_e, sums, full)
                        n_av += c_av
                        n_appr += c_appr
                        if full is not None:
                            paper_segments(p, acc, late, m, order_l[k0:], run_slots, xs_e, xn_e, f1_e, f2_e, st.seg[b])
                        n_ctrl += m
                LP.store(run_slots, order_l, n, xn, vn, am, x, v, a_out)
                if ends_here:
                    c_wait = LE.waits(p, order_l, n, xn, vn, ed, st.wait[b])
                    n_wait += c_wait if eval_window else 0
    data.n[b] = n_data
    if do_move:
        acc[ACC.VEH_UPDATES] += n_upd
        acc[ACC.SAFETY] += n_safe
        acc[ACC.HARD_STOPS] += n_hard
        acc[ACC.COLLISIONS] += n_coll
        if eval_window:
            acc[ACC.VEH_STEPS] += n_ctrl
            acc[ACC.AV_STEPS] += n_av
            acc[ACC.N_APPROACH] += n_appr
            acc[ACC.LANE_END_WAITS] += n_wait
            # the step's exact sums (fixed point, lane_passes.FINE_SCALE) in their units, added in step order
            acc[ACC.SUM_V] += sums[LP.SUM_V] / LP.FINE_SCALE
            acc[ACC.SUM_V2] += sums[LP.SUM_V2] / LP.WIDE_SCALE
            acc[ACC.SUM_ABS_A] += sums[LP.SUM_A] / LP.FINE_SCALE
            acc[ACC.FUEL_RAV4] += sums[LP.SUM_FUEL1] / LP.FINE_SCALE * p.dt
            acc[ACC.FUEL_PAPER] += sums[LP.SUM_FUEL2] / LP.FINE_SCALE * p.dt
            acc[ACC.DIST] += sums[LP.SUM_D] / LP.FINE_SCALE
            acc[ACC.SUM_ABS_A_REAL] += sums[LP.SUM_A_REAL] / LP.FINE_SCALE
            acc[ACC.SUM_V_APPROACH] += sums[LP.SUM_V_APPR] / LP.FINE_SCALE
            if n_ctrl > 0:  # the paper's |accel|: this step's mean over the evaluated vehicles of |raw command|
                acc[ACC.EVAL_STEPS] += 1.0
                acc[ACC.SUM_STEP_A_PAPER] += sums[LP.SUM_RAW] / LP.WIDE_SCALE / n_ctrl


SEGMENT_M = 50.0        # [m] the authors' fuel-economy segment
SEGMENT_MPG_MAX = 100.0  # [mile/gal] recorded segment values at or above this are discarded (the authors' filter)
SEGMENT_EPS_GAL = 1e-6  # [gal] added to a segment's fuel before dividing (the authors' code)


@kernel
def paper_segments(p, acc, late, m, slots, run_slots, xs, xn, f1, f2, seg):
    """The paper's mpg (docs/model.md section 7) over m evaluated vehicle-steps (views of the
    lane's rows, and their slots): each vehicle's open segment gathers distance and fuel; every
    SEGMENT_M metres it records SEGMENT_M / (1609.344 * (1e-6 + gallons)) per set-up, kept if
    below SEGMENT_MPG_MAX and taken in the window's second half (late), and starts again. A
    vehicle's open segment is dropped when it leaves the control range (it never accumulates
    again) and cleared when its slot is reused.

    seg is (3, N): distance, grams under each set-up, a row each. Where the run's slots are
    consecutive (run_slots: a ring's lanes), the segments grow in a loop that vectorises and the
    few that completed are then recorded and cleared in lane order; else slot by slot."""
    dt = p.dt
    d_s, g1_s, g2_s = seg[0], seg[1], seg[2]
    if run_slots:
        i0 = np.uint32(slots[0])
        n_full = 0
        for k in range(m):
            i = i0 + np.uint32(k)
            d = d_s[i] + (xn[k] - xs[k])
            d_s[i], g1_s[i], g2_s[i] = d, g1_s[i] + f1[k] * dt, g2_s[i] + f2[k] * dt
            n_full += d >= SEGMENT_M
        k = 0
        while n_full > 0:
            i = i0 + np.uint32(k)
            if d_s[i] >= SEGMENT_M:
                record_segment(p, acc, late, g1_s[i], g2_s[i])
                d_s[i], g1_s[i], g2_s[i] = 0.0, 0.0, 0.0
                n_full -= 1
            k += 1
        return
    for k in range(m):
        i = np.uint32(slots[k])  # no row view per vehicle: a view each slowed the ring (docs/performance-log.md)
        d = d_s[i] + (xn[k] - xs[k])
        g1 = g1_s[i] + f1[k] * dt
        g2 = g2_s[i] + f2[k] * dt
        if d >= SEGMENT_M:
            record_segment(p, acc, late, g1, g2)
            d, g1, g2 = 0.0, 0.0, 0.0
        d_s[i], g1_s[i], g2_s[i] = d, g1, g2


@kernel
def record_segment(p, acc, late, g1, g2):
    """A completed segment of SEGMENT_M metres that burnt g1 and g2 grams under the two set-ups."""
    if late:
        m_rav4 = SEGMENT_M / (METERS_PER_MILE * (SEGMENT_EPS_GAL + g1 * p.gal_rav4))
        m_pap = SEGMENT_M / (METERS_PER_MILE * (SEGMENT_EPS_GAL + g2 * p.gal_paper))
        if m_rav4 < SEGMENT_MPG_MAX:
            acc[ACC.SEG_MPG_RAV4] += m_rav4
            acc[ACC.SEG_N_RAV4] += 1.0
        if m_pap < SEGMENT_MPG_MAX:
            acc[ACC.SEG_MPG_PAPER] += m_pap
            acc[ACC.SEG_N_PAPER] += 1.0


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


# not inline="always": inlined into run_batch's prange body it compiled faster but ran wrong
# (numba 0.68's parfor lowering; the i210 grid counted no vehicle-updates), docs/performance-log.md
@kernel
def run_scenario(P, b, st, wk, n_steps, n_lanes, energy_models, coeffs, rec, pol, data, full):
    """Advance scenario b by n_steps. The step loop is in here, not around a call per step: the
    call would pass every array of the state and the buffers each step, a fixed cost a step that
    small scenarios feel most (docs/performance-log.md)."""
    p = read(P, b)
    geo = P[b, GEO:]  # the road's layout, after the scalars (microsim/geometry.py)
    w = int(p.warmup_steps)
    for _ in range(n_steps):
        s = st.step[b]
        if s == w and av_mode(p) and not st.placed[b]:
            place_avs(p, b, st, n_lanes, st.rng[b])
            st.placed[b] = True
        if rec.every > 0 and s >= w and (s - w) % rec.every == 0:
            f = (s - w) // rec.every
            if f < rec.x.shape[1]:
                record_frame(p, b, st, f, rec.x, rec.v, rec.lane, rec.av)
        # one call site for advance_lanes: LLVM inlines it once, not three times (the cold compile)
        split = p.lc_on > 0.0  # lane changes sit between the accelerations and the move
        for half in range(2 if split else 1):
            advance_lanes(p, geo, b, s, st, wk, n_lanes, pol, data, energy_models, coeffs, half == 0,
                          half == 1 or not split, full)
            if split and half == 0:
                lane_changes(p, geo, b, st, wk, n_lanes)
        if int(p.road_kind) != RoadKind.RING:
            eval_window = s >= w
            exits(p, b, st, n_lanes, eval_window)
            if p.geo > 0.0:
                inflow_lanes(p, geo, b, st, n_lanes, (s + 1) * p.dt, eval_window, st.rng[b])
            else:
                inflow(p, b, st, n_lanes, (s + 1) * p.dt, eval_window, st.rng[b])
        st.step[b] = s + 1


@kernel(parallel=True)
def run_batch(P, st, wk, n_steps, energy_models, coeffs, rec, pol, data, full):
    """Advance every scenario of the batch by n_steps; scenarios are independent, so prange is race-free."""
    n_lanes = st.order.shape[1]
    for b in nb.prange(st.x.shape[0]):
        # b is int64 where numba types this body but uint64 in the parallel loop it then lowers, and
        # run_scenario compiled once for each; the one cast here leaves one (docs/performance-log.md)
        run_scenario(P, np.uint64(b), st, wk, n_steps, n_lanes, energy_models, coeffs, rec, pol, data, full)
