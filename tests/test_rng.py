"""Counter-based random numbers (microsim/rng.py): known answers, a golden table, the frozen tables
worked out again, the edge path's exp and log against mpmath, distributions and independence of order."""
import math

import mpmath as mp
import numba
import numpy as np
import pytest

from microsim import rng
from microsim import ziggurat_tables as ZT

M64 = 2**64 - 1
GAMMA = 0x9E3779B97F4A7C15
SEED = 20240601
N_VID, N_STEP = 2000, 1000  # 2,000,000 normals: vehicles x steps, as the simulator lays them out


# ---- pure-Python oracles --------------------------------------------------------------------

def py_mix64(z):
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def py_draw(key, vid, s, purpose):
    return py_mix64((py_mix64(key ^ vid) + (2 * s + purpose) * GAMMA) & M64)


def py_normal(u):
    """The ziggurat of microsim/rng.py on Python integers, with exp and log from mpmath."""
    exp = lambda x: float(mp.exp(x))  # noqa: E731
    log = lambda x: float(mp.log(x))  # noqa: E731
    unit = lambda w: (w >> 11) * 2.0**-53  # noqa: E731
    unit_open = lambda w: ((w >> 12) + 0.5) * 2.0**-52  # noqa: E731
    state = u
    while True:
        iz, hz = u & 127, (u >> 32) & 0xFFFFFFFF
        hz = hz - 2**32 if hz >= 2**31 else hz
        if abs(hz) < int(ZT.KN[iz]):
            return hz * float(ZT.WN[iz])
        x = hz * float(ZT.WN[iz])
        if iz == 0:
            while True:
                state = (state + GAMMA) & M64
                xt = -log(unit_open(py_mix64(state))) / ZT.R
                state = (state + GAMMA) & M64
                y = -log(unit_open(py_mix64(state)))
                if y + y >= xt * xt:
                    return ZT.R + xt if hz > 0 else -(ZT.R + xt)
        state = (state + GAMMA) & M64
        if ZT.FN[iz] + unit(py_mix64(state)) * (ZT.FN[iz - 1] - ZT.FN[iz]) < exp(-0.5 * x * x):
            return x
        state = (state + GAMMA) & M64
        u = py_mix64(state)


# ---- batched draws inside numba -------------------------------------------------------------

@numba.njit
def grid_draws(key, n_vid, n_step, purpose):
    """The draws of vehicles 0..n_vid-1 at steps 0..n_step-1, (step, vehicle): normals for NOISE,
    uniforms for LOOK, as the step uses them."""
    out = np.empty((n_step, n_vid))
    for s in range(n_step):
        w = rng.step_word(s, purpose)
        for v in range(n_vid):
            u = rng.vehicle_draw(key, v, w)
            out[s, v] = rng.normal(u) if purpose == rng.NOISE else rng.unit(u)
    return out


@numba.njit
def scenario_draws(row, n, kind, mean):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.uniform(row) if kind == 0 else rng.exponential(row, mean)
    return out


@numba.njit
def exp_many(x):
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = rng.exp_neg(x[i])
    return out


@numba.njit
def log_many(x):
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = rng.log_unit(x[i])
    return out


def key_of(seed):
    return np.uint64(rng.scenario_key(np.uint64(seed)))


@pytest.fixture(scope="module")
def normals():
    return grid_draws(key_of(SEED), N_VID, N_STEP, rng.NOISE)


def norm_sf(x):
    """P(Z > x) for a standard normal."""
    return 0.5 * math.erfc(x / math.sqrt(2.0))


# ---- known answers --------------------------------------------------------------------------

def test_splitmix64_known_answers():
    # the published SplitMix64 stream from state 0 (Steele, Lea, Flood 2014; Vigna's splitmix64.c)
    x, out = np.uint64(0), []
    for _ in range(4):
        x, z = rng.splitmix64(x)
        x = np.uint64(x)  # back from Python: an int above 2^63 would be typed int64
        out.append(int(z))
    assert out == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F, 0xF88BB8A8724C81EC]


