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
from microsim.kernels import lane_ends as LE
from microsim.kernels.lanes import insertion_index, rebuild_lane
from microsim.kernels.yielding import YIELD_URGENCY
from microsim.kernels.longitudinal import bound_human, human_accel_parts, human_raw
from microsim.modes import RoadKind
from microsim.rng import LOOK, mix64, step_word, unit


@kernel
def mobil(p, a_c, a_new, d_of, left, has_nl, x_nl, v_nl, xi, vi, has_nf, x_nf, v_nf, free_nf, cap_nf, a_nf):
    """MOBIL margin of one candidate change, from scalars only.

    a_c, a_new: the changer's acceleration now and behind its new leader; d_of: the old
    follower's gain; (x, v) of the new leader nl and new follower nf (free_nf, cap_nf: nf's
    free-road term and limit cap; a_nf: its acceleration now behind nl, or nan to work it out).
    Returns incentive - threshold (> 0: change), or -inf if unsafe.
    """
    length = p.veh_length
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


# rows of propose's integer scratch: per candidate (a human who reconsiders), its rank in its
# lane, its insertion index to the right and to the left, and flags (bit `side`, 0 = right,
# 1 = left: the gaps on that side are safe; _HOPEFUL: some side may be worth it); and a list
_K, _J_R, _J_L, _FLAGS, _LIST = 0, 1, 2, 3, 4
CANDIDATE_ROWS = 5  # [-] rows of that scratch (Work.lc_rows)
_HOPEFUL = 4
WINDOW = 8  # [vehicles] neighbour-lane positions compared at once when moving an insertion index


@kernel
def _lane_positions(x, order, count, n_lanes, xs):
    """xs[l, k] = x of rank k of lane l, then WINDOW entries of -inf: the walks read positions in
    lane order from one row rather than through order, and never run past a lane's end."""
    for l in range(n_lanes):
        n = count[l]
        for k in range(n):
            xs[l, k] = x[np.uint64(order[l, k])]
        for k in range(n, n + WINDOW):
            xs[l, k] = -np.inf


@kernel
def _candidates(is_av, order, count, l, p_look, buf, vseed, word):
    """List the ranks of lane l's humans who reconsider this step, front first; returns their
    number. Each human's look is its own uniform at this step (microsim.rng, `word` =
    step_word(s, LOOK)), and only decides whether the counter moves on (the entry is written
    either way): a branch on it would be mispredicted for about every other human."""
    m = 0
    for k in range(count[l]):
        i = np.uint64(order[l, k])
        if is_av[i]:
            continue
        look = p_look >= 1.0 or unit(mix64(vseed[i] + word)) < p_look
        buf[_K, m], buf[_FLAGS, m] = k, 0
        m += look
    return m


@kernel
def _insertion(xs, count, l, tl, length, buf, m):
    """Each candidate's insertion index into lane tl (the number of its vehicles strictly ahead)
    and whether both gaps there are safe (> 0), flag bit `side`.

    Down the lane the index only grows, so it is carried from one candidate to the next, and
    moved by counting how many of the next WINDOW positions are ahead: lanes are sorted, so
    those ahead are a prefix and the count is the move unless it is the whole window (then
    stepped on; the -inf padding ends it). A loop stepping one vehicle at a time ends after a
    varying number of steps, a mispredicted branch per candidate."""
    U = np.uint64  # indices here are never negative: unsigned, they need no wraparound code
    xl, xt, nt = xs[l], xs[tl], count[tl]
    side = 0 if tl < l else 1
    j = U(0)
    for q in range(m):
        xi = xl[U(buf[_K, q])]
        c = U(0)
        for w in range(WINDOW):
            c += U(xt[j + U(w)] > xi)
        j += c
        if c == WINDOW:
            while xt[j] > xi:
                j += U(1)
        ok = ((j == 0) | (xt[max(j, U(1)) - U(1)] - length - xi > 0.0)) & ((j >= nt) | (xi - length - xt[j] > 0.0))
        buf[_J_R + side, q] = j
        buf[_FLAGS, q] |= ok << side


