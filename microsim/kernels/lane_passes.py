"""The passes of a step over one lane's vehicles, held contiguous in lane order (front first).

The step (microsim/kernels/step.py) loads a lane's positions, speeds and AV flags from their
slots into the rows of `Work.rows` and `Work.row_flags` (`load`: gathers, or copies where the
slots are consecutive, as a ring's are), runs the passes below over them, and stores the results
back (`store`). With lane changes between the accelerations and the move, a lane that fits in one
run keeps rows of its own across them. Two rules make the passes fast, both measured (the
figures: docs/performance-log.md; each pass's cost now: benchmarks/RESULTS.md):

- A uniform pass is a loop with no call, no branch on the data (selects only), no reduction,
  and at most three arrays written, so LLVM vectorises it; the scalar loop was far slower. The
  same IDM loop writing four arrays (with the caps) was slower still than the scalar one; more
  arrays written need more run-time alias checks, the likely cause.
- A sequential pass has few live values and its calls only on rare paths. In one big loop, a
  call anywhere (the safety bound, the ziggurat's edge, an AV's controller) makes every
  floating-point value live across it go to the stack: the profile showed the step's sums
  and the random stream's four words reloaded and stored back for every vehicle.

The work that couples a vehicle to its leader's *new* state, the safety bound, stays
sequential but is rarely needed: `moves` integrates every vehicle as if unbounded and
`bound_holds` tests the bound against the leader's unbounded step. Only a vehicle that fails
the test, or whose leader was bounded, is stepped again, in order, by `safe_step` (`settle`);
every other one's unbounded step is what `safe_step` would return, bit for bit.
"""
import numpy as np

from microsim.jit_cache import kernel
from microsim.kernels.integrate import ballistic, safe_step
from microsim.kernels.longitudinal import bound_human, cap_accel, clip_accel, free_accel, human_raw, limit_cap
from microsim.modes import RoadKind
from microsim.rng import mix64, normal_edge, normal_fast

LANE_RUN = 512  # [vehicles] a lane is stepped in runs of this many, so that its rows (14 x 4 KB) stay in cache
# rows of Work.rows[b, r] (a set of rows per lane of a multi-lane road, and one shared): each row one
# quantity of the lane being stepped, in lane order
X, V, FREE, CAP, RAW, A_CMD, A_TOT, EPS, X_NEW, V_NEW, A_MET, A_REAL, FUEL1, FUEL2, END = range(15)
LANE_ROWS = 15  # END: the end of each vehicle's lane interval, on a lane that ends (microsim/kernels/lane_ends.py)
# columns of Work.slot_rec: what the accelerations phase leaves in each slot's record for MOBIL and
# the move after the lane changes (Work.a_cmd, ... are views of them)
REC_A_CMD, REC_A_RAW, REC_NOISE, REC_FREE, REC_CAP = range(5)
REC_COLS = 8  # [-] 64 bytes: one cache line
# entries of Work.eval_sums: a step's sums over its evaluated vehicle-steps (evaluation_sums)
SUM_V, SUM_V2, SUM_A, SUM_FUEL1, SUM_FUEL2, SUM_D, SUM_A_REAL, SUM_V_APPR, SUM_RAW = range(9)
N_SUMS = 9
# The sums are exact: each value is rounded to a fixed point, a whole number of 1/FINE_SCALE of its
# unit (1/WIDE_SCALE for v^2 and the raw command), below FINE_TOP (WIDE_TOP), to which a larger value
# is clipped, and added as an int64, so a sum is the same in any order and a loop of them vectorises
# without reassociating floating point. Scale x top = 2^42 on both grids, so a step of up to
# MAX_VEHICLES evaluated vehicles cannot overflow; the rounding is at most half a grid step per value
# (2^-33, 2^-27 of the unit), unbiased, far below any digit a metric reports.
FINE_SCALE, FINE_TOP = 2.0**32, 2.0**10  # [1/unit], [unit] speeds, |accelerations|, fuel rates, distances
WIDE_SCALE, WIDE_TOP = 2.0**26, 2.0**16  # [1/unit], [unit] v^2 and the raw command
MAX_VEHICLES = 2**20  # [-] evaluated vehicles a scenario's step can sum
# rows of Work.row_flags
AV, OK, CODE, MISS = range(4)
FLAG_ROWS = 4


