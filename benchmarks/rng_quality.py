"""The random numbers' quality at scale: the counter-based generator (microsim/rng.py) tested on 1e9 of its draws.

    python -m benchmarks.rng_quality [--out DIR] [--draws N] [--quick] [--threads T]

Draws are laid out as the simulator uses them: vehicles vid = 0 .. V-1 (V = VEHICLES) at steps
s = 0 .. S-1 of KEYS scenario keys (scenario_key of seeds SEED, SEED+1, ...), the NOISE draw
u = vehicle_draw(key, vid, step_word(s, NOISE)) turned into a normal by the ziggurat, and the LOOK
draw of the same (key, vid, s) into a uniform by rng.unit. S is --draws / (KEYS V), rounded up to
whole chunks (default 1e9 normals, at most 1e10; --quick 1e7, smaller chunks, 10,000 points per
exp/log set). One pass streams through the draws in chunks of CHUNK_STEPS steps of all vehicles
(1e6 draws; 1e5 with --quick), T worker threads (default 2, never more than NUMBA_NUM_THREADS)
each running compiled kernels that release the GIL; nothing but a chunk is ever held. Sections:

1. Normals: mean, variance, skewness and excess kurtosis against 0, 1, 0, 0 (z = error / its
   standard error); chi-square on 4096 and on 65536 equiprobable bins (edges: normal quantiles
   worked out with mpmath), p by the Wilson-Hilferty approximation; P(|Z| > k) for k = 1..5 and
   P(Z > 5), P(Z < -5) against the exact values (binomial z; an exact Poisson p where fewer than
   1000 are expected); Kolmogorov-Smirnov and Anderson-Darling statistics, exact, on every chunk
   sorted (numpy), their mean against the known one (KS: sqrt(pi/2) ln 2 of sqrt(n) D, AD: 1) and
   the chunk p-values' uniformity (a KS test of them: Kolmogorov's asymptotic series with
   Stephens' correction for KS, Marsaglia & Marsaglia's 2004 ADinf for AD); a binned KS on all
   draws, the sup over the 65535 fine bin edges (conservative: its p is an upper bound).
2. Uniforms: the LOOK draws' mean, variance (against 1/2, 1/12), chi-square on 4096 bins and a
   binned KS; serial tests, each a sum of products of standardised values over n pairs (z = sum /
   sqrt(n), exact under independence): NOISE against LOOK of the same vehicle and step (the normal
   against the uniform, and the two raw draws as uniforms), steps s and s+1 of one vehicle and vids
   i and i+1 at one step (the normals, their squares (z^2 - 1) / sqrt(2), the uniforms), and the
   LOOK uniform of the same (vid, s) under two keys. The scenario stream (rng.uniform and
   rng.exponential on a row) on draws/10 of its draws: moments, chi-square, lag-1 correlation.
3. The edge path: the fraction of draws that miss the fast path (exact from the tables, KN: about
   2.76 %), that land in the base strip's tail on the first try, that the wedge test rejects (so
   the edge path draws again: 1 - sqrt(pi/2) / (128 V), about 1.2 %) and the fraction beyond R.
4. exp_neg on [-R^2/2, 0] (and on its whole domain [-700, 0]) and log_unit on [2^-54, 1] (tiny u
   down to unit_open's least value 2^-54, no subnormals; and on [2^-1022, 1]) against mpmath at 40
   digits, in ulps of the exact value: max and mean |error|, the share correctly rounded, against
   the bound that microsim/rng.py documents (1.2 ulp); the host libm's errors alongside.
5. Wall time of the pass and draws per second, and the generator alone (normals, raw 64-bit
   draws) on one thread.

Verdicts: a z-test passes when |z| < 5, a p-value test when p > 1e-4, an ulp bound when max <= ULP_BOUND (1.2).
It is a report, not a gate: it prints every verdict and a summary line naming any failure, and
always exits 0. Writes DIR/rng_quality.json and DIR/rng_quality.txt.
"""
import math
import statistics
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import mpmath
import numba as nb
import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import load_average, machine_info
from benchmarks.report import finish, log
from microsim import rng
from microsim.output.table import render
from microsim.ziggurat_tables import FN, KN, R, V as LAYER_AREA

VEHICLES = 10_000     # [-] vids 0 .. V-1 of each key
KEYS = 4              # [-] scenario keys
SEED = 20240601       # [-] the first key's seed
CHUNK_STEPS = 100     # [-] steps per chunk: V * 100 = 1e6 draws (KS / AD sample size)
QUICK_CHUNK_STEPS = 10
DEFAULT_DRAWS, QUICK_DRAWS, MAX_DRAWS = 10**9, 10**7, 10**10
N_FINE = 65536        # [-] equiprobable normal bins (a power of two: the binary search's steps)
N_COARSE = 4096       # [-] the chi-square's bins, 16 fine ones each; also the uniforms' bins
GUIDE_CELLS = 2**17   # [-] cells of the guide table to the fine bins, over [GUIDE_LO, -GUIDE_LO]
GUIDE_LO = -6.0
GUIDE_SCALE = GUIDE_CELLS / (-2.0 * GUIDE_LO)  # [1/-] cells per unit of z
ULP_POINTS, QUICK_ULP_POINTS = 100_000, 10_000
Z_PASS, P_PASS, ULP_BOUND = 5.0, 1e-4, 1.2  # ULP_BOUND: microsim/rng.py's exp_neg and log_unit [ulp]
POISSON_BELOW = 1000.0  # [-] expected count below which a count's p is the exact Poisson one
SQRT12 = math.sqrt(12.0)
INV_SQRT2 = 1.0 / math.sqrt(2.0)