@kernel
def _mark_hopeful(p, x, v, free, cap, a_cmd, is_av, order, count, l, tl, ring, buf, m):
    """Flag the candidates of lane l whose change to lane tl might be taken: a filter, exact in
    the sense that every candidate it leaves unflagged would get a margin <= 0 from `mobil`.

    A margin > 0 needs both gaps > 0, a_new >= -b_safe and the new follower's a_nf_new >= -b_safe
    (the safety tests), and an incentive above the threshold. The incentive is bounded from above
    by replacing each follower's acceleration now by a lower bound (a_cmd when it is known, else
    a_min) and the old follower's after the change by an upper bound: IDM's interaction term is
    >= 0, so a human's command behind any leader is at most bound_human(free, cap), its command
    behind none. Rounding is monotone, so the bound computed with the margin's own operations in
    their order is >= the exact margin; unflagged candidates are never taken.

    Only candidates whose gaps are safe (flagged by `_insertion`; most sides fail) are listed
    and get the IDM terms worked out, in a loop without a branch on the data: a loop that
    branches on these tests mispredicts often, and that, not the arithmetic, was most of the
    phase's cost."""
    length, b_safe = p.veh_length, p.lc_bsafe
    n, nt = count[l], count[tl]
    side = 0 if tl < l else 1
    thr = p.lc_thresh + (p.lc_bias if side == 1 else -p.lc_bias)
    n_gap = 0
    for q in range(m):
        buf[_LIST, n_gap] = q
        n_gap += (buf[_FLAGS, q] >> side) & 1
    # Every index below is a valid position or slot, whether or not the neighbour it stands for
    # exists (a missing one reads a clamped entry, then stands in as the changer's slot): the
    # values are then ignored, never branched around, and unsigned, need no wraparound code.
    U = np.uint64
    o_l, o_t = order[l], order[tl]
    for r in range(n_gap):
        q = U(buf[_LIST, U(r)])
        k, j = U(buf[_K, q]), U(buf[_J_R + side, q])
        i = U(o_l[k])
        xi, vi, a_c = x[i], v[i], a_cmd[i]
        has_of, has_nl, has_nf = k + U(1) < n, j > U(0), j < nt
        of = U(o_l[min(k + U(1), U(n - 1))])
        nl, nf = o_t[max(j, U(1)) - U(1)], o_t[min(j, U(max(nt - 1, 0)))]
        nl, nf = U(nl) if has_nl else i, U(nf) if has_nf else i
        a_of = a_cmd[of]  # loaded whether used or not, so that the choice is a select, not a branch
        d_of_up = bound_human(p, free[of], cap[of]) - (p.a_min if is_av[of] else a_of)
        a_new = bound_human(p, human_raw(p, vi, free[i], has_nl, v[nl], x[nl] - length - xi), cap[i])
        a_nf_new = human_accel_parts(p, v[nf], free[nf], cap[nf], True, vi, xi - length - x[nf])
        a_nf, known = a_cmd[nf], (not is_av[nf]) & (has_nl | (not ring))
        d_nf_up = a_nf_new - (a_nf if known else p.a_min)
        up = ((a_new - a_c) + p.lc_polite * ((d_nf_up if has_nf else 0.0) + (d_of_up if has_of else 0.0))) - thr
        hopeful = (a_new >= -b_safe) & ((not has_nf) | (a_nf_new >= -b_safe)) & (up > 0.0)
        buf[_FLAGS, q] |= hopeful * _HOPEFUL


@kernel
def best_change(p, x, v, free, cap, a_cmd, is_av, order, count, n_lanes, l, k, j_r, j_l, ring):
    """The candidate at rank k of lane l: (target lane or -1, insertion index, new follower or
    -1, a_new, its raw value) of its best change by `mobil`, right first (it wins a tie)."""
    length = p.veh_length
    n = count[l]
    i = order[l, k]
    xi, vi, fi, ci = x[i], v[i], free[i], cap[i]
    # the old follower's gain does not depend on the target lane
    d_of = 0.0
    if k + 1 < n:
        of = order[l, k + 1]
        gap_o = xi - length - x[of]
        if k > 0:
            ol = order[l, k - 1]
            a_o_new = human_accel_parts(p, v[of], free[of], cap[of], True, v[ol], x[ol] - length - x[of])
        else:
            a_o_new = human_accel_parts(p, v[of], free[of], cap[of], False, 0.0, 0.0)
        a_o = a_cmd[of] if not is_av[of] else human_accel_parts(p, v[of], free[of], cap[of], True, vi, gap_o)
        d_of = a_o_new - a_o
    best, best_tl, best_j, best_nf, best_a, best_raw = 0.0, -1, -1, -1, 0.0, 0.0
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
    return best_tl, best_j, best_nf, best_a, best_raw