@pytest.mark.parametrize("z", [0, 1, GAMMA, 2**63, M64, 0x0123456789ABCDEF])
def test_mix64_matches_python(z):
    assert int(rng.mix64(np.uint64(z))) == py_mix64(z)


@pytest.mark.parametrize("seed, vid, s, purpose", [(0, 0, 0, 0), (SEED, 17, 12345, 1), (2**63 + 7, 2**40, 10**6, 0)])
def test_draw_is_its_documented_formula(seed, vid, s, purpose):
    key = int(key_of(seed))
    assert key == py_mix64((seed + GAMMA) & M64)
    word = rng.step_word(np.uint64(s), purpose)
    assert int(rng.vehicle_draw(np.uint64(key), np.uint64(vid), np.uint64(word))) == py_draw(key, vid, s, purpose)


def test_golden_table():
    # the first draws of the scenario seed 20240601 at step 3: a change to the stream changes these
    key = key_of(SEED)
    assert int(key) == 0x068765767C3CF2F8
    noise = [float(rng.normal(np.uint64(rng.vehicle_draw(key, np.uint64(v), np.uint64(rng.step_word(np.uint64(3), rng.NOISE)))))).hex()
             for v in range(6)]
    assert noise == ['-0x1.c363414e4d0ddp-3', '-0x1.4111026790fd9p-1', '-0x1.fd920d9d63a51p-1',
                     '-0x1.a6a06d7a1230ap-2', '-0x1.d0930e691bd52p-1', '0x1.10a3319c984ebp-1']
    looks = [float(rng.unit(np.uint64(rng.vehicle_draw(key, np.uint64(v), np.uint64(rng.step_word(np.uint64(3), rng.LOOK)))))).hex()
             for v in range(3)]
    assert looks == ['0x1.070da1c584f58p-1', '0x1.459ecef29514fp-1', '0x1.ae62be14d76b2p-1']
    row = rng.make_states([SEED])[0]
    assert [float(e).hex() for e in scenario_draws(row, 3, 1, 2.0)] == [
        '0x1.662ff4c7c018ep-3', '0x1.1e0c4ac75419cp+2', '0x1.1511e6e034dd4p+2']
    assert int(row[1]) == 3  # the scenario stream counted its draws


def test_normals_match_the_python_ziggurat():
    # 20,000 draws, about 240 of them through the edge path (wedges and tail), against the oracle
    key, hits = int(key_of(7)), 0
    for v in range(20_000):
        u = py_draw(key, v, 5, 0)
        got = float(rng.normal(np.uint64(u)))
        assert got == py_normal(u), v
        hits += not bool(rng.normal_fast(np.uint64(u))[1])
    assert hits > 150


def test_ziggurat_tables_worked_out_again():
    # every entry, bit for bit, from the layer recursion at 60 digits (microsim/ziggurat_tables.py)
    mp.mp.dps = 60
    R, V, M1 = mp.mpf("3.442619855899"), mp.mpf("9.91256303526217e-3"), mp.mpf(2)**31
    kn, wn, fn = [0] * 128, [0] * 128, [0] * 128
    dn = tn = R
    q = V / mp.exp(-dn * dn / 2)
    kn[0], wn[0], wn[127], fn[0], fn[127] = int(mp.floor(dn / q * M1)), q / M1, dn / M1, mp.mpf(1), mp.exp(-dn * dn / 2)
    for i in range(126, 0, -1):
        dn = mp.sqrt(-2 * mp.log(V / dn + mp.exp(-dn * dn / 2)))
        kn[i + 1] = int(mp.floor(dn / tn * M1))
        tn = dn
        fn[i], wn[i] = mp.exp(-dn * dn / 2), dn / M1
    mp.mp.dps = 15
    assert [int(k) for k in ZT.KN] == kn
    assert [float(w) for w in wn] == list(ZT.WN)
    assert [float(f) for f in fn] == list(ZT.FN)
    assert ZT.KN[0] == 0x76AD2212  # as in Marsaglia & Tsang's (2000) published rnor tables
    assert ZT.R == 3.442619855899 and ZT.V == 9.91256303526217e-3