@kernel
def gather(order_l, n, a, b, c, a_l, b_l, c_l):
    """a_l[k], b_l[k], c_l[k] = a, b, c of the lane's k-th vehicle (three per loop: more arrays
    than that would take the loop's pointers out of registers)."""
    for k in range(n):
        i = np.uint32(order_l[k])  # unsigned: no wraparound code for negative indices
        a_l[k], b_l[k], c_l[k] = a[i], b[i], c[i]


@kernel
def scatter(order_l, n, a_l, b_l, c_l, a, b, c):
    """a, b, c of the lane's k-th vehicle = a_l[k], b_l[k], c_l[k]."""
    for k in range(n):
        i = np.uint32(order_l[k])
        a[i], b[i], c[i] = a_l[k], b_l[k], c_l[k]


@kernel
def is_run(order_l, n):
    """The lane's first n vehicles sit in consecutive slots, front first (a ring's lane keeps
    the slots it was filled in, since its vehicles never overtake)."""
    i0 = order_l[0]
    ok = True
    for k in range(n):
        ok &= order_l[k] == i0 + k  # no early exit: the loop vectorises
    return ok


@kernel
def load(order_l, n, a, b, c, a_l, b_l, c_l):
    """gather, as unit-stride copies that vectorise when the vehicles sit in consecutive slots, where
    a gather's indexed loads do not (its cost: `benchmarks.lane_passes`, benchmarks/RESULTS.md).
    Returns whether they do, for `store`."""
    if not is_run(order_l, n):
        gather(order_l, n, a, b, c, a_l, b_l, c_l)
        return False
    i0 = np.uint32(order_l[0])
    for k in range(n):
        a_l[k], b_l[k], c_l[k] = a[i0 + k], b[i0 + k], c[i0 + k]
    return True


@kernel
def store(run_slots, order_l, n, a_l, b_l, c_l, a, b, c):
    """scatter, as copies if `load` found consecutive slots."""
    if not run_slots:
        scatter(order_l, n, a_l, b_l, c_l, a, b, c)
        return
    i0 = np.uint32(order_l[0])
    for k in range(n):
        a[i0 + k], b[i0 + k], c[i0 + k] = a_l[k], b_l[k], c_l[k]


@kernel
def scatter_record(order_l, n, fr, cp, eps, ac, rw, rec):
    """What MOBIL and the move after the lane changes read, into each slot's record (Work.slot_rec)."""
    for k in range(n):
        i = np.uint32(order_l[k])
        rec[i, REC_FREE], rec[i, REC_CAP], rec[i, REC_NOISE] = fr[k], cp[k], eps[k]
        rec[i, REC_A_CMD], rec[i, REC_A_RAW] = ac[k], rw[k]


@kernel
def gather_record(order_l, n, rec, ac, eps, rw):
    """The accelerations after the lane changes, from the slots' records into lane order."""
    for k in range(n):
        i = np.uint32(order_l[k])
        ac[k], eps[k], rw[k] = rec[i, REC_A_CMD], rec[i, REC_NOISE], rec[i, REC_A_RAW]


@kernel
def human_accels(p, xs, vs, n, has0, x0, v0, free, raw):
    """Every vehicle's IDM free-road term and raw IDM acceleration behind the one ahead of it
    (an AV's are replaced later). Vehicle 0's leader is (x0, v0) if has0, else it has none."""
    length = p.veh_length
    if n == 0:
        return
    f0 = free_accel(p, xs[0], vs[0])
    free[0] = f0
    raw[0] = human_raw(p, vs[0], f0, has0, v0, x0 - length - xs[0])
    for k in range(1, n):
        xi, vi = xs[k], vs[k]
        fk = free_accel(p, xi, vi)
        free[k] = fk
        raw[k] = human_raw(p, vi, fk, True, vs[k - 1], xs[k - 1] - length - xi)


@kernel
def approach_caps(p, xs, vs, n, cap):
    """The approach rule's acceleration cap of every vehicle (+inf where it does not apply)."""
    for k in range(n):
        cap[k] = cap_accel(p, xs[k], vs[k])


