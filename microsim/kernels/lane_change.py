"""MOBIL-like lane changes (Kesting, Treiber, Helbing 2007), REFERENCE.md section 3.

Two phases, as in pynndescent's generate/apply: proposals are computed from a read-only view
of the lanes, then applied so that no two vehicles take the same gap in one step. Since the
only other effect of a step's changes is to remove vehicles from lanes, an accepted change
keeps the gaps its safety check saw, and can never create an overlap.
"""
import numba as nb
import numpy as np

from microsim import accumulators as ACC
from microsim.kernels.lanes import insertion_index, rebuild_lane
from microsim.kernels.longitudinal import clip_accel, human_accel
from microsim.params import DT, LC_BIAS, LC_BSAFE, LC_FREQ, LC_POLITE, LC_THRESH, LEN, WARMUP_STEPS
from microsim.rng import uniform


@nb.njit(cache=True)
def _accel_behind(P, b, st, f, lead):
    """Noise-free IDM acceleration of vehicle f if `lead` (-1: none) were its leader."""
    if lead < 0:
        return human_accel(P, b, st.x[b, f], st.v[b, f], False, 0.0, 0.0)
    gap = st.x[b, lead] - P[b, LEN] - st.x[b, f]
    return human_accel(P, b, st.x[b, f], st.v[b, f], True, st.v[b, lead], gap)


@nb.njit(cache=True)
def mobil(P, b, st, l, k, a_c, tl):
    """MOBIL for the vehicle at position k of lane l moving to lane tl.

    Returns (margin, j, a_new): margin = incentive - threshold (> 0 means change), j the insertion
    index in tl, a_new its acceleration there. margin = -inf if unsafe.
    """
    order, x, v, length = st.order[b], st.x[b], st.v[b], P[b, LEN]
    i = order[l, k]
    xi = x[i]
    nt = st.count[b, tl]
    j = insertion_index(order[tl], nt, x, xi)
    nl = order[tl, j - 1] if j > 0 else -1
    nf = order[tl, j] if j < nt else -1
    if nl >= 0 and x[nl] - length - xi <= 0.0:
        return -np.inf, j, 0.0
    if nf >= 0 and xi - length - x[nf] <= 0.0:
        return -np.inf, j, 0.0
    bsafe = P[b, LC_BSAFE]
    a_new = _accel_behind(P, b, st, i, nl)
    if a_new < -bsafe:
        return -np.inf, j, 0.0
    d_nf = 0.0
    if nf >= 0:
        a_nf_new = _accel_behind(P, b, st, nf, i)
        if a_nf_new < -bsafe:
            return -np.inf, j, 0.0
        d_nf = a_nf_new - _accel_behind(P, b, st, nf, nl)
    d_of = 0.0
    n = st.count[b, l]
    if k + 1 < n:
        of = order[l, k + 1]
        ol = order[l, k - 1] if k > 0 else -1
        d_of = _accel_behind(P, b, st, of, ol) - _accel_behind(P, b, st, of, i)
    gain = (a_new - a_c) + P[b, LC_POLITE] * (d_nf + d_of)
    thr = P[b, LC_THRESH] + (P[b, LC_BIAS] if tl > l else -P[b, LC_BIAS])
    return gain - thr, j, a_new


@nb.njit(cache=True)
def lane_changes(P, b, st, wk, n_lanes):
    """Generate proposals for humans who reconsider this step, then apply them without conflicts."""
    p_look = P[b, LC_FREQ] * P[b, DT]
    rs = st.rng[b]
    n_prop = 0
    for l in range(n_lanes):
        for k in range(st.count[b, l]):
            i = st.order[b, l, k]
            if st.is_av[b, i]:
                continue
            if p_look < 1.0 and uniform(rs) >= p_look:
                continue
            best, best_tl, best_j, best_a = 0.0, -1, -1, 0.0
            for tl in (l - 1, l + 1):  # right first: on a tie the keep-right move wins
                if tl < 0 or tl >= n_lanes:
                    continue
                margin, j, a_new = mobil(P, b, st, l, k, wk.a_cmd[b, i], tl)
                if margin > best:
                    best, best_tl, best_j, best_a = margin, tl, j, a_new
            if best_tl >= 0:
                wk.prop[b, n_prop] = i
                wk.prop_tl[b, n_prop] = best_tl
                wk.prop_j[b, n_prop] = best_j
                wk.prop_a[b, n_prop] = best_a
                n_prop += 1
    if n_prop == 0:
        return
    eval_window = st.step[b] >= P[b, WARMUP_STEPS]
    # apply: the first proposal (lane order, front first) to claim a gap (target lane, index) gets it
    n_acc = 0
    for p in range(n_prop):
        tl, j = wk.prop_tl[b, p], wk.prop_j[b, p]
        taken = False
        for q in range(n_acc):
            if wk.prop_tl[b, q] == tl and wk.prop_j[b, q] == j:
                taken = True
                break
        if taken:
            if eval_window:
                st.acc[b, ACC.LC_CONFLICTS] += 1.0
            continue
        wk.prop[b, n_acc] = wk.prop[b, p]
        wk.prop_tl[b, n_acc] = tl
        wk.prop_j[b, n_acc] = j
        wk.prop_a[b, n_acc] = wk.prop_a[b, p]
        n_acc += 1
    for p in range(n_acc):
        i = wk.prop[b, p]
        st.lane[b, i] = wk.prop_tl[b, p]
        wk.a_cmd[b, i] = wk.prop_a[b, p]
        wk.a_tot[b, i] = clip_accel(P, b, wk.prop_a[b, p] + wk.noise[b, i])
    if eval_window:
        st.acc[b, ACC.LANE_CHANGES] += n_acc
    for l in range(n_lanes):
        n_inc = 0
        touched = False
        for p in range(n_acc):
            if wk.prop_tl[b, p] == l:
                wk.inc[b, n_inc] = wk.prop[b, p]
                n_inc += 1
            if wk.prop_tl[b, p] == l or wk.prop_tl[b, p] == l - 1 or wk.prop_tl[b, p] == l + 1:
                touched = True
        if touched:
            st.count[b, l] = rebuild_lane(st.order[b, l], st.count[b, l], l, st.lane[b], st.x[b],
                                          wk.inc[b], n_inc, wk.tmp[b])
