"""Per-scenario random streams (microsim/rng.py): reference vectors, distributions, reproducibility."""
import math

import numba
import numpy as np
import pytest

from microsim import rng

M64 = 2**64 - 1
N_NORMAL = 2_000_000


# ---- pure-Python oracles --------------------------------------------------------------------

def py_splitmix64(x):
    x = (x + 0x9E3779B97F4A7C15) & M64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return x, z ^ (z >> 31)


def py_xoshiro(s):
    """xoshiro256** on a list of 4 Python ints, in place; returns the output."""
    rotl = lambda x, k: ((x << k) | (x >> (64 - k))) & M64  # noqa: E731
    result = (rotl((s[1] * 5) & M64, 7) * 9) & M64
    t = (s[1] << 17) & M64
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = rotl(s[3], 45)
    return result


# ---- batched draws inside numba -------------------------------------------------------------

@numba.njit
def draw_normals(s, n):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.normal(s)
    return out


@numba.njit
def draw_uniforms(s, n, open_interval):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.uniform_open(s) if open_interval else rng.uniform(s)
    return out


@numba.njit
def draw_exponentials(s, n, mean):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.exponential(s, mean)
    return out


@numba.njit
def draw_u64(s, n):
    out = np.empty(n, np.uint64)
    for i in range(n):
        out[i] = rng.next_u64(s)
    return out


@pytest.fixture(scope="module")
def normals():
    return draw_normals(rng.make_states([20240601])[0], N_NORMAL)


def norm_sf(x):
    """P(Z > x) for a standard normal."""
    return 0.5 * (1.0 - math.erf(x / math.sqrt(2.0)))


# ---- reference vectors ----------------------------------------------------------------------

def test_splitmix64_reference_vector():
    # the published splitmix64 stream from seed 0
    row = rng.make_states([0])[0]
    assert [int(x) for x in row] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F,
                                     0xF88BB8A8724C81EC]


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**63 + 7])
def test_seed_state_matches_python_splitmix(seed):
    x, want = seed, []
    for _ in range(4):
        x, z = py_splitmix64(x)
        want.append(z)
    assert [int(w) for w in rng.make_states([seed])[0]] == want


@pytest.mark.parametrize("seed", [0, 99])
def test_xoshiro_matches_python_reference(seed):
    s = rng.make_states([seed])[0]
    ref = [int(w) for w in s]
    got = draw_u64(s, 200)
    want = [py_xoshiro(ref) for _ in range(200)]
    assert [int(g) for g in got] == want
    assert [int(w) for w in s] == ref  # the state row advanced in place, in step with the oracle


def test_ziggurat_tables_match_marsaglia_tsang():
    # kn[0] = 0x76ad2212, kn[1] = 0 as in Marsaglia & Tsang's (2000) published rnor tables
    assert rng.KN[0] == 0x76AD2212
    assert rng.KN[1] == 0
    assert rng.FN[0] == 1.0
    assert rng.FN[127] == pytest.approx(math.exp(-0.5 * 3.442619855899 ** 2), rel=1e-15)
    assert np.all(np.diff(rng.FN) < 0)          # densities fall layer by layer
    assert np.all(rng.WN > 0)


# ---- distributions --------------------------------------------------------------------------

def test_normal_moments(normals):
    z = normals
    n = z.size
    m = z.mean()
    c = z - m
    var = np.mean(c * c)
    skew = np.mean(c ** 3) / var ** 1.5
    kurt = np.mean(c ** 4) / var ** 2
    # standard errors over n draws: mean 1/sqrt(n), std 1/sqrt(2n), skew sqrt(6/n), kurtosis sqrt(24/n); 5 sigma
    assert abs(m) < 5 / math.sqrt(n)
    assert abs(math.sqrt(var) - 1.0) < 5 / math.sqrt(2 * n)
    assert abs(skew) < 5 * math.sqrt(6 / n)
    assert abs(kurt - 3.0) < 5 * math.sqrt(24 / n)
    assert np.all(np.isfinite(z))


@pytest.mark.parametrize("name, x, two_sided", [("|z|>1", 1.0, True), ("|z|>2", 2.0, True), ("|z|>3", 3.0, True),
                                                 ("z>3.5", 3.5, False), ("z<-3.5", -3.5, False), ("z>4", 4.0, False)])
def test_normal_tail_probabilities(normals, name, x, two_sided):
    z = normals
    n = z.size
    if two_sided:
        p = 2 * norm_sf(x)
        hits = np.count_nonzero(np.abs(z) > x)
    elif x > 0:
        p = norm_sf(x)
        hits = np.count_nonzero(z > x)
    else:
        p = norm_sf(-x)
        hits = np.count_nonzero(z < x)
    se = math.sqrt(p * (1 - p) / n)
    assert abs(hits / n - p) < 5 * se, (name, hits / n, p)


def test_normal_histogram_chi_square(normals):
    # 64 equal-probability-ish bins over [-4, 4] plus two tails; catches a wrong layer edge or table entry
    edges = np.concatenate(([-np.inf], np.linspace(-4.0, 4.0, 65), [np.inf]))
    counts, _ = np.histogram(normals, edges)
    cdf = np.array([0.0 if e == -np.inf else 1.0 if e == np.inf else 1.0 - norm_sf(e) for e in edges])
    expected = np.diff(cdf) * normals.size
    chi2 = np.sum((counts - expected) ** 2 / expected)
    k = len(counts) - 1
    assert chi2 < k + 6 * math.sqrt(2 * k), chi2