# float accumulators of a chunk
(Z1, Z2, Z3, Z4, U1, U2, C_ZU, C_BITS, C_ZSTEP, C_Z2STEP, C_USTEP, C_ZVID, C_Z2VID, C_UVID, C_UKEY,
 N_ACC) = range(16)
# integer counters of a chunk
(N_DRAWS, N_STEP_PAIRS, N_VID_PAIRS, MISS, TAIL_FIRST, WEDGE_REJECT, BEYOND_R, ABS1, ABS2, ABS3, ABS4, ABS5,
 ABOVE5, BELOW5, N_CNT) = range(15)
SERIAL = (  # (name, sum index, pair counter)
    ("NOISE z x LOOK u, same vid and step", C_ZU, N_DRAWS),
    ("NOISE x LOOK raw draws as uniforms", C_BITS, N_DRAWS),
    ("NOISE z, steps s and s+1", C_ZSTEP, N_STEP_PAIRS),
    ("NOISE z^2, steps s and s+1", C_Z2STEP, N_STEP_PAIRS),
    ("LOOK u, steps s and s+1", C_USTEP, N_STEP_PAIRS),
    ("NOISE z, vids i and i+1", C_ZVID, N_VID_PAIRS),
    ("NOISE z^2, vids i and i+1", C_Z2VID, N_VID_PAIRS),
    ("LOOK u, vids i and i+1", C_UVID, N_VID_PAIRS),
    ("LOOK u, key k and key k+1", C_UKEY, N_DRAWS),
)


# ---- the compiled pass ----------------------------------------------------------------------

@nb.njit(cache=True, nogil=True)
def chunk_pass(seeds, seeds_next, s0, steps, edges, guide, zbuf, hist, lhist, acc, cnt):
    """Steps s0 .. s0+steps-1 of every vehicle of one key: the normals into zbuf (step-major, as
    the simulator's lanes see them), their fine bins into hist (found from `guide`, a guide_table),
    the LOOK uniforms' bins into lhist, sums into acc and counts into cnt (both zeroed here)."""
    nv = seeds.size
    last = edges.size - 1
    top = guide.size - 1
    acc[:] = 0.0
    cnt[:] = 0
    prev_u = np.zeros(nv)
    z1 = z2 = z3 = z4 = u1 = u2 = 0.0
    c_zu = c_bits = c_zs = c_z2s = c_us = c_zv = c_z2v = c_uv = c_uk = 0.0
    miss = tail1 = reject = beyond = a1 = a2 = a3 = a4 = a5 = hi5 = lo5 = 0
    for t in range(steps):
        s = s0 + t
        wn = rng.step_word(s, rng.NOISE)
        wl = rng.step_word(s, rng.LOOK)
        zp = 0.0
        up = 0.0
        for v in range(nv):
            un = rng.mix64(seeds[v] + wn)
            ul = rng.mix64(seeds[v] + wl)
            z, hit = rng.normal_fast(un)
            if not hit:
                miss += 1
                iz = np.int64(un & np.uint64(127))
                if iz == 0:
                    tail1 += 1
                else:  # the wedge test of normal_edge's first try: rejected means it draws again
                    _, w = rng.splitmix64(un)
                    if not (FN[iz] + rng.unit(w) * (FN[iz - 1] - FN[iz]) < rng.exp_neg(-0.5 * z * z)):
                        reject += 1
                z = rng.normal_edge(un)
            zbuf[t * nv + v] = z
            zz = z * z
            z1 += z
            z2 += zz
            z3 += zz * z
            z4 += zz * zz
            az = abs(z)
            if az > R:
                beyond += 1
            a1 += az > 1.0  # the tails, counted without a branch
            a2 += az > 2.0
            a3 += az > 3.0
            a4 += az > 4.0
            a5 += az > 5.0
            hi5 += z > 5.0
            lo5 += z < -5.0
            # the fine bin j, edges[j] <= z < edges[j + 1]: from the guide's cell, a step or two on
            j = np.int64(guide[min(max(np.int64((z - GUIDE_LO) * GUIDE_SCALE), 0), top)])
            while j < last and z >= edges[j + 1]:
                j += 1
            while z < edges[j]:
                j -= 1
            hist[j] += 1
            u = rng.unit(ul)
            lhist[np.int64(ul >> np.uint64(52))] += 1
            u1 += u
            u2 += u * u
            us = (u - 0.5) * SQRT12
            c_zu += z * us
            c_bits += (rng.unit(un) - 0.5) * SQRT12 * us
            c_uk += us * (rng.unit(rng.mix64(seeds_next[v] + wl)) - 0.5) * SQRT12
            q = (zz - 1.0) * INV_SQRT2
            if t > 0:
                zl = zbuf[(t - 1) * nv + v]
                c_zs += z * zl
                c_z2s += q * (zl * zl - 1.0) * INV_SQRT2
                c_us += us * prev_u[v]
            prev_u[v] = us
            if v > 0:
                c_zv += z * zp
                c_z2v += q * (zp * zp - 1.0) * INV_SQRT2
                c_uv += us * up
            zp = z
            up = us
    acc[Z1], acc[Z2], acc[Z3], acc[Z4], acc[U1], acc[U2] = z1, z2, z3, z4, u1, u2
    acc[C_ZU], acc[C_BITS], acc[C_ZSTEP], acc[C_Z2STEP], acc[C_USTEP] = c_zu, c_bits, c_zs, c_z2s, c_us
    acc[C_ZVID], acc[C_Z2VID], acc[C_UVID], acc[C_UKEY] = c_zv, c_z2v, c_uv, c_uk
    cnt[N_DRAWS], cnt[N_STEP_PAIRS], cnt[N_VID_PAIRS] = steps * nv, (steps - 1) * nv, steps * (nv - 1)
    cnt[MISS], cnt[TAIL_FIRST], cnt[WEDGE_REJECT], cnt[BEYOND_R] = miss, tail1, reject, beyond
    cnt[ABS1], cnt[ABS2], cnt[ABS3], cnt[ABS4], cnt[ABS5], cnt[ABOVE5], cnt[BELOW5] = a1, a2, a3, a4, a5, hi5, lo5


