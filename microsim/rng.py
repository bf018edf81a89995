"""Per-scenario random streams inside numba: xoshiro256** uniforms and ziggurat normals.

Each scenario owns a 4-word xoshiro256** state (a row of `State.rng`), so results never depend
on threads or on which other scenarios share the batch, and a snapshot carries the stream.
Normals use the Marsaglia-Tsang (2000) ziggurat with 128 layers, which is exact: it samples
the normal density itself, with a rejection step at the layer edges and an exact tail. The
layer index and the signed abscissa come from disjoint bits of one 64-bit draw (Doornik's fix
for the correlation in the original). About 98.8 % of draws cost one integer multiply and a
compare, which is what keeps noisy IDM near the cost of noise-free IDM.
"""
import math

import numba as nb
import numpy as np

from microsim.jit_cache import kernel

_U64 = nb.uint64
_R = 3.442619855899      # start of the ziggurat tail [-]
_V = 9.91256303526217e-3  # area of each layer [-]
_M1 = 2147483648.0        # 2^31


def _zig_tables():
    kn = np.zeros(128, np.int64)
    wn = np.zeros(128, np.float64)
    fn = np.zeros(128, np.float64)
    dn = tn = _R
    q = _V / math.exp(-0.5 * dn * dn)
    kn[0] = int((dn / q) * _M1)
    kn[1] = 0
    wn[0] = q / _M1
    wn[127] = dn / _M1
    fn[0] = 1.0
    fn[127] = math.exp(-0.5 * dn * dn)
    for i in range(126, 0, -1):
        dn = math.sqrt(-2.0 * math.log(_V / dn + math.exp(-0.5 * dn * dn)))
        kn[i + 1] = int((dn / tn) * _M1)
        tn = dn
        fn[i] = math.exp(-0.5 * dn * dn)
        wn[i] = dn / _M1
    return kn, wn, fn


KN, WN, FN = _zig_tables()


@kernel
def _rotl(x, k):
    return (x << _U64(k)) | (x >> _U64(64 - k))


@kernel
def splitmix64(x):
    """One step of splitmix64; returns (new_state, output)."""
    x = x + _U64(0x9E3779B97F4A7C15)
    z = x
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    return x, z ^ (z >> _U64(31))


@kernel
def seed_state(row, seed):
    """Fill a 4-word xoshiro state from an integer seed via splitmix64."""
    x = _U64(seed)
    for k in range(4):
        x, z = splitmix64(x)
        row[k] = z


@kernel
def next_u64_r(s0, s1, s2, s3):
    """xoshiro256** (Blackman, Vigna 2018) on a state held in four scalars: returns
    (64-bit output, s0', s1', s2', s3'). A loop that carries the state in locals keeps it in
    registers; stepping it in an array makes every draw a chain of stores and reloads."""
    result = _rotl(s1 * _U64(5), 7) * _U64(9)
    t = s1 << _U64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, 45)
    return result, s0, s1, s2, s3


@kernel
def next_u64(s):
    """Next 64-bit output of state row s (4 uint64), stepped in place."""
    r, s[0], s[1], s[2], s[3] = next_u64_r(s[0], s[1], s[2], s[3])
    return r


@kernel
def unit(u):
    """A 64-bit draw as a uniform double in [0, 1) with 53 random bits."""
    return float(u >> _U64(11)) * (1.0 / 9007199254740992.0)


@kernel
def _unit_open(u):
    return (float(u >> _U64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@kernel
def uniform(s):
    """Uniform double in [0, 1) with 53 random bits."""
    return unit(next_u64(s))


@kernel
def uniform_open(s):
    """Uniform double in (0, 1), safe for log."""
    return _unit_open(next_u64(s))


@kernel
def normal_r(s0, s1, s2, s3):
    """Standard normal variate by the 128-layer ziggurat, on a state in four scalars:
    returns (z, s0', s1', s2', s3'). Only the fast path is here, so it inlines into the
    caller's loop; the rare rest is a call, because the whole algorithm inline made every draw
    slower (docs/performance-log.md)."""
    u, s0, s1, s2, s3 = next_u64_r(s0, s1, s2, s3)
    iz = np.int64(u & _U64(127))
    # signed 32-bit abscissa from the top bits, disjoint from the layer bits
    hz = np.int64(np.int32(np.uint32(u >> _U64(32))))
    if abs(hz) < KN[iz]:
        return hz * WN[iz], s0, s1, s2, s3
    return _normal_edge(u, s0, s1, s2, s3)


@kernel
def _normal_edge(u, s0, s1, s2, s3):
    """The ziggurat from a draw u that missed the fast path: the tail, the wedge test, and
    new draws (checked against the fast path first) until one is accepted."""
    while True:
        iz = np.int64(u & _U64(127))
        hz = np.int64(np.int32(np.uint32(u >> _U64(32))))
        if abs(hz) < KN[iz]:
            return hz * WN[iz], s0, s1, s2, s3
        x = hz * WN[iz]
        if iz == 0:
            # exact tail beyond R (Marsaglia 1964)
            while True:
                u, s0, s1, s2, s3 = next_u64_r(s0, s1, s2, s3)
                xt = -math.log(_unit_open(u)) / _R
                u, s0, s1, s2, s3 = next_u64_r(s0, s1, s2, s3)
                y = -math.log(_unit_open(u))
                if y + y >= xt * xt:
                    break
            return (_R + xt if hz > 0 else -(_R + xt)), s0, s1, s2, s3
        u, s0, s1, s2, s3 = next_u64_r(s0, s1, s2, s3)
        if FN[iz] + unit(u) * (FN[iz - 1] - FN[iz]) < math.exp(-0.5 * x * x):
            return x, s0, s1, s2, s3
        u, s0, s1, s2, s3 = next_u64_r(s0, s1, s2, s3)


@kernel
def normal(s):
    """Standard normal variate of state row s (4 uint64), stepped in place."""
    z, s[0], s[1], s[2], s[3] = normal_r(s[0], s[1], s[2], s[3])
    return z


@kernel
def exponential(s, mean):
    """Exponential variate with the given mean."""
    return -mean * math.log(uniform_open(s))


def make_states(seeds):
    """(B, 4) uint64 xoshiro states, one per seed."""
    out = np.zeros((len(seeds), 4), np.uint64)
    for b, sd in enumerate(seeds):
        seed_state(out[b], np.uint64(int(sd) & (2**64 - 1)))
    return out