@kernel
def bounded(p, rw, cp, n, ac):
    """The human command: the raw one under the approach rule and the vehicle bounds."""
    for k in range(n):
        ac[k] = bound_human(p, rw[k], cp[k])


@kernel
def stream_seeds(order_l, n, run_slots, vseed, row):
    """The lane's first n vehicles' stream seeds (State.vseed) in lane order: a view of vseed
    where their slots are consecutive (run_slots), else gathered into row. A gather inside the
    noise's loop would keep it from vectorising."""
    if run_slots:
        i0 = np.uint32(order_l[0])
        return vseed[i0:i0 + np.uint32(n)]
    for k in range(n):
        row[k] = vseed[np.uint32(order_l[k])]
    return row[:n]


@kernel
def noise_draws(p, xs, avs, seeds, n, sig, word, eps, miss):
    """eps[k] = sig * N(0, 1) for every vehicle but the AVs inside the control range: vehicle k's
    own draw at this step (microsim.rng: seeds from `stream_seeds`, `word` = step_word(s, NOISE)),
    on the ziggurat's fast path in a loop that vectorises; the few draws that miss it are flagged
    and finished after, by the exact edge path. Every value is a function of (key, vid, step)."""
    ring = int(p.road_kind) == RoadKind.RING  # every position is in the control range
    c0, c1 = p.ctrl_start, p.ctrl_end
    n_miss = 0
    for k in range(n):
        z, hit = normal_fast(mix64(seeds[k] + word))
        quiet = avs[k] and (ring or (c0 <= xs[k] < c1))
        eps[k] = 0.0 if quiet else sig * z
        m = not (hit or quiet)
        miss[k] = m
        n_miss += m
    k = 0
    while n_miss > 0:
        if miss[k]:
            eps[k] = sig * normal_edge(mix64(seeds[k] + word))
            n_miss -= 1
        k += 1


@kernel
def applied(p, ac, eps, n, at):
    """The applied acceleration: the command plus the noise, within the vehicle bounds."""
    for k in range(n):
        at[k] = clip_accel(p, ac[k] + eps[k])


@kernel
def capped(p, xs, vs, n, ac, at):
    """The hard speed cap of road.limit_model = cap on the noise-free and the applied
    accelerations, then the vehicle bounds again (Flow's failsafes); no change under "desired"."""
    for k in range(n):
        lim = limit_cap(p, xs[k], vs[k])
        at[k] = clip_accel(p, min(at[k], lim))
        ac[k] = clip_accel(p, min(ac[k], lim))


@kernel
def moves(p, xs, vs, at, n, xn, vn):
    """Every vehicle's ballistic step as if the safety bound did not bind."""
    dt = p.dt
    for k in range(n):
        xn[k], vn[k] = ballistic(xs[k], vs[k], at[k], dt)


@kernel
def bound_holds(p, xn, vn, n, has0, x0, v0, ok):
    """ok[k] = 1 where vehicle k's unbounded step keeps the safety bound behind its leader's
    unbounded step (vehicle 0: behind (x0, v0) if has0), with safe_step's test and operations."""
    length, b_e = p.veh_length, p.b_emerg
    if n == 0:
        return
    g = x0 - length - xn[0]
    ok[0] = (not has0) or (g >= 0.0 and vn[0] * vn[0] <= v0 * v0 + 2.0 * b_e * g)
    for k in range(1, n):
        g = xn[k - 1] - length - xn[k]
        ok[k] = g >= 0.0 and vn[k] * vn[k] <= vn[k - 1] * vn[k - 1] + 2.0 * b_e * g


