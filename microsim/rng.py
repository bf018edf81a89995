"""Counter-based random numbers: every draw a pure function of where it is used (docs/architecture.md).

A draw is never the next value of a stream that something else advanced, so it does not depend
on the order the step visits vehicles in, on the other scenarios of the batch, on threads, or on
which controller drove the other vehicles. It is SplitMix64's output (Steele, Lea, Flood 2014) at
a position worked out from its coordinates:

    vehicle stream   seed_v = mix64(key ^ vid)               one per vehicle (State.vid, never reused)
                     draw   = mix64(seed_v + (2 s + q) * GAMMA)    at step s, purpose q:
                              q = NOISE (0) its acceleration noise, q = LOOK (1) its lane-change look
    scenario stream  seed_s = mix64(key ^ SCENARIO_DOMAIN)
                     draw   = mix64(seed_s + c * GAMMA)      c = State.rng[b, 1], counted up per draw:
                              the AV placement offsets and the Poisson headways, which no vehicle drives

with key = State.rng[b, 0] = mix64(seed + GAMMA), the scenario seed's key. mix64 is a bijection of
64-bit words, so two vehicles never share a seed (vid < 2^63 < SCENARIO_DOMAIN), and each seed's
positions are consecutive SplitMix64 outputs, a generator that passes BigCrush. The same human gets
the same noise at the same step under any controller: common random numbers for every A/B.

Normals use the 128-layer ziggurat (Marsaglia, Tsang 2000), which is exact, with its tables frozen
as bits (microsim/ziggurat_tables.py). The layer index and the signed abscissa come from disjoint
bits of one draw (Doornik's fix). About 97.2 % of draws take the fast path, a table look-up and a
compare with no branch, so a loop of them vectorises (`normal_fast`); the rest (2.76 %: the top
layer's always, 1.22 % rejected at a wedge, 0.057 % in the tail) go to
`normal_edge`, which continues from a SplitMix64 stream seeded by the missed draw, and evaluates
exp and log with this module's own polynomials (`exp_neg`, `log_unit`): the host's libm picks a
variant per CPU, and its last bits would then decide a rejection.
"""
import numba as nb
import numpy as np

from microsim.jit_cache import kernel
from microsim.ziggurat_tables import FN, KN, R, WN

_U64 = nb.uint64
GAMMA = 0x9E3779B97F4A7C15            # SplitMix64's increment, 2^64 / golden ratio, odd [-]
SCENARIO_DOMAIN = 0x8000000000000000  # key ^ this seeds the scenario stream; vids stay below it [-]
NOISE, LOOK = 0, 1                    # purposes of a vehicle's draws at a step [-]
TO_UNIT = 1.0 / 9007199254740992.0    # 2^-53 [-]

# exp and log of the edge path: Cody-Waite range reduction by ln 2 and a polynomial; the
# tests bound the error against mpmath (tests/test_rng.py)
LN2_HI = float.fromhex("0x1.62e42fee00000p-1")  # ln 2 with its last 32 bits zero: k * LN2_HI is exact for |k| < 2^20
LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")  # ln 2 - LN2_HI
INV_LN2 = float.fromhex("0x1.71547652b82fep+0")  # 1 / ln 2
SQRT_HALF = float.fromhex("0x1.6a09e667f3bcdp-1")  # sqrt(1/2)
EXP_TERMS = 14  # Taylor terms of e^r for |r| <= ln(2)/2: the first left out is below 5e-18
LOG_TERMS = 11  # terms of R's series for s^2 <= 0.0295: the first left out is below 1e-18
EXP_MIN = -700.0  # [-] exp_neg's domain is [EXP_MIN, 0]; the edge path needs [-R^2 / 2, 0]
_INV_FACT = np.array([1.0 / float(np.prod(np.arange(1, k + 1, dtype=np.float64))) for k in range(EXP_TERMS)])
_LOG_R = np.array([2.0 / (2 * j + 3) for j in range(LOG_TERMS)])  # R = z (2/3 + z (2/5 + ...)), z = s^2
_POW2_NEG = np.array([2.0 ** -k for k in range(64)])  # exact powers of two


@kernel
def mix64(z):
    """SplitMix64's output function (Stafford's variant 13): a bijection of 64-bit words."""
    z = _U64(z)  # every operand unsigned: numba turns a mix of int64 and uint64 into float64
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    return z ^ (z >> _U64(31))


@kernel
def splitmix64(x):
    """One step of SplitMix64 from state x; returns (new_state, output)."""
    x = _U64(x) + _U64(GAMMA)
    return x, mix64(x)


@kernel
def scenario_key(seed):
    """The key of a scenario seed (State.rng[b, 0])."""
    return mix64(_U64(seed) + _U64(GAMMA))


@kernel
def vehicle_seed(key, vid):
    """The seed of vehicle vid's stream in the scenario of this key."""
    return mix64(_U64(key) ^ _U64(vid))


@kernel
def step_word(s, purpose):
    """(2 s + purpose) * GAMMA: the offset of step s's draw of this purpose in every vehicle's stream."""
    return (_U64(2) * _U64(s) + _U64(purpose)) * _U64(GAMMA)


@kernel
def vehicle_draw(key, vid, word):
    """The 64-bit draw of vehicle vid at the position `word` (step_word)."""
    return mix64(vehicle_seed(key, vid) + _U64(word))


@kernel
def unit(u):
    """A 64-bit draw as a uniform double in [0, 1) with 53 random bits."""
    return float(_U64(u) >> _U64(11)) * TO_UNIT