def test_normal_draws_uncorrelated(normals):
    z = normals
    n = z.size
    r1 = np.corrcoef(z[:-1], z[1:])[0, 1]
    assert abs(r1) < 5 / math.sqrt(n)
    # magnitude and sign of the same draw come from disjoint bits: |z| and sign(z) uncorrelated
    r = np.corrcoef(np.abs(z), np.sign(z))[0, 1]
    assert abs(r) < 5 / math.sqrt(n)


def test_normal_tail_beyond_r_is_exact(normals):
    # beyond R = 3.4426 draws come from the exact tail: conditional mean E[Z | Z > R] = phi(R) / P(Z > R)
    R = 3.442619855899
    tail = np.abs(normals[np.abs(normals) > R])
    phi = math.exp(-0.5 * R * R) / math.sqrt(2 * math.pi)
    want = phi / norm_sf(R)
    assert tail.size > 500
    assert abs(tail.mean() - want) < 5 * tail.std() / math.sqrt(tail.size)


def test_uniform_in_unit_interval():
    n = 1_000_000
    u = draw_uniforms(rng.make_states([5])[0], n, False)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 5 * math.sqrt(1 / 12 / n)
    assert abs(u.var() - 1 / 12) < 5 * math.sqrt(1 / 180 / n)
    counts, _ = np.histogram(u, 20, (0.0, 1.0))
    expected = n / 20
    assert np.sum((counts - expected) ** 2 / expected) < 19 + 6 * math.sqrt(38)


def test_uniform_open_excludes_zero():
    u = draw_uniforms(rng.make_states([6])[0], 200_000, True)
    assert u.min() > 0.0 and u.max() < 1.0
    # with an all-zero-output state the open variant still stays in (0, 1)
    assert rng.uniform_open(np.zeros(4, np.uint64)) > 0.0


def test_uniform_resolution_is_53_bits():
    s = rng.make_states([8])[0]
    u = draw_uniforms(s, 1000, False)
    assert np.all(u * 2.0**53 == np.floor(u * 2.0**53))


@pytest.mark.parametrize("mean", [0.5, 1.0, 7.0])
def test_exponential_mean(mean):
    n = 500_000
    e = draw_exponentials(rng.make_states([11])[0], n, mean)
    assert e.min() > 0.0
    assert abs(e.mean() - mean) < 5 * mean / math.sqrt(n)
    assert abs(np.std(e) - mean) < 5 * mean * math.sqrt(2) / math.sqrt(n)
    # memoryless tail: P(X > 2 mean) = e^-2
    assert abs(np.mean(e > 2 * mean) - math.exp(-2)) < 5 * math.sqrt(math.exp(-2) / n)


# ---- reproducibility ------------------------------------------------------------------------

def test_same_seed_same_stream():
    a = rng.make_states([42])[0]
    b = rng.make_states([42])[0]
    np.testing.assert_array_equal(draw_normals(a, 5000), draw_normals(b, 5000))
    np.testing.assert_array_equal(a, b)


def test_different_seeds_differ():
    states = rng.make_states(list(range(16)))
    assert len({tuple(int(w) for w in row) for row in states}) == 16
    streams = [draw_u64(row.copy(), 64) for row in states]
    for i in range(16):
        for j in range(i + 1, 16):
            assert not np.any(streams[i] == streams[j])
    z0 = draw_normals(states[0].copy(), 1000)
    z1 = draw_normals(states[1].copy(), 1000)
    assert abs(np.corrcoef(z0, z1)[0, 1]) < 0.2


def test_batch_rows_are_independent_of_each_other():
    # a row's stream depends only on its own seed, not on its position or neighbours in the batch
    alone = rng.make_states([7])[0]
    in_batch = rng.make_states([3, 1, 7, 9])[2]
    np.testing.assert_array_equal(alone, in_batch)


def test_seed_is_reduced_mod_2_64():
    np.testing.assert_array_equal(rng.make_states([-1])[0], rng.make_states([2**64 - 1])[0])
    np.testing.assert_array_equal(rng.make_states([2**64 + 3])[0], rng.make_states([3])[0])


def test_copied_state_continues_identically():
    s = rng.make_states([2024])[0]
    draw_normals(s, 1234)                       # advance into the middle of the stream
    snap = s.copy()                             # what a snapshot stores
    mixed_a = [rng.normal(s), rng.uniform(s), rng.exponential(s, 2.0)]
    ahead = draw_normals(s, 10_000)
    mixed_b = [rng.normal(snap), rng.uniform(snap), rng.exponential(snap, 2.0)]
    again = draw_normals(snap, 10_000)
    assert mixed_a == mixed_b
    np.testing.assert_array_equal(ahead, again)
    np.testing.assert_array_equal(s, snap)


def test_state_survives_npz_round_trip(tmp_path):
    s = rng.make_states([1, 2])
    draw_normals(s[1], 77)
    np.savez(tmp_path / "rng.npz", rng=s)
    back = np.load(tmp_path / "rng.npz")["rng"]
    assert back.dtype == np.uint64
    np.testing.assert_array_equal(draw_normals(back[1], 100), draw_normals(s[1], 100))
