"""MOBIL-like lane changes (Kesting, Treiber, Helbing 2007), docs/model.md section 3.

Two phases, as in pynndescent's generate/apply: proposals are computed from a read-only view
of the lanes, then applied in priority order (lane order, front first) under three rules:
no two vehicles take the same gap in one step; a vehicle whose presence another accepted
change's safety check relied on (its new follower) stays in its lane this step; and a change
whose new follower has already left is refused. Every other effect of a step's changes only
removes vehicles from lanes, which widens gaps, so an accepted change keeps the safety its
check saw and can never create an overlap.

Inner functions take one scenario's rows (x, v, ... of shape (N,)) rather than the whole
State, so that nothing but a few pointers crosses a call.
"""
import numpy as np

from microsim.jit_cache import kernel
from microsim import accumulators as ACC
from microsim.kernels.lanes import rebuild_lane
from microsim.kernels.longitudinal import bound_human, clip_accel, human_accel_parts, human_raw
from microsim.modes import RoadKind
from microsim.rng import next_u64_r, unit


@kernel
def mobil(p, a_c, a_new, d_of, left, has_nl, x_nl, v_nl, xi, vi, has_nf, x_nf, v_nf, free_nf, cap_nf, a_nf):
    """MOBIL margin of one candidate change, from scalars only.

    a_c, a_new: the changer's acceleration now and behind its new leader; d_of: the old
    follower's gain; (x, v) of the new leader nl and new follower nf (free_nf, cap_nf: nf's
    free-road term and limit cap; a_nf: its acceleration now behind nl, or nan to work it out).
    Returns incentive - threshold (> 0: change), or -inf if unsafe.
    """
    length = p.len
    if has_nl and x_nl - length - xi <= 0.0:
        return -np.inf
    if has_nf and xi - length - x_nf <= 0.0:
        return -np.inf
    if a_new < -p.lc_bsafe:
        return -np.inf
    d_nf = 0.0
    if has_nf:
        a_nf_new = human_accel_parts(p, v_nf, free_nf, cap_nf, True, vi, xi - length - x_nf)
        if a_nf_new < -p.lc_bsafe:
            return -np.inf
        if np.isnan(a_nf):
            a_nf = human_accel_parts(p, v_nf, free_nf, cap_nf, has_nl, v_nl, x_nl - length - x_nf)
        d_nf = a_nf_new - a_nf
    gain = (a_new - a_c) + p.lc_polite * (d_nf + d_of)
    thr = p.lc_thresh + (p.lc_bias if left else -p.lc_bias)
    return gain - thr


@kernel
def _advance(order_t, nt, x, j, xq):
    """Move insertion index j forward past every vehicle strictly ahead of xq (lanes are sorted)."""
    while j < nt and x[order_t[j]] > xq:
        j += 1
    return j


@kernel
def propose(p, x, v, free, cap, a_cmd, is_av, order, count, rs, n_lanes, prop, prop_tl, prop_j, prop_nf, prop_a,
            prop_raw):
    """Generate phase: humans who reconsider this step propose their best safe, worthwhile change.

    Walking a lane front to back, the insertion index into each neighbour lane only grows, so it
    is carried along rather than searched. A human follower's acceleration behind its current
    leader is its command of this step, a_cmd, bit for bit (the same function of the same
    operands), so it is read back rather than worked out again; an AV's (its controller's) and
    that of a ring lane's front vehicle behind no one (it follows a lap ahead) are worked out.
    The stream is carried in locals through the loop. Returns the number of proposals."""
    p_look = p.lc_freq * p.dt
    length = p.len
    n_prop = 0
    ring = int(p.road_kind) == RoadKind.RING
    r0, r1, r2, r3 = rs[0], rs[1], rs[2], rs[3]
    for l in range(n_lanes):
        n = count[l]
        j_r, j_l = 0, 0
        for k in range(n):
            i = order[l, k]
            xi = x[i]
            if l > 0:
                j_r = _advance(order[l - 1], count[l - 1], x, j_r, xi)
            if l + 1 < n_lanes:
                j_l = _advance(order[l + 1], count[l + 1], x, j_l, xi)
            if is_av[i]:
                continue
            if p_look < 1.0:
                u, r0, r1, r2, r3 = next_u64_r(r0, r1, r2, r3)
                if unit(u) >= p_look:
                    continue
            vi, fi, ci = v[i], free[i], cap[i]
            # the old follower's gain does not depend on the target lane
            d_of = 0.0
            if k + 1 < n:
                of = order[l, k + 1]
                gap_o = x[i] - length - x[of]
                if k > 0:
                    ol = order[l, k - 1]
                    a_o_new = human_accel_parts(p, v[of], free[of], cap[of], True, v[ol], x[ol] - length - x[of])
                else:
                    a_o_new = human_accel_parts(p, v[of], free[of], cap[of], False, 0.0, 0.0)
                a_o = a_cmd[of] if not is_av[of] else human_accel_parts(p, v[of], free[of], cap[of], True, vi, gap_o)
                d_of = a_o_new - a_o
            best, best_tl, best_j, best_nf, best_a, best_raw = 0.0, -1, -1, -1, 0.0, 0.0
            # right first: on a tie the keep-right move wins
            for side in range(2):
                tl = l - 1 if side == 0 else l + 1
                if tl < 0 or tl >= n_lanes:
                    continue
                j = j_r if side == 0 else j_l
                nt = count[tl]
                has_nl, has_nf = j > 0, j < nt
                nl = order[tl, j - 1] if has_nl else 0
                nf = order[tl, j] if has_nf else 0
                x_nl, v_nl = (x[nl], v[nl]) if has_nl else (0.0, 0.0)
                raw = human_raw(p, vi, fi, has_nl, v_nl, x_nl - length - xi)
                a_new = bound_human(p, raw, ci)
                a_nf = a_cmd[nf] if has_nf and not is_av[nf] and (has_nl or not ring) else np.nan
                margin = mobil(p, a_cmd[i], a_new, d_of, side == 1, has_nl, x_nl, v_nl, xi, vi,
                               has_nf, x[nf], v[nf], free[nf], cap[nf], a_nf)
                if margin > best:
                    best, best_tl, best_j, best_nf, best_a, best_raw = margin, tl, j, (nf if has_nf else -1), a_new, raw
            if best_tl >= 0:
                prop[n_prop], prop_tl[n_prop], prop_j[n_prop] = i, best_tl, best_j
                prop_nf[n_prop], prop_a[n_prop], prop_raw[n_prop] = best_nf, best_a, best_raw
                n_prop += 1
    rs[0], rs[1], rs[2], rs[3] = r0, r1, r2, r3
    return n_prop