@kernel
def propose(p, x, v, free, cap, a_cmd, is_av, order, count, vseed, word, n_lanes, prop, prop_tl, prop_j, prop_nf, prop_a,
            prop_raw, buf, xs):
    """Generate phase: humans who reconsider this step propose their best safe, worthwhile change.

    A human follower's acceleration behind its current leader is its command of this step,
    a_cmd, bit for bit (the same function of the same operands), so it is read back rather than
    worked out again; an AV's (its controller's) and that of a ring lane's front vehicle behind
    no one (it follows a lap ahead) are worked out.

    Lane by lane: list the candidates (`_candidates`), find where they would land (`_insertion`),
    flag those a side might be worth it to (`_mark_hopeful`, well under 1 % of them on i210) and
    evaluate only these exactly (`best_change`), in lane order, front first. The proposals are
    those of evaluating every candidate, bit for bit. buf (CANDIDATE_ROWS, N) int32 and xs
    (lanes, N + WINDOW) are scratch (Work.lc_rows, Work.lc_x). Returns the number of proposals."""
    p_look = p.lc_freq * p.dt
    ring = int(p.road_kind) == RoadKind.RING
    n_prop = 0
    _lane_positions(x, order, count, n_lanes, xs)
    for l in range(n_lanes):
        m = _candidates(is_av, order, count, l, p_look, buf, vseed, word)
        for tl in (l - 1, l + 1):
            if 0 <= tl < n_lanes:
                _insertion(xs, count, l, tl, p.veh_length, buf, m)
                _mark_hopeful(p, x, v, free, cap, a_cmd, is_av, order, count, l, tl, ring, buf, m)
        for q in range(m):
            if not buf[_FLAGS, q] & _HOPEFUL:
                continue
            tl, j, nf, a_new, raw = best_change(p, x, v, free, cap, a_cmd, is_av, order, count, n_lanes, l,
                                                 buf[_K, q], buf[_J_R, q], buf[_J_L, q], ring)
            n_prop = _add_proposal(order[l, buf[_K, q]], tl, j, nf, a_new, raw, prop, prop_tl, prop_j, prop_nf,
                                   prop_a, prop_raw, n_prop)
    return n_prop


@kernel
def _accel_in(p, geo, tl, v, free, cap, has, v_l, gap, x):
    """(raw, bounded) noise-free human command in lane tl at x behind (v_l, gap) if has, under tl's end."""
    raw = LE.raw_under_end(p, v, free, has, v_l, gap, x, LE.interval(geo, tl, x)[1])
    return raw, bound_human(p, raw, cap)