@kernel
def settle(p, xs, vs, at, ac, ok, n, has0, x0, v0, xn, vn, am, code):
    """The safety bound, in lane order: a vehicle whose unbounded step breaks it, or whose
    leader's step was bounded, is stepped by safe_step behind its leader's final state. am[k]
    is the metric acceleration: the command, or less if the bound held the vehicle back.
    Returns the counts of bounded steps, hard stops and collisions."""
    dt, length, b_e = p.dt, p.veh_length, p.b_emerg
    n_safe, n_hard, n_coll = 0, 0, 0
    c = 0
    for k in range(n):
        a_m = ac[k]
        if ok[k] == 0 or c > 0:
            x_l, v_l = (xn[k - 1], vn[k - 1]) if k > 0 else (x0, v0)
            x_new, v_new, c = safe_step(xs[k], vs[k], at[k], dt, k > 0 or has0, x_l, v_l, length, b_e)
            xn[k], vn[k] = x_new, v_new
            if c > 0:
                n_safe += 1
                a_m = min(a_m, (v_new - vs[k]) / dt)
                n_hard += c == 2
                n_coll += c == 3
        am[k], code[k] = a_m, c
    return n_safe, n_hard, n_coll


@kernel
def control_range(p, xs, n):
    """(k0, k1): the lane's vehicles in the control range are k0 <= k < k1, a run since the lane
    is sorted front first (all of them on a ring)."""
    if int(p.road_kind) == RoadKind.RING:
        return 0, n
    k0 = 0
    while k0 < n and xs[k0] >= p.ctrl_end:
        k0 += 1
    k1 = k0
    while k1 < n and xs[k1] >= p.ctrl_start:
        k1 += 1
    return k0, k1


@kernel
def realised(p, vs, vn, n, ar):
    """The realised |acceleration| over the step of every vehicle (a division: vectorised here,
    it would hold up the sums' loop)."""
    dt = p.dt
    for k in range(n):
        ar[k] = abs((vn[k] - vs[k]) / dt)


@kernel
def fixed(x, scale, top):
    """x >= 0 as a whole number of 1/scale, rounded half up, after clipping at top (NaN counts as top)."""
    return np.int64(min(x, top) * scale + 0.5)


@kernel
def evaluation_sums(p, m, xs, vs, xn, ar, am, rw, avs, f1, f2, sums, full):
    """Add m evaluated vehicle-steps (views of the lane's rows) to the step's exact sums (int64 in
    fixed point: FINE_SCALE, WIDE_SCALE): speed, its square, |metric acceleration|, the two fuel rates, distance,
    realised |acceleration|, approach-zone speed, |raw command|; and count the AVs and those in the
    approach zone. With `full` None (sim.metrics = lean) only speed, |metric acceleration|, fuel and
    distance are summed and the AVs counted, and ar is not read: the rest is pruned at compile time.
    Returns (AVs, in the approach zone)."""
    x_appr = p.approach_start
    s_v, s_v2, s_a, s_f1, s_f2 = sums[SUM_V], sums[SUM_V2], sums[SUM_A], sums[SUM_FUEL1], sums[SUM_FUEL2]
    s_d, s_ar, s_ap, s_r = sums[SUM_D], sums[SUM_A_REAL], sums[SUM_V_APPR], sums[SUM_RAW]
    n_av, n_appr = 0, 0
    for k in range(m):
        vk, xk = vs[k], xs[k]
        appr = xk >= x_appr  # the control range ends where the slow segment starts
        q_v = fixed(vk, FINE_SCALE, FINE_TOP)
        s_v += q_v
        s_a += fixed(abs(am[k]), FINE_SCALE, FINE_TOP)
        s_f1 += fixed(f1[k], FINE_SCALE, FINE_TOP)
        s_f2 += fixed(f2[k], FINE_SCALE, FINE_TOP)
        s_d += fixed(xn[k] - xk, FINE_SCALE, FINE_TOP)
        n_av += avs[k]
        if full is not None:
            s_v2 += fixed(vk * vk, WIDE_SCALE, WIDE_TOP)
            s_ar += fixed(ar[k], FINE_SCALE, FINE_TOP)
            s_ap += q_v if appr else 0
            s_r += fixed(abs(rw[k]), WIDE_SCALE, WIDE_TOP)
            n_appr += appr
    sums[SUM_V], sums[SUM_V2], sums[SUM_A], sums[SUM_FUEL1], sums[SUM_FUEL2] = s_v, s_v2, s_a, s_f1, s_f2
    sums[SUM_D], sums[SUM_A_REAL], sums[SUM_V_APPR], sums[SUM_RAW] = s_d, s_ar, s_ap, s_r
    return n_av, n_appr
