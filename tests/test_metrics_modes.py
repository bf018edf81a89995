"""sim.metrics = lean against full, and the common random numbers of the counter-based noise."""
import math

import numpy as np
import pytest

from microsim import accumulators as ACC
from microsim import rng, scenarios
from microsim.errors import ConfigError
from microsim.metrics import LEAN_MISSING
from microsim.simulate import Stepper, simulate, warm_states

CASES = {  # a ring, a straight road with lane changes and AVs, a road of segments
    "ring": ("ring", {"sim.horizon": 60.0}),
    "i210_expert": ("i210", {"sim.warmup": 120.0, "sim.horizon": 40.0, "av.controller": "expert",
                             "av.penetration": 0.1}),
    "merge": ("merge", {"sim.warmup": 60.0, "sim.horizon": 40.0}),
}
DYNAMICS = ("x", "v", "a", "lane", "active", "is_av", "order", "count", "rng", "vseed", "wait", "vid", "hist")


@pytest.mark.parametrize("name", sorted(CASES))
def test_lean_keeps_the_dynamics_and_the_rewards_sums(name):
    preset, ov = CASES[name]
    full = simulate(scenarios.get(preset, ov), threads=1, use_cache=False)
    lean = simulate(scenarios.get(preset, {**ov, "sim.metrics": "lean"}), threads=1, use_cache=False)
    for f in DYNAMICS:
        np.testing.assert_array_equal(getattr(full.state, f), getattr(lean.state, f), err_msg=f)
    mf, ml = full.metrics[0], lean.metrics[0]
    for k in ("mean_speed", "accel_abs_mean", "mpg", "mpg_paper_code", "distance_m", "vehicle_steps_control_range",
              "av_share", "lane_changes", "safety_interventions", "vehicles_exited"):
        assert ml[k] == mf[k] or (math.isnan(ml[k]) and math.isnan(mf[k])), k
    for k in LEAN_MISSING:
        if k in mf:
            assert math.isnan(ml[k]) and not math.isnan(mf[k]), k
    assert (ml["metrics"], mf["metrics"]) == ("lean", "full")
    # the lean step left the paper's segments and the speeds' squares out (the kernel, not the report)
    assert not lean.state.seg.any() and full.state.seg.any()
    assert lean.state.acc[0, ACC.SUM_V2] == 0.0 < full.state.acc[0, ACC.SUM_V2]
    assert lean.state.acc[0, ACC.SUM_V] == full.state.acc[0, ACC.SUM_V]


def test_a_bad_metrics_value_and_a_mixed_batch_are_refused():
    with pytest.raises(ConfigError, match="metrics"):
        scenarios.get("ring", {"sim.metrics": "some"})
    with pytest.raises(ConfigError, match="sim.metrics"):
        simulate([scenarios.get("ring"), scenarios.get("ring", {"sim.metrics": "lean"})], use_cache=False)


def test_the_same_human_gets_the_same_noise_under_two_controllers():
    # one step of i210 (lane changes: the step keeps each slot's noise in Work.noise) from one warm
    # state under the all-human baseline and under the expert: every human's noise is the same, and
    # it is its own draw at the step, sqrt(dt) sigma N(0, 1) of (key, vid, step)
    ov = {"sim.warmup": 120.0, "sim.horizon": 4.0}
    base = scenarios.get("i210", ov)
    warm, _, _ = warm_states([base], use_cache=False, threads=1)
    noise = {}
    for ctrl in ("idm", "expert"):
        cfg = scenarios.get("i210", {**ov, "av.controller": ctrl, "av.penetration": 0.2})
        stepper = Stepper.of([cfg], state=type(warm)(*(a.copy() for a in warm)))
        stepper.step(1)
        st = stepper.state
        humans = st.active[0] & ~st.is_av[0]
        noise[ctrl] = {int(st.vid[0, i]): float(stepper.work.noise[0, i]) for i in np.flatnonzero(humans)}
        step_drawn = int(st.step[0]) - 1
    shared = noise["idm"].keys() & noise["expert"].keys()
    assert len(shared) > 100
    assert all(noise["idm"][v] == noise["expert"][v] for v in shared)
    key, sig = warm.rng[0, 0], base.idm.noise * math.sqrt(base.sim.dt)
    word = np.uint64(rng.step_word(np.uint64(step_drawn), rng.NOISE))
    for v in list(shared)[:50]:
        assert noise["idm"][v] == sig * rng.normal(np.uint64(rng.vehicle_draw(key, np.uint64(v), word)))