@kernel
def best_change_geo(p, geo, x, v, free, cap, a_cmd, is_av, order, count, n_lanes, l, k):
    """`best_change` on a road of segments (docs/model.md section 4): neighbours count only within
    their interval, lane ends are standing leaders, a target lane must hold the whole vehicle, and
    within lc_mand of its lane's end a vehicle must change (towards a lane that continues past it),
    with politeness and threshold fading and the urgency growing as the end nears."""
    length = p.veh_length
    n = count[l]
    i = order[l, k]
    xi, vi, fi, ci = x[i], v[i], free[i], cap[i]
    s_c, e_c = LE.interval(geo, l, xi)
    u = LE.urgency(p, xi, e_c)
    must = LE.mandatory(p, xi, e_c)
    d_of = 0.0
    if k + 1 < n and x[order[l, k + 1]] >= s_c:  # the old follower, if on the changer's stretch
        of = order[l, k + 1]
        has_ol = k > 0 and x[order[l, k - 1]] < e_c
        ol = order[l, k - 1] if has_ol else i
        _, a_o_new = _accel_in(p, geo, l, v[of], free[of], cap[of], has_ol, v[ol], x[ol] - length - x[of], x[of])
        if is_av[of]:
            _, a_o = _accel_in(p, geo, l, v[of], free[of], cap[of], True, vi, xi - length - x[of], x[of])
        else:
            a_o = a_cmd[of]
        d_of = a_o_new - a_o
    best, best_tl, best_j, best_nf, best_a, best_raw = 0.0, -1, -1, -1, 0.0, 0.0
    for side in range(2):
        tl = l - 1 if side == 0 else l + 1
        if tl < 0 or tl >= n_lanes:
            continue
        s_t, e_t = LE.interval(geo, tl, xi)
        if not (xi + length < e_t) or (must and not e_t > e_c):  # nan fails both: no lane here
            continue
        if not must and (LE.urgency(p, xi, e_t) >= YIELD_URGENCY or (e_t < np.inf and p.lc_into_end == 0.0)):
            continue  # by choice never into the zone others yield to, nor into a lane that ends if kept apart
        nt = count[tl]
        j = insertion_index(order[tl], nt, x, xi)  # its vehicles strictly ahead, by bisection (lanes are sorted)
        has_nl = j > 0 and x[order[tl, j - 1]] < e_t
        has_nf = j < nt and x[order[tl, j]] >= s_t
        nl = order[tl, j - 1] if has_nl else i
        nf = order[tl, j] if has_nf else i
        if has_nl and x[nl] - length - xi <= 0.0:
            continue
        if has_nf and xi - length - x[nf] <= 0.0:
            continue
        raw, a_new = _accel_in(p, geo, tl, vi, fi, ci, has_nl, v[nl], x[nl] - length - xi, xi)
        if a_new < -p.lc_bsafe:
            continue
        d_nf = 0.0
        if has_nf:
            _, a_nf_new = _accel_in(p, geo, tl, v[nf], free[nf], cap[nf], True, vi, xi - length - x[nf], x[nf])
            if a_nf_new < -p.lc_bsafe:
                continue
            if is_av[nf]:
                _, a_nf = _accel_in(p, geo, tl, v[nf], free[nf], cap[nf], has_nl, v[nl], x[nl] - length - x[nf],
                                    x[nf])
            else:
                a_nf = a_cmd[nf]
            d_nf = a_nf_new - a_nf
        thr = p.lc_thresh + (p.lc_bias if side == 1 else -p.lc_bias)
        # MOBIL's margin weighted down as the end nears, the urgency's weighted up: at the end any
        # safe change is taken (a vehicle stopped there gains nothing by changing, yet must)
        gain = (a_new - a_cmd[i]) + p.lc_polite * (d_nf + d_of)
        margin = (1.0 - u) * (gain - thr) + u * p.lc_urgency
        if margin > best:
            best, best_tl, best_j, best_nf, best_a, best_raw = margin, tl, j, (nf if has_nf else -1), a_new, raw
    return best_tl, best_j, best_nf, best_a, best_raw