@nb.njit(cache=True, nogil=True)
def ks_ad(x):
    """(sqrt(n) D, A^2) of sorted x against the standard normal: Kolmogorov-Smirnov's and
    Anderson-Darling's statistics, exact (A^2 from the one-pass form, Kahan-summed)."""
    n = x.size
    d = 0.0
    s = 0.0
    c = 0.0
    for i in range(n):
        t = x[i] * INV_SQRT2
        if t < 0.0:  # F(x_i) and 1 - F(x_i): erfc for the small one, no cancellation
            lo = 0.5 * math.erfc(-t)
            hi = 1.0 - lo
        else:
            hi = 0.5 * math.erfc(t)
            lo = 1.0 - hi
        ln_lo = math.log(lo) if x[i] <= 0.0 else math.log1p(-hi)
        ln_hi = math.log(hi) if x[i] >= 0.0 else math.log1p(-lo)
        d = max(d, (i + 1) / n - lo, lo - i / n)
        y = (2 * i + 1) * ln_lo + (2 * n - 1 - 2 * i) * ln_hi - c
        tt = s + y
        c = (tt - s) - y
        s = tt
    return math.sqrt(n) * d, -n - s / n


@nb.njit(cache=True, nogil=True)
def normals_rate(seeds, steps):
    """The generator alone: rng.normal of every vehicle's NOISE draw at steps 0 .. steps-1 (summed)."""
    tot = 0.0
    for s in range(steps):
        w = rng.step_word(s, rng.NOISE)
        for v in range(seeds.size):
            tot += rng.normal(rng.mix64(seeds[v] + w))
    return tot


@nb.njit(cache=True, nogil=True)
def raw_rate(seeds, steps):
    """Raw 64-bit draws alone, xor-folded."""
    tot = np.uint64(0)
    for s in range(steps):
        w = rng.step_word(s, rng.NOISE)
        for v in range(seeds.size):
            tot ^= rng.mix64(seeds[v] + w)
    return tot


@nb.njit(cache=True, nogil=True)
def scenario_stream(row, n, mean, lhist):
    """n uniforms then n exponentials of the scenario stream on row: (sum u, sum u^2, lag-1 sum of
    standardised products, sum e, sum e^2, count e > 2 mean); the uniforms' bins into lhist."""
    su = su2 = lag = se = se2 = 0.0
    big = 0
    prev = 0.0
    nb_ = lhist.size
    for i in range(n):
        u = rng.uniform(row)
        su += u
        su2 += u * u
        lhist[min(np.int64(u * nb_), nb_ - 1)] += 1
        us = (u - 0.5) * SQRT12
        if i > 0:
            lag += us * prev
        prev = us
    for i in range(n):
        e = rng.exponential(row, mean)
        se += e
        se2 += e * e
        if e > 2.0 * mean:
            big += 1
    return su, su2, lag, se, se2, big


@nb.njit(cache=True)
def apply_exp(x, out):
    for i in range(x.size):
        out[i] = rng.exp_neg(x[i])


@nb.njit(cache=True)
def apply_log(x, out):
    for i in range(x.size):
        out[i] = rng.log_unit(x[i])


# ---- statistics in plain Python -------------------------------------------------------------

def norm_sf(z):
    """P(Z > z)."""
    return 0.5 * math.erfc(z * INV_SQRT2)


def two_sided(z):
    return math.erfc(abs(z) * INV_SQRT2)


def chi2_sf(x, k):
    """P(chi2_k > x) by Wilson-Hilferty, and its normal deviate."""
    a = 2.0 / (9.0 * k)
    z = ((x / k) ** (1.0 / 3.0) - (1.0 - a)) / math.sqrt(a)
    return norm_sf(z), z


def kolmogorov_sf(lam):
    """P(K > lam) for Kolmogorov's limiting distribution (both of its series, each where it converges fast)."""
    if lam <= 0.0:
        return 1.0
    if lam < 1.0:
        cdf = math.sqrt(2.0 * math.pi) / lam * sum(math.exp(-(2 * k - 1) ** 2 * math.pi ** 2 / (8.0 * lam * lam))
                                                   for k in range(1, 8))
        return min(1.0, max(0.0, 1.0 - cdf))
    return min(1.0, max(0.0, 2.0 * sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))))


def ks_p(sqrt_n_d, n):
    """KS p-value of sqrt(n) D on n points, with Stephens' correction."""
    return kolmogorov_sf(sqrt_n_d * (1.0 + 0.12 / math.sqrt(n) + 0.11 / n))