def _ulps(got, want):
    return abs(got - want) / math.ulp(want)


def test_exp_within_one_ulp_of_mpmath():
    mp.mp.dps = 40
    g = np.random.default_rng(1)
    x = np.concatenate([-g.uniform(0.0, 0.5 * ZT.R ** 2, 20_000), -g.uniform(0.0, 700.0, 2_000),
                        [0.0, -1e-300, -math.log(2) / 2, -math.log(2), -5.925]])
    got = exp_many(x)
    worst = max(_ulps(a, float(mp.exp(mp.mpf(b)))) for a, b in zip(got, x))
    mp.mp.dps = 15
    assert worst <= 1.0, worst


def test_log_within_one_ulp_of_mpmath():
    mp.mp.dps = 40
    g = np.random.default_rng(2)
    u = np.concatenate([g.uniform(0.0, 1.0, 20_000), 2.0 ** -g.uniform(0, 53, 2_000),
                        [2.0**-53, 0.5 * 2.0**-53, 1.0 - 2.0**-53, 0.5, math.sqrt(0.5), 1.0]])
    u = u[u > 0]
    got = log_many(u)
    worst = max(_ulps(a, float(mp.log(mp.mpf(b)))) if b != 1.0 else abs(a) for a, b in zip(got, u))
    mp.mp.dps = 15
    assert worst <= 1.0, worst
    assert rng.log_unit(1.0) == 0.0


# ---- distributions --------------------------------------------------------------------------

def test_normal_moments(normals):
    z = normals.ravel()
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
    z = normals.ravel()
    n = z.size
    if two_sided:
        p, hits = 2 * norm_sf(x), np.count_nonzero(np.abs(z) > x)
    elif x > 0:
        p, hits = norm_sf(x), np.count_nonzero(z > x)
    else:
        p, hits = norm_sf(-x), np.count_nonzero(z < x)
    assert abs(hits / n - p) < 5 * math.sqrt(p * (1 - p) / n), (name, hits / n, p)


def test_normal_histogram_chi_square(normals):
    # 64 bins over [-4, 4] plus two tails; catches a wrong layer edge or table entry
    edges = np.concatenate(([-np.inf], np.linspace(-4.0, 4.0, 65), [np.inf]))
    counts, _ = np.histogram(normals, edges)
    cdf = np.array([0.0 if e == -np.inf else 1.0 if e == np.inf else 1.0 - norm_sf(e) for e in edges])
    expected = np.diff(cdf) * normals.size
    chi2 = np.sum((counts - expected) ** 2 / expected)
    k = len(counts) - 1
    assert chi2 < k + 6 * math.sqrt(2 * k), chi2


def test_normal_tail_beyond_r_is_exact(normals):
    # beyond R draws come from the exact tail: conditional mean E[Z | Z > R] = phi(R) / P(Z > R)
    tail = np.abs(normals[np.abs(normals) > ZT.R])
    want = math.exp(-0.5 * ZT.R ** 2) / math.sqrt(2 * math.pi) / norm_sf(ZT.R)
    assert tail.size > 500
    assert abs(tail.mean() - want) < 5 * tail.std() / math.sqrt(tail.size)


def test_neighbours_in_id_and_in_time_are_uncorrelated(normals):
    n = normals.size
    for a, b in ((normals[:, :-1], normals[:, 1:]), (normals[:-1], normals[1:])):  # next vehicle; next step
        assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 5 / math.sqrt(n)
    z = normals.ravel()  # magnitude and sign come from disjoint bits
    assert abs(np.corrcoef(np.abs(z), np.sign(z))[0, 1]) < 5 / math.sqrt(n)