@kernel
def unit_open(u):
    """A 64-bit draw as a uniform double in (0, 1), safe for log: 52 random bits and a half, so that
    the largest value, 1 - 2^-53, is a double (with 53 bits the half would round up to 1)."""
    return (float(_U64(u) >> _U64(12)) + 0.5) * (2.0 * TO_UNIT)


@kernel
def normal_fast(u):
    """The ziggurat's fast path on a draw u: (z, True) if it is accepted there, else (anything,
    False), and then normal_edge(u) is the variate. No branch, so a loop of these vectorises."""
    u = _U64(u)
    iz = np.int64(u & _U64(127))
    hz = np.int64(np.int32(np.uint32(u >> _U64(32))))  # signed 32-bit abscissa, bits disjoint from iz's
    return hz * WN[iz], abs(hz) < KN[iz]


@kernel
def normal_edge(u):
    """The standard normal variate of draw u whatever path it takes: the fast path, the exact
    tail beyond R (Marsaglia 1964) or the wedge test; the further draws it needs come from the
    SplitMix64 stream seeded by u, so they too are a function of u alone."""
    u = _U64(u)
    x_s = u
    while True:
        iz = np.int64(u & _U64(127))
        hz = np.int64(np.int32(np.uint32(u >> _U64(32))))
        if abs(hz) < KN[iz]:
            return hz * WN[iz]
        x = hz * WN[iz]
        if iz == 0:
            while True:
                x_s, w = splitmix64(x_s)
                xt = -log_unit(unit_open(w)) / R
                x_s, w = splitmix64(x_s)
                y = -log_unit(unit_open(w))
                if y + y >= xt * xt:
                    break
            return R + xt if hz > 0 else -(R + xt)
        x_s, w = splitmix64(x_s)
        if FN[iz] + unit(w) * (FN[iz - 1] - FN[iz]) < exp_neg(-0.5 * x * x):
            return x
        x_s, u = splitmix64(x_s)


@kernel
def normal(u):
    """The standard normal variate of a 64-bit draw u."""
    z, hit = normal_fast(u)
    return z if hit else normal_edge(u)


@kernel
def exp_neg(x):
    """e^x for EXP_MIN <= x <= 0, within 1.15 ulp of the exact value (benchmarks.rng_quality: 1.09 on
    the edge path's [-R^2/2, 0]; within 1 ulp of the correctly rounded one, tests/test_rng.py), from
    + - * only: x = k ln 2 + r
    with |r| <= ln(2)/2 (Cody-Waite, k * LN2_HI exact), e^r by Horner, times the exact 2^k."""
    k = np.int64(np.floor(x * INV_LN2 + 0.5))  # round(x / ln 2), k <= 0
    r = (x - k * LN2_HI) - k * LN2_LO
    e = _INV_FACT[EXP_TERMS - 1]
    for j in range(EXP_TERMS - 2, 0, -1):
        e = e * r + _INV_FACT[j]
    e = 1.0 + e * r
    m = -k
    while m >= 63:
        e *= _POW2_NEG[63]
        m -= 63
    return e * _POW2_NEG[m]


@kernel
def log_unit(u):
    """ln u for 0 < u <= 1, within 0.78 ulp of the exact value (benchmarks.rng_quality; tests/test_rng.py),
    from + - * / only, as fdlibm's log:
    u = 2^k m with m in [sqrt(1/2), sqrt(2)), f = m - 1 (exact), s = f / (2 + f), and
    ln m = f - (f^2/2 - s (f^2/2 + R)), R = sum_j 2 s^2j / (2j + 1), so the rounding of s only
    touches a correction term."""
    k = 0
    m = u
    while m < _POW2_NEG[32]:
        m *= 4294967296.0  # 2^32, exact
        k -= 32
    while m < SQRT_HALF:
        m *= 2.0
        k -= 1
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    r = _LOG_R[LOG_TERMS - 1]
    for j in range(LOG_TERMS - 2, -1, -1):
        r = r * z + _LOG_R[j]
    r *= z
    hfsq = 0.5 * f * f
    return k * LN2_HI - ((hfsq - (s * (hfsq + r) + k * LN2_LO)) - f)


@kernel
def scenario_draw(row):
    """The scenario stream's next 64-bit draw; row is State.rng[b] (key, count), counted up."""
    c = row[1]
    row[1] = c + _U64(1)
    return mix64(mix64(row[0] ^ _U64(SCENARIO_DOMAIN)) + c * _U64(GAMMA))


@kernel
def uniform(row):
    """The scenario stream's next uniform double in [0, 1)."""
    return unit(scenario_draw(row))


@kernel
def exponential(row, mean):
    """The scenario stream's next exponential variate with the given mean."""
    return -mean * log_unit(unit_open(scenario_draw(row)))


@kernel
def vehicle_seeds(keys, vid, out):
    """out[b, i] = vehicle_seed(keys[b], vid[b, i]) for every slot (a free slot's is never read)."""
    for b in range(vid.shape[0]):
        for i in range(vid.shape[1]):
            out[b, i] = vehicle_seed(keys[b], vid[b, i])


def make_states(seeds):
    """(B, 2) uint64 rows of State.rng: each seed's key, and a zero count."""
    out = np.zeros((len(seeds), 2), np.uint64)
    for b, sd in enumerate(seeds):
        out[b, 0] = scenario_key(np.uint64(int(sd) & (2**64 - 1)))
    return out