def ad_p(a2):
    """P(A^2 > a2) for the fully specified case, by Marsaglia & Marsaglia's (2004) ADinf."""
    z = a2
    if z <= 0.0:
        return 1.0
    if z < 2.0:
        cdf = math.exp(-1.2337141 / z) / math.sqrt(z) * (2.00012 + (.247105 - (.0649821 - (.0347962 - (
            .0116720 - .00168691 * z) * z) * z) * z) * z)
        return min(1.0, max(0.0, 1.0 - cdf))
    y = math.exp(1.0776 - (2.30695 - (.43424 - (.082433 - (.008056 - .0003146 * z) * z) * z) * z) * z)
    return -math.expm1(-y)


def ks_uniform(p):
    """sqrt(m) D of the m values p against U(0, 1), and its p-value."""
    p = np.sort(np.asarray(p, float))
    m = p.size
    i = np.arange(1, m + 1)
    d = max(float(np.max(i / m - p)), float(np.max(p - (i - 1) / m)))
    return math.sqrt(m) * d, ks_p(math.sqrt(m) * d, m)


def poisson_p(obs, lam):
    """Two-sided exact Poisson p of a count obs with mean lam."""
    lam = mpmath.mpf(lam)
    upper = mpmath.mpf(1) if obs == 0 else mpmath.gammainc(obs, 0, lam, regularized=True)  # P(X >= obs)
    lower = mpmath.gammainc(obs + 1, lam, mpmath.inf, regularized=True)                  # P(X <= obs)
    return float(min(1, 2 * min(upper, lower)))


def count_test(obs, n, prob):
    """(z, p, decided by) of obs hits in n trials of probability prob."""
    z = (obs - n * prob) / math.sqrt(n * prob * (1.0 - prob))
    if n * prob < POISSON_BELOW:
        return z, poisson_p(obs, n * prob), "p"
    return z, two_sided(z), "z"


def guide_table(edges):
    """guide[c] = the fine bin holding the start of cell c: a look-up that lands a step or two from
    every z's bin (a binary search over 65536 edges would cost more than the rest of the pass)."""
    starts = GUIDE_LO + np.arange(GUIDE_CELLS) / GUIDE_SCALE
    return (np.searchsorted(edges, starts, side="right") - 1).astype(np.int32)


def normal_quantiles(n_bins):
    """The n_bins - 1 interior equiprobable edges of the standard normal, to the double: Python's
    inverse CDF (Wichura's AS241) polished by one Newton step of mpmath's at 40 digits."""
    nd = statistics.NormalDist()
    out = np.empty(n_bins - 1)
    with mpmath.workdps(40):
        for j in range(1, n_bins):
            p = mpmath.mpf(j) / n_bins
            x = mpmath.mpf(nd.inv_cdf(j / n_bins))
            x -= (mpmath.ncdf(x) - p) / mpmath.npdf(x)
            out[j - 1] = float(x)
    return out


# ---- the tests ------------------------------------------------------------------------------

class Tests:
    """The test records of one run: each with its statistic, expectation, z, p and verdict."""

    def __init__(self):
        self.rows = []

    def add(self, section, name, value, expected=None, z=None, p=None, by="z", extra=None):
        ok = (abs(z) < Z_PASS) if by == "z" else (p > P_PASS) if by == "p" else bool(extra["pass"])
        rec = {"section": section, "test": name, "value": value, "expected": expected, "z": z, "p": p,
               "decided_by": by, "pass": bool(ok)}
        if extra:
            rec.update({k: v for k, v in extra.items() if k != "pass"})
        self.rows.append(rec)
        return rec

    def table(self, section, title):
        rows = [r for r in self.rows if r["section"] == section]
        return render(["test", "value", "expected", "z", "p", "verdict"],
                      [[r["test"], _g(r["value"]), _g(r["expected"]), _f(r["z"], 2), _g(r["p"], 3),
                        "pass" if r["pass"] else "FAIL"] for r in rows], title=title)


def _g(v, digits=6):
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}g}"


def _f(v, digits):
    return "-" if v is None else f"{v:.{digits}f}"


def moments_tests(T, n, s1, s2, s3, s4):
    m = s1 / n
    c2 = s2 / n - m * m
    c3 = s3 / n - 3 * m * s2 / n + 2 * m ** 3
    c4 = s4 / n - 4 * m * s3 / n + 6 * m * m * s2 / n - 3 * m ** 4
    skew, kurt = c3 / c2 ** 1.5, c4 / (c2 * c2) - 3.0
    for name, val, want, se in (("mean", m, 0.0, math.sqrt(1 / n)), ("variance", c2, 1.0, math.sqrt(2 / n)),
                                ("skewness", skew, 0.0, math.sqrt(6 / n)), ("excess kurtosis", kurt, 0.0,
                                                                            math.sqrt(24 / n))):
        z = (val - want) / se
        T.add("normal", name, val, want, z, two_sided(z), extra={"standard_error": se})


def chi2_test(T, section, name, counts, probs, n):
    expected = probs * n
    x = float(np.sum((counts - expected) ** 2 / expected))
    k = counts.size - 1
    p, z = chi2_sf(x, k)
    T.add(section, f"{name} (dof {k})", x, float(k), z, p, by="p", extra={"dof": k})


def binned_ks(T, section, name, counts, n):
    """sup over bin edges of |F_n - F| for equiprobable bins, as sqrt(n) D."""
    cum = np.cumsum(counts)[:-1] / n
    want = np.arange(1, counts.size) / counts.size
    lam = math.sqrt(n) * float(np.max(np.abs(cum - want)))
    T.add(section, name, lam, math.sqrt(math.pi / 2) * math.log(2), None, kolmogorov_sf(lam), by="p")