def test_look_uniforms(normals):
    u = grid_draws(key_of(SEED), N_VID, 500, rng.LOOK)
    n = u.size
    assert u.min() >= 0.0 and u.max() < 1.0
    assert np.all(u * 2.0**53 == np.floor(u * 2.0**53))  # 53 random bits
    assert abs(u.mean() - 0.5) < 5 * math.sqrt(1 / 12 / n)
    counts, _ = np.histogram(u, 50, (0.0, 1.0))
    assert np.sum((counts - n / 50) ** 2 / (n / 50)) < 49 + 6 * math.sqrt(98)
    # a vehicle's look and its noise at the same step are independent
    assert abs(np.corrcoef(u.ravel(), normals[:500].ravel())[0, 1]) < 5 / math.sqrt(n)


@pytest.mark.parametrize("mean", [0.5, 7.0])
def test_scenario_exponentials(mean):
    n = 300_000
    e = scenario_draws(rng.make_states([11])[0], n, 1, mean)
    assert e.min() > 0.0
    assert abs(e.mean() - mean) < 5 * mean / math.sqrt(n)
    assert abs(np.std(e) - mean) < 5 * mean * math.sqrt(2) / math.sqrt(n)
    assert abs(np.mean(e > 2 * mean) - math.exp(-2)) < 5 * math.sqrt(math.exp(-2) / n)


def test_scenario_uniforms():
    n = 300_000
    u = scenario_draws(rng.make_states([5])[0], n, 0, 0.0)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 5 * math.sqrt(1 / 12 / n)
    assert rng.unit_open(np.uint64(0)) > 0.0 and rng.unit_open(np.uint64(M64)) < 1.0


# ---- independence of order, batch and history -----------------------------------------------

def test_draws_do_not_depend_on_visiting_order():
    key = key_of(3)
    w = np.uint64(rng.step_word(np.uint64(9), rng.NOISE))
    ids = np.arange(50, dtype=np.uint64)
    forward = [rng.normal(np.uint64(rng.vehicle_draw(key, i, w))) for i in ids]
    backward = [rng.normal(np.uint64(rng.vehicle_draw(key, i, w))) for i in ids[::-1]][::-1]
    assert forward == backward


def test_vehicle_seeds_are_the_draws_seeds():
    keys = rng.make_states([1, 2])[:, 0].copy()
    vid = np.arange(10, dtype=np.int64)[None].repeat(2, 0)
    out = np.zeros((2, 10), np.uint64)
    rng.vehicle_seeds(keys, vid, out)
    w = np.uint64(rng.step_word(np.uint64(4), rng.NOISE))
    for b in range(2):
        for i in range(10):
            assert rng.mix64(np.uint64((int(out[b, i]) + int(w)) % 2**64)) == rng.vehicle_draw(keys[b], np.uint64(i), w)
    assert len({int(s) for s in out.ravel()}) == 20


def test_batch_rows_are_independent_of_each_other():
    alone = rng.make_states([7])[0]
    in_batch = rng.make_states([3, 1, 7, 9])[2]
    np.testing.assert_array_equal(alone, in_batch)
    assert len({int(r[0]) for r in rng.make_states(list(range(64)))}) == 64


def test_seed_is_reduced_mod_2_64():
    np.testing.assert_array_equal(rng.make_states([-1])[0], rng.make_states([2**64 - 1])[0])
    np.testing.assert_array_equal(rng.make_states([2**64 + 3])[0], rng.make_states([3])[0])


def test_scenario_stream_continues_from_a_copy(tmp_path):
    s = rng.make_states([2024])[0]
    scenario_draws(s, 1234, 0, 0.0)
    np.savez(tmp_path / "rng.npz", rng=s)  # what a snapshot stores
    back = np.load(tmp_path / "rng.npz")["rng"]
    assert back.dtype == np.uint64
    np.testing.assert_array_equal(scenario_draws(back, 100, 1, 2.0), scenario_draws(s, 100, 1, 2.0))