@kernel
def resolve(prop, prop_tl, prop_j, prop_nf, prop_a, prop_raw, n_prop):
    """Apply phase, part 1: accept proposals in priority order unless their gap (target lane,
    insertion index) is already taken, their changer is the new follower of an accepted change,
    or their new follower has already changed. Accepted ones are compacted to the front.
    Returns (accepted, refused)."""
    n_acc = 0
    for m in range(n_prop):
        i, tl, j, f = prop[m], prop_tl[m], prop_j[m], prop_nf[m]
        ok = True
        for q in range(n_acc):
            if (prop_tl[q] == tl and prop_j[q] == j) or prop_nf[q] == i or (f >= 0 and prop[q] == f):
                ok = False
                break
        if not ok:
            continue
        prop[n_acc], prop_tl[n_acc], prop_j[n_acc], prop_nf[n_acc], prop_a[n_acc] = i, tl, j, f, prop_a[m]
        prop_raw[n_acc] = prop_raw[m]
        n_acc += 1
    return n_acc, n_prop - n_acc


@kernel
def lane_changes(p, b, st, wk, n_lanes, rs):
    """Generate proposals for humans who reconsider this step, then apply them without conflicts."""
    x, lane = st.x[b], st.lane[b]
    prop, prop_tl, prop_a, prop_raw = wk.prop[b], wk.prop_tl[b], wk.prop_a[b], wk.prop_raw[b]
    n_prop = propose(p, x, st.v[b], wk.free[b], wk.cap[b], wk.a_cmd[b], st.is_av[b], st.order[b], st.count[b],
                     rs, n_lanes, prop, prop_tl, wk.prop_j[b], wk.prop_nf[b], prop_a, prop_raw)
    if n_prop == 0:
        return
    n_acc, n_refused = resolve(prop, prop_tl, wk.prop_j[b], wk.prop_nf[b], prop_a, prop_raw, n_prop)
    if st.step[b] >= p.warmup_steps:
        st.acc[b, ACC.LANE_CHANGES] += n_acc
        st.acc[b, ACC.LC_CONFLICTS] += n_refused
    for m in range(n_acc):
        i = prop[m]
        lane[i] = prop_tl[m]
        wk.a_cmd[b, i] = prop_a[m]
        wk.a_raw[b, i] = prop_raw[m]
        wk.a_tot[b, i] = clip_accel(p, prop_a[m] + wk.noise[b, i])
    inc = wk.inc[b]
    for l in range(n_lanes):
        n_inc = 0
        touched = False
        for m in range(n_acc):
            if prop_tl[m] == l:
                inc[n_inc] = prop[m]
                n_inc += 1
            if abs(prop_tl[m] - l) <= 1:
                touched = True
        if touched:
            st.count[b, l] = rebuild_lane(st.order[b, l], st.count[b, l], l, lane, x, inc, n_inc, wk.tmp[b])
