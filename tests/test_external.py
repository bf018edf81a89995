"""Controller "external": the caller's accelerations run through the step like any controller's."""
import numpy as np
import pytest

from microsim.errors import ConfigError
from microsim import external, scenarios
from microsim.kernels.longitudinal import fs_raw
from microsim.params import read
from microsim.simulate import Stepper, simulate, warm_states
from microsim.state import copy_state


def _expert_actions(P, view):
    """The expert's own command for every observed AV, from the view's raw (unscaled) inputs."""
    act = np.zeros(view.mask.shape)
    for b in range(view.mask.shape[0]):
        p = read(P, b)
        for m in range(int(view.n[b])):
            v, v_l, gap, has = view.raw[b, m]
            act[b, m] = fs_raw(p, p.end_speed, v, has > 0.0, v_l, gap)
    return act


@pytest.mark.parametrize("preset, overrides, steps", [
    ("highway-1lane", {"sim.warmup": 600.0, "av.penetration": 0.2}, 400),
    ("i210", {"sim.warmup": 900.0, "inflow.rate": 2300.0}, 300),
    ("ring", {"av.penetration": 0.1, "road.lanes": 2, "ring.vehicles": 20, "lane_change.enabled": True,
              "sim.warmup": 60.0}, 300),
])
def test_external_fed_the_experts_actions_is_the_expert_bit_for_bit(preset, overrides, steps):
    cfg = scenarios.get(preset, overrides)
    start, _, _ = warm_states([cfg], use_cache=False, threads=1)
    expert = Stepper.of(cfg.with_controller("expert"), copy_state(start))
    ext = Stepper.of(cfg.with_controller("external"), copy_state(start))
    seen = set()
    for _ in range(steps):
        view = external.observe(ext, max_avs=64)
        seen.update(view.vid[view.mask].tolist())
        external.act(ext, view, _expert_actions(ext.P, view))
        ext.step(1)
        expert.step(1)
    assert len(seen) >= 3, "the test drove too few AVs to mean anything"
    for f in expert.state._fields:
        np.testing.assert_array_equal(getattr(ext.state, f), getattr(expert.state, f), err_msg=f)


def test_ids_are_never_reused_and_the_observation_is_the_policys():
    cfg = scenarios.get("highway-1lane", {"sim.warmup": 300.0, "av.penetration": 0.3, "av.controller": "external"})
    start, _, _ = warm_states([cfg], use_cache=False, threads=1)
    st = Stepper.of(cfg, start)
    ids_by_slot, ever = {}, set()
    for _ in range(600):
        view = external.observe(st, max_avs=64)
        for vid, slot in zip(view.vid[0, :view.n[0]], view.slot[0, :view.n[0]]):
            assert ids_by_slot.get(slot, vid) == vid or vid not in ever  # a slot's new occupant has a new id
            ids_by_slot[slot] = vid
            ever.add(int(vid))
        assert (view.obs[0, :view.n[0], 0] == view.raw[0, :view.n[0], 0] / 10.0).all()  # v / 10 (docs/model.md 6)
        assert view.obs.shape[2] == 3 * (cfg.obs.history + 1)
        external.act(st, view, np.full(view.mask.shape, 0.5))
        st.step(1)
    assert len(ever) >= 5


def test_too_many_avs_for_max_avs_is_a_clear_error():
    cfg = scenarios.get("ring", {"av.penetration": 0.5, "av.controller": "external", "sim.warmup": 0.0})
    with pytest.raises(ConfigError, match=r"max_avs=2 is below the 11 controlled AVs"):
        external.observe(Stepper.of(cfg), max_avs=2)


def test_simulate_refuses_external_without_a_caller():
    with pytest.raises(ConfigError, match="av.controller=external"):
        simulate(scenarios.get("ring", {"av.controller": "external", "av.penetration": 0.1}))