def ulp_errors(fn_compiled, fn_mp, fn_libm, x):
    """|error| in ulps of the exact value of the compiled function and of libm's on the points x."""
    y = np.empty_like(x)
    fn_compiled(x, y)
    err, err_libm, exact_hits = np.empty(x.size), np.empty(x.size), 0
    with mpmath.workdps(40):
        for i in range(x.size):
            e = fn_mp(mpmath.mpf(float(x[i])))
            ef = float(e)
            if e == 0:
                err[i] = 0.0 if y[i] == 0.0 else math.inf
                err_libm[i] = 0.0 if fn_libm(float(x[i])) == 0.0 else math.inf
            else:
                ulp = math.ulp(ef)
                err[i] = abs(float((mpmath.mpf(float(y[i])) - e) / ulp))
                err_libm[i] = abs(float((mpmath.mpf(fn_libm(float(x[i]))) - e) / ulp))
            exact_hits += float(y[i]) == ef
    return err, err_libm, exact_hits / x.size


def around(c, ulps, lo, hi):
    """c and the `ulps` doubles on each side of it that lie within [lo, hi]."""
    out = [c]
    for toward in (lo - 1.0, hi + 1.0):
        y = c
        for _ in range(ulps):
            y = float(np.nextafter(y, toward))
            if lo <= y <= hi:
                out.append(y)
    return out


