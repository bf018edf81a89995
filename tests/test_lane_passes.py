"""The step's passes over a lane (microsim/kernels/lane_passes.py) against the sequential step they replace.

- `moves` + `bound_holds` + `settle` against `safe_step` called vehicle after vehicle, each behind
  its leader's final state, on dense random lanes where the bound binds often and in chains.
- The run length: the same scenarios stepped with lanes cut into runs of 2 (or 3) vehicles and
  of 512 end with every State array bit for bit equal. With runs of 512 the highway's lanes fit in one run, keep
  their rows from the accelerations to the move and reuse them where the lane changes left a
  lane as it was; with runs of 2 they never do.
- `load` and `store` (copies where a run's slots are consecutive) against `gather` and `scatter`.
- `paper_segments` on consecutive slots (vectorised) against its slot-by-slot path.
"""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as hst

from microsim import scenarios
from microsim.kernels import lane_passes as LP
from microsim.kernels.integrate import safe_step
from microsim.params import pack, read
from microsim.simulate import Stepper
from microsim.state import make_state

P = read(pack(scenarios.get("i210"))[None], 0)
LENGTH, B_E, DT = P.veh_length, P.b_emerg, P.dt  # [m], [m/s^2], [s]


def sequential(xs, vs, at, has0, x0, v0):
    """The sequential step: each vehicle by safe_step behind its leader's final state."""
    n = len(xs)
    xn, vn, code = np.zeros(n), np.zeros(n), np.zeros(n, np.int64)
    for k in range(n):
        x_l, v_l = (xn[k - 1], vn[k - 1]) if k > 0 else (x0, v0)
        xn[k], vn[k], code[k] = safe_step(xs[k], vs[k], at[k], DT, k > 0 or has0, x_l, v_l, LENGTH, B_E)
    return xn, vn, code


def passes(xs, vs, at, has0, x0, v0):
    n, p = len(xs), P
    xn, vn, am = np.zeros(n), np.zeros(n), np.zeros(n)
    ok, code = np.zeros(n, np.uint8), np.zeros(n, np.uint8)
    LP.moves(p, xs, vs, at, n, xn, vn)
    LP.bound_holds(p, xn, vn, n, has0, x0, v0, ok)
    counts = LP.settle(p, xs, vs, at, at.copy(), ok, n, has0, x0, v0, xn, vn, am, code)
    return xn, vn, code, counts


@settings(max_examples=300, deadline=None)
@given(seed=hst.integers(0, 2**31 - 1), n=hst.integers(1, 40), dense=hst.booleans(), has0=hst.booleans())
def test_settle_equals_the_sequential_safety_bound(seed, n, dense, has0):
    r = np.random.default_rng(seed)
    gaps = r.uniform(0.0, 2.0 if dense else 30.0, n)  # bumper-to-bumper gaps behind each leader [m]
    xs = 1000.0 - np.cumsum(gaps + LENGTH)
    vs = r.uniform(0.0, 30.0, n)
    at = r.uniform(-9.0, 3.0, n)
    x0, v0 = 1000.0 + r.uniform(-LENGTH, 5.0), r.uniform(0.0, 30.0)
    want_x, want_v, want_code = sequential(xs, vs, at, has0, x0, v0)
    got_x, got_v, got_code, (n_safe, n_hard, n_coll) = passes(xs, vs, at, has0, x0, v0)
    np.testing.assert_array_equal(got_x, want_x)
    np.testing.assert_array_equal(got_v, want_v)
    np.testing.assert_array_equal(got_code, want_code)
    assert (n_safe, n_hard, n_coll) == ((want_code > 0).sum(), (want_code == 2).sum(), (want_code == 3).sum())


def test_dense_lanes_bind_in_chains():
    """The property above is not vacuous: dense random lanes have bounded vehicles behind bounded leaders."""
    r = np.random.default_rng(5)
    chains = 0
    for _ in range(50):
        n = 30
        xs = 1000.0 - np.cumsum(r.uniform(0.0, 2.0, n) + LENGTH)
        _, _, code = sequential(xs, r.uniform(0, 30, n), r.uniform(-9, 3, n), True, 1001.0, 0.0)
        chains += int(np.sum((code[1:] > 0) & (code[:-1] > 0)))
    assert chains > 50


def _run(cfgs, steps, chunk):
    st = make_state(cfgs)
    stepper = Stepper(np.stack([pack(c) for c in cfgs]), st, lane_run=chunk)
    stepper.step(steps)
    return st


