"""The roads of segments as the field draws them (docs/model.md section 4): the authors' I-210
subnetwork, Flow's merge and lane drop. Each preset runs clean: no collision, nobody stuck at a
lane's end, vehicles conserved, and lanes emptied where they end."""
import numpy as np
import pytest

from microsim import scenarios
from microsim.simulate import simulate

SHORT = {  # [s] enough for the lane ends and the ramp to be used, short enough for the edit loop
    "i210-network": {"sim.warmup": 300.0, "sim.horizon": 120.0},
    "merge": {"sim.warmup": 120.0, "sim.horizon": 120.0},
    "lane-drop": {"sim.warmup": 120.0, "sim.horizon": 120.0},
}


@pytest.fixture(scope="module")
def runs():
    return {name: simulate(scenarios.get(name, ov), use_cache=False, threads=1) for name, ov in SHORT.items()}


@pytest.mark.parametrize("name", sorted(SHORT))
def test_a_preset_runs_clean(runs, name):
    m, st = runs[name].metrics[0], runs[name].state
    assert m["collisions"] == 0
    assert m["vehicles_stuck"] == 0
    assert m["vehicles_entered"] == m["vehicles_exited"] + m["vehicles_final"]
    assert m["vehicles_final"] == int(st.active[0].sum()) > 0


@pytest.mark.parametrize("name", sorted(SHORT))
def test_no_vehicle_stands_past_its_lanes_end(runs, name):
    cfg, st = scenarios.get(name, SHORT[name]), runs[name].state
    on = st.active[0]
    for lane, stretches in enumerate(cfg.road.layout().intervals):
        x = st.x[0, on & (st.lane[0] == lane)]
        inside = np.zeros(len(x), bool)
        for s, e in stretches:
            inside |= (x >= s) & (x + cfg.vehicle.length <= e)
        assert inside.all(), f"{name}: lane {lane} holds vehicles outside its stretches {stretches}: {x[~inside]}"


def test_the_merge_ramp_feeds_the_highway(runs):
    m = runs["merge"].metrics[0]
    # 100 veh/h from the ramp over 240 s is about 6-7 vehicles, each of which must change lanes to go on
    assert m["lane_changes"] >= 3
    assert m["outflow_vph_per_lane"] > 1000.0  # the one highway lane carries most of its 2000 veh/h demand


def test_the_lane_drop_merges_its_outer_lanes(runs):
    m, st = runs["lane-drop"].metrics[0], runs["lane-drop"].state
    assert m["lane_changes"] > 20
    # past the second drop (830 m) only lane 1 exists
    far = st.active[0] & (st.x[0] >= 830.0)
    assert set(np.unique(st.lane[0, far])) <= {1}


def test_i210_network_uses_its_auxiliary_lanes(runs):
    st = runs["i210-network"].state
    assert runs["i210-network"].metrics[0]["lane_changes"] > 0
    assert st.active[0].sum() > 300


def test_grid_needs_a_slow_segment(refused):
    from microsim.cli.main import main
    refused(main, ["run", "merge", "--grid"], "no slow segment")


def test_every_preset_is_a_gymnasium_id():
    gym = pytest.importorskip("gymnasium")
    import microsim.envs  # noqa: F401  (registers the ids)
    for name in ("i210-network", "merge", "lane-drop"):
        assert f"{name}-v0" in gym.registry