def exp_points(n, lo, gen):
    """n points of [lo, 0]: the ends, tiny negatives, the range reduction's switch points (k + 1/2)
    ln 2 give or take 20 ulps, and uniform ones."""
    special = [0.0, lo, -5e-324, -1e-300] + [-(2.0 ** -k) for k in range(1, 60)]
    for k in range(int(-lo / math.log(2)) + 1):
        c = -(k + 0.5) * math.log(2)
        if c >= lo:
            special += around(c, 20, lo, 0.0)
    special = special[:n // 2]
    return np.concatenate([np.array(special), gen.uniform(lo, 0.0, n - len(special))])


def log_points(n, lo_exp, gen):
    """n points of [2^lo_exp, 1]: powers of two, 1 and its neighbours, unit_open's least values,
    sqrt(1/2) and 2^-32 (the reduction's switches) give or take 20 ulps, unit_open values, and
    log-uniform ones."""
    special = [1.0] + [2.0 ** -k for k in range(0, -lo_exp + 1)]
    special += [1.0 - k * 2.0 ** -53 for k in range(1, 200)]
    special += [(k + 0.5) * 2.0 ** -53 for k in range(200) if (k + 0.5) * 2.0 ** -53 >= 2.0 ** lo_exp]
    for c in (rng.SQRT_HALF, 2.0 ** -32):
        special += around(c, 20, 0.0, 1.0)
    special = special[:n // 2]
    rest = n - len(special)
    k = gen.integers(0, 2**53, rest // 2, dtype=np.uint64)
    opened = (k.astype(float) + 0.5) * 2.0 ** -53  # what unit_open hands log_unit
    logu = 2.0 ** gen.uniform(lo_exp, 0.0, rest - rest // 2)
    return np.concatenate([np.array(special), opened, logu])


def accuracy(T, n_points):
    """Section 4: exp_neg and log_unit against mpmath."""
    gen = np.random.default_rng(SEED)
    rows = []
    sets = (("exp_neg on [-R^2/2, 0]", apply_exp, mpmath.exp, math.exp, exp_points(n_points, -0.5 * R * R, gen)),
            ("exp_neg on [-700, 0]", apply_exp, mpmath.exp, math.exp, exp_points(n_points, rng.EXP_MIN, gen)),
            ("log_unit on [2^-54, 1]", apply_log, mpmath.log, math.log, log_points(n_points, -54, gen)),
            ("log_unit on [2^-1022, 1]", apply_log, mpmath.log, math.log, log_points(n_points, -1022, gen)))
    for name, fc, fm, fl, x in sets:
        err, err_libm, rounded = ulp_errors(fc, fm, fl, x)
        rec = {"set": name, "points": int(x.size), "max_ulp": float(err.max()), "mean_ulp": float(err.mean()),
               "correctly_rounded": rounded, "worst_x": float(x[int(np.argmax(err))]),
               "libm_max_ulp": float(err_libm.max()), "libm_mean_ulp": float(err_libm.mean())}
        rows.append(rec)
        T.add("accuracy", f"{name}: max error [ulp]", rec["max_ulp"], ULP_BOUND, by="bound",
              extra={"pass": rec["max_ulp"] <= ULP_BOUND, "mean_ulp": rec["mean_ulp"], "points": rec["points"]})
    table = render(["set", "points", "max [ulp]", "mean [ulp]", "correctly rounded", "worst x", "libm max",
                    "libm mean", "verdict"],
                   [[r["set"], r["points"], f"{r['max_ulp']:.3f}", f"{r['mean_ulp']:.4f}",
                     f"{r['correctly_rounded']:.2%}", f"{r['worst_x']:.6g}", f"{r['libm_max_ulp']:.3f}",
                     f"{r['libm_mean_ulp']:.4f}", "pass" if r["max_ulp"] <= ULP_BOUND else "FAIL"] for r in rows],
                   title=f"4. exp_neg and log_unit against mpmath at 40 digits (bound {ULP_BOUND:g} ulp of the exact "
                         f"value)")
    return rows, table


# ---- the run --------------------------------------------------------------------------------

def layout(draws, chunk_steps):
    """Steps per key, whole chunks, for at least `draws` normals."""
    per_chunk = KEYS * VEHICLES * chunk_steps
    return max(1, -(-int(draws) // per_chunk)) * chunk_steps


def keys_and_seeds():
    """KEYS + 1 scenario keys and each one's vehicle seeds (key k's draws are paired with key k+1's)."""
    keys = np.array([rng.scenario_key(np.uint64(SEED + k)) for k in range(KEYS + 1)], np.uint64)
    out = np.zeros((KEYS + 1, VEHICLES), np.uint64)
    rng.vehicle_seeds(keys, np.tile(np.arange(VEHICLES, dtype=np.int64), (KEYS + 1, 1)), out)
    seeds = list(out)
    # the precomputed seeds give exactly vehicle_draw(key, vid, step_word(s, NOISE)), as the step does
    for k in (0, KEYS):
        for v, s in ((0, 0), (VEHICLES - 1, 12345), (777, 3)):
            w = int(rng.step_word(np.uint64(s), np.uint64(rng.NOISE)))
            at = np.uint64((int(seeds[k][v]) + w) & (2**64 - 1))
            assert rng.vehicle_draw(keys[k], np.uint64(v), np.uint64(w)) == rng.mix64(at)
    return keys, seeds


def run_pass(seeds, steps, chunk_steps, edges, guide, threads):
    """Every chunk of every key through chunk_pass and ks_ad on `threads` threads; totals."""
    jobs = [(k, s0) for k in range(KEYS) for s0 in range(0, steps, chunk_steps)]
    n_chunk = VEHICLES * chunk_steps
    hist = np.zeros(N_FINE, np.int64)
    lhist = np.zeros(N_COARSE, np.int64)
    accs, cnt = [], np.zeros(N_CNT, np.int64)
    ks, ad = np.empty(len(jobs)), np.empty(len(jobs))

    def work(job):
        k, s0 = job
        zbuf = np.empty(n_chunk)
        h, lh = np.zeros(N_FINE, np.int64), np.zeros(N_COARSE, np.int64)
        a, c = np.zeros(N_ACC), np.zeros(N_CNT, np.int64)
        chunk_pass(seeds[k], seeds[k + 1], s0, chunk_steps, edges, guide, zbuf, h, lh, a, c)
        zbuf.sort()
        return (h, lh, a, c) + ks_ad(zbuf)

    t0 = time.perf_counter()
    done, next_log = 0, 0.1
    with ThreadPoolExecutor(max_workers=threads) as ex:
        pending, it = deque(), iter(enumerate(jobs))
        for i, job in it:
            pending.append((i, ex.submit(work, job)))
            if len(pending) >= 2 * threads:
                break
        while pending:
            i, fut = pending.popleft()
            h, lh, a, c, d, a2 = fut.result()
            hist += h
            lhist += lh
            accs.append(a)
            cnt += c
            ks[i], ad[i] = d, a2
            done += 1
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt[0], ex.submit(work, nxt[1])))
            if done / len(jobs) >= next_log:
                el = time.perf_counter() - t0
                log(f"  {done}/{len(jobs)} chunks, {done * n_chunk / 1e6:.0f} M draws, {el:.0f} s, "
                    f"{done * n_chunk / el / 1e6:.1f} M/s, {el * (len(jobs) - done) / done:.0f} s to go")
                next_log += 0.1
    wall = time.perf_counter() - t0
    acc = np.array([math.fsum(col) for col in np.array(accs).T])
    return acc, cnt, hist, lhist, ks, ad, n_chunk, wall


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], quick_help="1e7 draws, smaller chunks and exp/log sets (smoke test)",
                repeats_help=None, threads=False)
    ap.add_argument("--draws", type=float, default=None,
                    help=f"normals to test (default {DEFAULT_DRAWS:.0e}, quick {QUICK_DRAWS:.0e}, at most "
                         f"{MAX_DRAWS:.0e})")
    ap.add_argument("--threads", type=int, default=2, help="worker threads (default 2, at most NUMBA_NUM_THREADS)")
    args = ap.parse_args(argv)
    draws = int(args.draws) if args.draws is not None else (QUICK_DRAWS if args.quick else DEFAULT_DRAWS)
    if not 1 <= draws <= MAX_DRAWS:
        ap.error(f"--draws {draws} is out of range; allowed [1, {MAX_DRAWS:.0e}]")
    t_start = time.perf_counter()
    load0 = load_average()
    threads = max(1, min(args.threads, nb.config.NUMBA_NUM_THREADS))
    chunk_steps = QUICK_CHUNK_STEPS if args.quick else CHUNK_STEPS
    steps = layout(draws, chunk_steps)
    T = Tests()

    log("normal quantiles (mpmath) ...")
    q = normal_quantiles(N_FINE)
    edges = np.concatenate(([-np.inf], q))
    guide = guide_table(edges)
    keys, seeds = keys_and_seeds()
    # compile (or load) every kernel before the threads start
    chunk_pass(seeds[0][:8], seeds[1][:8], 0, 2, edges, guide, np.empty(16), np.zeros(N_FINE, np.int64),
               np.zeros(N_COARSE, np.int64), np.zeros(N_ACC), np.zeros(N_CNT, np.int64))
    ks_ad(np.sort(np.array([-1.0, 0.0, 1.0])))
    n_total = KEYS * VEHICLES * steps
    log(f"{n_total:.3g} normals: {KEYS} keys x {VEHICLES} vehicles x {steps} steps, chunks of "
        f"{VEHICLES * chunk_steps:.0e}, {threads} thread(s)")
    acc, cnt, hist, lhist, ks, ad, n_chunk, wall = run_pass(seeds, steps, chunk_steps, edges, guide, threads)
    n = int(cnt[N_DRAWS])
    assert n == n_total and hist.sum() == n and lhist.sum() == n
    log(f"pass: {wall:.1f} s, {n / wall / 1e6:.1f} M normals/s (and as many uniforms)")

    # 1. normals
    moments_tests(T, n, acc[Z1], acc[Z2], acc[Z3], acc[Z4])
    coarse = hist.reshape(N_COARSE, -1).sum(axis=1)
    chi2_test(T, "normal", f"chi-square, {N_COARSE} equiprobable bins", coarse, np.full(N_COARSE, 1 / N_COARSE), n)
    chi2_test(T, "normal", f"chi-square, {N_FINE} equiprobable bins", hist, np.full(N_FINE, 1 / N_FINE), n)
    with mpmath.workdps(40):
        exact = {k: float(mpmath.erfc(k / mpmath.sqrt(2))) for k in range(1, 6)}
        exact5 = float(mpmath.erfc(5 / mpmath.sqrt(2)) / 2)
        exact_r = float(mpmath.erfc(mpmath.mpf(R) / mpmath.sqrt(2)))
    tails = {}
    for k, idx in zip(range(1, 6), (ABS1, ABS2, ABS3, ABS4, ABS5)):
        tails[f"P(|Z| > {k})"] = (int(cnt[idx]), exact[k])
    tails["P(Z > 5)"] = (int(cnt[ABOVE5]), exact5)
    tails["P(Z < -5)"] = (int(cnt[BELOW5]), exact5)
    for name, (obs, prob) in tails.items():
        z, p, by = count_test(obs, n, prob)
        T.add("normal", name, obs / n, prob, z, p, by=by, extra={"count": obs, "expected_count": n * prob})
    m = ks.size
    kolmogorov_mean = math.sqrt(math.pi / 2) * math.log(2)
    for name, stat, want in (("KS sqrt(n) D", ks, kolmogorov_mean), ("AD A^2", ad, 1.0)):
        se = float(np.std(stat, ddof=1)) / math.sqrt(m) if m > 1 else math.nan
        z = (float(np.mean(stat)) - want) / se
        T.add("normal", f"{name}: mean of {m} chunks of {n_chunk:.0e}", float(np.mean(stat)), want, z, two_sided(z),
              extra={"min": float(np.min(stat)), "max": float(np.max(stat))})
    ks_ps = np.array([ks_p(d, n_chunk) for d in ks])
    ad_ps = np.array([ad_p(a) for a in ad])
    for name, ps in (("KS", ks_ps), ("AD", ad_ps)):
        lam, p = ks_uniform(ps)
        T.add("normal", f"{name} chunk p-values uniform (KS of {m})", lam, None, None, p, by="p",
              extra={"min_p": float(ps.min()), "max_p": float(ps.max())})
    binned_ks(T, "normal", f"binned KS, all draws ({N_FINE - 1} edges)", hist, n)

    # 2. uniforms and serial tests
    um, uv = acc[U1] / n, acc[U2] / n - (acc[U1] / n) ** 2
    z = (um - 0.5) / math.sqrt(1 / 12 / n)
    T.add("uniform", "LOOK u mean", um, 0.5, z, two_sided(z))
    z = (uv - 1 / 12) / math.sqrt(1 / 180 / n)
    T.add("uniform", "LOOK u variance", uv, 1 / 12, z, two_sided(z))
    chi2_test(T, "uniform", f"LOOK u chi-square, {N_COARSE} bins", lhist, np.full(N_COARSE, 1 / N_COARSE), n)
    binned_ks(T, "uniform", f"LOOK u binned KS ({N_COARSE - 1} edges)", lhist, n)
    for name, idx, cidx in SERIAL:
        pairs = int(cnt[cidx])
        r = acc[idx] / pairs
        z = acc[idx] / math.sqrt(pairs)
        T.add("serial", f"{name}", r, 0.0, z, two_sided(z), extra={"pairs": pairs})
    n_sc = max(1000, n // 10)
    row = rng.make_states([SEED])[0]
    sh = np.zeros(1024, np.int64)
    scenario_stream(row.copy(), 10, 1.0, sh.copy())
    t0 = time.perf_counter()
    su, su2, lag, se_, se2, big = scenario_stream(row, n_sc, 1.0, sh)
    sc_wall = time.perf_counter() - t0
    z = (su / n_sc - 0.5) / math.sqrt(1 / 12 / n_sc)
    T.add("scenario", "uniform mean", su / n_sc, 0.5, z, two_sided(z))
    v_ = su2 / n_sc - (su / n_sc) ** 2
    z = (v_ - 1 / 12) / math.sqrt(1 / 180 / n_sc)
    T.add("scenario", "uniform variance", v_, 1 / 12, z, two_sided(z))
    chi2_test(T, "scenario", "uniform chi-square, 1024 bins", sh, np.full(1024, 1 / 1024), n_sc)
    z = lag / math.sqrt(n_sc - 1)
    T.add("scenario", "uniform lag-1 correlation", lag / (n_sc - 1), 0.0, z, two_sided(z))
    z = (se_ / n_sc - 1.0) / math.sqrt(1 / n_sc)
    T.add("scenario", "exponential(mean 1) mean", se_ / n_sc, 1.0, z, two_sided(z))
    ev = se2 / n_sc - (se_ / n_sc) ** 2
    z = (ev - 1.0) / math.sqrt(8 / n_sc)  # Var of the sample variance of Exp(1): (mu4 - 1) / n = 8 / n
    T.add("scenario", "exponential(mean 1) variance", ev, 1.0, z, two_sided(z))
    z, p, by = count_test(big, n_sc, math.exp(-2.0))
    T.add("scenario", "exponential P(X > 2 mean)", big / n_sc, math.exp(-2.0), z, p, by=by)

    # 3. the edge path
    p_hit = sum(max(0, 2 * int(k) - 1) for k in KN) / 2.0 ** 39
    p_tail1 = (1.0 - (2 * int(KN[0]) - 1) / 2.0 ** 32) / 128
    with mpmath.workdps(40):
        p_retry = float(1 - mpmath.sqrt(mpmath.pi / 2) / (128 * mpmath.mpf(LAYER_AREA)))
    for name, obs, prob in (("miss the fast path", cnt[MISS], 1.0 - p_hit),
                            ("base strip's tail, first try", cnt[TAIL_FIRST], p_tail1),
                            ("wedge rejects: the edge path draws again", cnt[WEDGE_REJECT], p_retry),
                            ("|Z| > R (all from the exact tail)", cnt[BEYOND_R], exact_r)):
        z, p, by = count_test(int(obs), n, prob)
        T.add("edge", name, int(obs) / n, prob, z, p, by=by, extra={"count": int(obs)})

    # 4. exp and log
    log("exp_neg and log_unit against mpmath ...")
    acc_rows, acc_table = accuracy(T, QUICK_ULP_POINTS if args.quick else ULP_POINTS)

    # 5. speed
    rate_steps = max(1, min(n, 10**8) // VEHICLES)
    normals_rate(seeds[0][:8], 1)
    raw_rate(seeds[0][:8], 1)
    t0 = time.perf_counter()
    normals_rate(seeds[0], rate_steps)
    t_norm = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw_rate(seeds[0], rate_steps)
    t_raw = time.perf_counter() - t0
    n_rate = rate_steps * VEHICLES
    speed = {"pass_wall_s": wall, "pass_threads": threads, "pass_normals_per_s": n / wall,
             "normals_alone_per_s_1thread": n_rate / t_norm, "raw_draws_alone_per_s_1thread": n_rate / t_raw,
             "rate_draws": n_rate, "scenario_stream_draws": 2 * n_sc, "scenario_stream_wall_s": sc_wall}

    tables = [
        T.table("normal", f"1. Normals: {n:.3g} draws (NOISE, {KEYS} keys x {VEHICLES} vids x {steps} steps)"),
        T.table("uniform", f"2. Uniforms: {n:.3g} LOOK draws through rng.unit"),
        T.table("serial", "2. Serial tests: mean product of standardised values (z = sum / sqrt(pairs))"),
        T.table("scenario", f"2. The scenario stream: {n_sc:.3g} rng.uniform and as many rng.exponential"),
        T.table("edge", "3. The edge path: fractions of all normals' first draws"),
        acc_table,
        render(["measure", "value"],
               [["pass wall [s]", f"{wall:.1f}"], ["pass threads", threads],
                ["pass normals + uniforms, with every statistic [M/s]", f"{n / wall / 1e6:.2f}"],
                ["rng.normal alone, 1 thread [M/s]", f"{n_rate / t_norm / 1e6:.1f}"],
                ["raw 64-bit draws alone (the loop vectorises), 1 thread [M/s]", f"{n_rate / t_raw / 1e6:.1f}"]],
               title=f"5. Speed ({n_rate:.0e} draws for the generator alone)"),
    ]
    fails = [f"{r['section']}: {r['test']}" for r in T.rows if not r["pass"]]
    summary = (f"ALL {len(T.rows)} TESTS PASS" if not fails else
               f"{len(fails)} OF {len(T.rows)} TESTS FAIL: " + "; ".join(fails))
    tables.append(summary)
    notes = [f"pass: |z| < {Z_PASS:g} for a z-test, p > {P_PASS:g} for a p-value test (chi-square by Wilson-"
             f"Hilferty, KS by Kolmogorov's series, AD by Marsaglia & Marsaglia's ADinf, counts under "
             f"{POISSON_BELOW:g} expected by the exact Poisson p), max error <= {ULP_BOUND:g} ulp for exp and log",
             "binned KS: the sup over bin edges only, so its p is an upper bound (conservative)",
             "serial z: sum over pairs of the product of the standardised values, / sqrt(pairs); exact N(0, 1) "
             "under independence (step pairs within a chunk)",
             "edge path: misses from the tables' KN, tail from KN[0], redraws 1 - sqrt(pi/2) / (128 V); the "
             "first-try acceptance rate is 1 - redraws, the fast path's share 1 - misses"]
    data = {"benchmark": "rng_quality", "quick": bool(args.quick),
            "machine": machine_info(threads_measured=(threads,), load=load0),
            "settings": {"draws": n, "keys": KEYS, "vehicles": VEHICLES, "steps": steps, "seed": SEED,
                         "chunk_draws": n_chunk, "chunks": int(ks.size), "fine_bins": N_FINE,
                         "coarse_bins": N_COARSE, "threads": threads},
            "tests": T.rows, "accuracy": acc_rows, "speed": speed,
            "counts": {k: int(cnt[i]) for k, i in (("draws", N_DRAWS), ("miss", MISS), ("tail_first", TAIL_FIRST),
                                                   ("wedge_reject", WEDGE_REJECT), ("beyond_r", BEYOND_R))},
            "chunk_ks": ks.tolist(), "chunk_ad": ad.tolist(),
            "passed": not fails, "failures": fails, "summary": summary}
    finish(args.out, "rng_quality", data, tables, t_start, notes=notes)
    log(summary)
    return 0


if __name__ == "__main__":
    main()