@kernel
def propose_geo(p, geo, x, v, free, cap, a_cmd, is_av, order, count, vseed, word, n_lanes, prop, prop_tl, prop_j, prop_nf,
                prop_a, prop_raw, buf, xs):
    """`propose` on a road of segments: every human who reconsiders (its own look at the step) and
    every vehicle within lc_mand of its lane's end is evaluated exactly by
    `best_change_geo`, in lane order, front first. A lane that, like its neighbours, runs the whole
    road is the straight road's: there `best_change_geo` is `best_change`, so its candidates go
    through `propose`'s exact filter instead (the same proposals, bit for bit, for a fraction of
    the work). Returns the number of proposals."""
    p_look = p.lc_freq * p.dt
    n_prop = 0
    _lane_positions(x, order, count, n_lanes, xs)
    for l in range(n_lanes):
        if (LE.full_lane(geo, l) and (l == 0 or LE.full_lane(geo, l - 1))
                and (l + 1 == n_lanes or LE.full_lane(geo, l + 1))):
            m = _candidates(is_av, order, count, l, p_look, buf, vseed, word)
            for tl in (l - 1, l + 1):
                if 0 <= tl < n_lanes:
                    _insertion(xs, count, l, tl, p.veh_length, buf, m)
                    _mark_hopeful(p, x, v, free, cap, a_cmd, is_av, order, count, l, tl, False, buf, m)
            for q in range(m):
                if buf[_FLAGS, q] & _HOPEFUL:
                    tl, j, nf, a_new, raw = best_change(p, x, v, free, cap, a_cmd, is_av, order, count, n_lanes, l,
                                                         buf[_K, q], buf[_J_R, q], buf[_J_L, q], False)
                    n_prop = _add_proposal(order[l, buf[_K, q]], tl, j, nf, a_new, raw, prop, prop_tl, prop_j,
                                           prop_nf, prop_a, prop_raw, n_prop)
            continue
        ends = LE.has_end(geo, l)
        for k in range(count[l]):
            i = order[l, k]
            look = False
            if not is_av[i]:
                look = p_look >= 1.0 or unit(mix64(vseed[i] + word)) < p_look
            if not look and not (ends and LE.mandatory(p, x[i], LE.interval(geo, l, x[i])[1])):
                continue
            tl, j, nf, a_new, raw = best_change_geo(p, geo, x, v, free, cap, a_cmd, is_av, order, count, n_lanes, l, k)
            n_prop = _add_proposal(i, tl, j, nf, a_new, raw, prop, prop_tl, prop_j, prop_nf, prop_a, prop_raw, n_prop)
    return n_prop


@kernel
def _add_proposal(i, tl, j, nf, a_new, raw, prop, prop_tl, prop_j, prop_nf, prop_a, prop_raw, n_prop):
    """Append slot i's change to lane tl (if any, tl >= 0) to the proposals; returns their number."""
    if tl < 0:
        return n_prop
    prop[n_prop], prop_tl[n_prop], prop_j[n_prop] = i, tl, j
    prop_nf[n_prop], prop_a[n_prop], prop_raw[n_prop] = nf, a_new, raw
    return n_prop + 1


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
def lane_changes(p, geo, b, st, wk, n_lanes):
    """Generate proposals for humans who reconsider this step, then apply them without conflicts.
    wk.lane_moved[b, l] = 1 for each lane rebuilt (every lane whose order or accelerations changed)."""
    x, lane = st.x[b], st.lane[b]
    moved = wk.lane_moved[b]
    moved[:] = 0
    prop, prop_tl, prop_a, prop_raw = wk.prop[b], wk.prop_tl[b], wk.prop_a[b], wk.prop_raw[b]
    vseed, word = st.vseed[b], step_word(st.step[b], LOOK)  # the looks' coordinates (microsim.rng)
    if p.geo > 0.0:
        n_prop = propose_geo(p, geo, x, st.v[b], wk.free_term[b], wk.cap[b], wk.a_cmd[b], st.is_av[b], st.order[b],
                             st.count[b], vseed, word, n_lanes, prop, prop_tl, wk.prop_j[b], wk.prop_nf[b], prop_a, prop_raw,
                             wk.lc_rows[b], wk.lc_x[b])
    else:
        n_prop = propose(p, x, st.v[b], wk.free_term[b], wk.cap[b], wk.a_cmd[b], st.is_av[b], st.order[b],
                         st.count[b], vseed, word, n_lanes, prop, prop_tl, wk.prop_j[b], wk.prop_nf[b], prop_a, prop_raw,
                         wk.lc_rows[b], wk.lc_x[b])
    if n_prop == 0:
        return
    n_acc, n_refused = resolve(prop, prop_tl, wk.prop_j[b], wk.prop_nf[b], prop_a, prop_raw, n_prop)
    if st.step[b] >= p.warmup_steps:
        st.acc[b, ACC.LANE_CHANGES] += n_acc
        st.acc[b, ACC.LC_CONFLICTS] += n_refused
    for m in range(n_acc):
        i = prop[m]
        lane[i] = prop_tl[m]
        st.wait[b, i] = 0.0
        wk.a_cmd[b, i] = prop_a[m]
        wk.a_raw[b, i] = prop_raw[m]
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
            moved[l] = 1
            st.count[b, l] = rebuild_lane(st.order[b, l], st.count[b, l], l, lane, x, inc, n_inc, wk.tmp[b])