CASES = {
    # one lane of 60 vehicles with Follower Stopper AVs, and two lanes of 40 with the expert, both noisy
    "ring_1lane": [scenarios.get("ring", {"ring.vehicles": 60, "ring.length": 700.0, "av.controller": "fs",
                                          "av.penetration": 0.1, "sim.warmup": 40.0})],
    "ring_2lanes": [scenarios.get("ring", {"ring.vehicles": 40, "ring.length": 480.0, "road.lanes": 2,
                                           "av.controller": "expert", "av.penetration": 0.2, "sim.warmup": 40.0,
                                           "sim.seed": 3})],
    # an open road with lane changes, the expert AVs, inflow and exits, under both limit models
    "highway": [scenarios.get("i210", {"road.lanes": 3, "road.section_length": 600.0, "sim.warmup": 120.0,
                                        "av.controller": "expert"}),
                scenarios.get("i210", {"road.lanes": 3, "road.section_length": 600.0, "sim.warmup": 120.0,
                                        "av.controller": "expert", "road.limit_model": "desired",
                                        "road.approach": True, "sim.seed": 7})],
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("chunk", [2, 3])
def test_short_runs_change_nothing(case, chunk):
    cfgs = CASES[case]
    steps = 500
    a, b = _run(cfgs, steps, chunk), _run(cfgs, steps, LP.LANE_RUN)
    assert b.count.max() > chunk  # lanes do span several runs
    for name in a._fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@settings(max_examples=100, deadline=None)
@given(n=hst.integers(1, 40), start=hst.integers(0, 20), shuffle=hst.booleans(), seed=hst.integers(0, 2**31))
def test_load_and_store_are_gather_and_scatter(n, start, shuffle, seed):
    """Consecutive slots (a ring's lanes) take the copies, any other order the gathers: both the same."""
    r = np.random.default_rng(seed)
    order_l = np.arange(start, start + n, dtype=np.int32)
    if shuffle and n > 1:
        order_l = r.permutation(order_l).astype(np.int32)
    consecutive = bool(np.all(np.diff(order_l) == 1))
    N = start + n + 3
    x, v, av = r.normal(size=N), r.normal(size=N), r.integers(0, 2, N).astype(np.bool_)
    rows = np.zeros((2, 3, n))
    flags = np.zeros((2, n), np.bool_)
    assert LP.load(order_l, n, x, v, av, rows[0, 0], rows[0, 1], flags[0]) == consecutive
    LP.gather(order_l, n, x, v, av, rows[1, 0], rows[1, 1], flags[1])
    np.testing.assert_array_equal(rows[0], rows[1])
    np.testing.assert_array_equal(flags[0], flags[1])
    out = [np.zeros((3, N)), np.zeros((3, N))]
    new = r.normal(size=(3, n))
    LP.store(consecutive, order_l, n, new[0], new[1], new[2], out[0][0], out[0][1], out[0][2])
    LP.scatter(order_l, n, new[0], new[1], new[2], out[1][0], out[1][1], out[1][2])
    np.testing.assert_array_equal(out[0], out[1])


@settings(max_examples=100, deadline=None)
@given(m=hst.integers(1, 60), start=hst.integers(0, 10), late=hst.booleans(), seed=hst.integers(0, 2**31))
def test_segments_of_consecutive_slots_as_slot_by_slot(m, start, late, seed):
    """paper_segments' vectorised path (a run in consecutive slots) grows, records and clears the
    same segments, and adds the same values in the same order, as its slot-by-slot path."""
    from microsim import accumulators as ACC
    from microsim.kernels.step import paper_segments
    r = np.random.default_rng(seed)
    slots = np.arange(start, start + m, dtype=np.int32)
    xs = r.uniform(0.0, 1000.0, m)
    xn = xs + r.uniform(0.0, 15.0, m)
    f1, f2 = r.uniform(0.0, 5.0, m), r.uniform(0.0, 5.0, m)
    seg0 = np.zeros((3, start + m + 2))
    seg0[0] = r.uniform(0.0, 50.0, seg0.shape[1])  # some complete their 50 m this step, some do not
    seg0[1:] = r.uniform(0.0, 20.0, (2, seg0.shape[1]))
    out = []
    for run_slots in (True, False):
        seg, acc = seg0.copy(), np.zeros(ACC.NACC)
        paper_segments(P, acc, late, m, slots, run_slots, xs, xn, f1, f2, seg)
        out.append((seg, acc))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert (out[0][0][0, start:start + m] == 0.0).any() or not (seg0[0, start:start + m] + xn - xs >= 50.0).any()
