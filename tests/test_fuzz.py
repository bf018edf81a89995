"""The scenario fuzzer (tests/fuzz.py) under pytest: a few hundred derandomized cases, the
checker's own teeth, what the strategies reach, and the bugs it found, kept as regression tests."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, note, settings

import fuzz
from builders import highway_state
from microsim import accumulators as ACC
from microsim import geometry, scenarios
from microsim.state import make_state

FUZZ_CASES = 400      # about 5 s on one core after compile
SEGMENT_CASES = 120   # and as many again on drawn roads of segments, a few seconds more


@settings(max_examples=FUZZ_CASES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(fuzz.cases())
def test_every_valid_scenario_keeps_the_invariants(case):
    """Refusals (ConfigError) pass; every other case keeps every invariant, or the
    test fails, shrinks the case and prints its replay line (checked after every step)."""
    note(case.replay())
    outcome = fuzz.run_case(case)
    event(outcome)  # shown by --hypothesis-show-statistics


@settings(max_examples=SEGMENT_CASES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(fuzz.cases(geometry=fuzz.DRAWN))
def test_every_valid_road_of_segments_keeps_the_invariants(case):
    """The same on open roads of drawn segments only: lanes added and dropped on either side,
    on-ramps, slow last segments; a draw the parser refuses is a refusal."""
    note(case.replay())
    event(fuzz.run_case(case))


# ---- the checker has teeth -----------------------------------------------------------------------

def _ring():
    cfg = scenarios.get("ring", {"ring.vehicles": 6, "ring.length": 60.0, "road.lanes": 2})
    return cfg, make_state([cfg])


def _highway():
    cfg = scenarios.get("highway-1lane", {"road.entry_length": 20.0, "road.section_length": 200.0})
    return cfg, make_state([cfg])


def _overlap(cfg, st):
    lead, follow = st.order[0, 0, 0], st.order[0, 0, 1]
    st.x[0, follow] = st.x[0, lead] - 0.5 * cfg.vehicle.length


def _seam(cfg, st):
    st.x[0, st.order[0, 1, 0]] += 0.5 * cfg.ring.length  # the lane's front runs into its rear, a lap on


def _negative_speed(cfg, st):
    st.v[0, 3] = -1e-12


def _nan(cfg, st):
    st.x[0, 2] = np.nan


def _collision(cfg, st):
    st.acc[0, ACC.COLLISIONS] = 1.0


def _lost_vehicle(cfg, st):
    st.active[0, st.order[0, 0, 0]] = False


def _fuel_from_nothing(cfg, st):
    st.acc[0, ACC.FUEL_RAV4] = 1.0


def _entered_unseen(cfg, st):
    st.acc[0, ACC.ENTERED] = 1.0  # counted as entered, but on the road nowhere


def _negative_queue(cfg, st):
    st.waiting[0, 0] = -1


def _lane_drop():
    """lane-drop (lanes 0 and 3 end at 550 m, lane 2 at 830 m) with a vehicle in each lane."""
    cfg = scenarios.get("lane-drop")
    st, _, _ = highway_state(cfg, [(0, 500.0, 10.0, False), (1, 600.0, 10.0, False), (2, 700.0, 10.0, False),
                                   (3, 400.0, 10.0, False)])
    return cfg, st


def _slot(st, lane):
    return st.order[0, lane, 0]


def _past_lane_end(cfg, st):
    st.x[0, _slot(st, 0)] = 550.0 - cfg.vehicle.length + 1e-9  # its front a hair past lane 0's end


def _where_no_lane(cfg, st):
    st.x[0, _slot(st, 3)] = 560.0  # lane 3 ended at 550 m (and the lane list stays sorted)


def _wait_away_from_the_end(cfg, st):
    st.wait[0, _slot(st, 2)] = 0.4  # 130 m before its lane's end, at 10 m/s


def _queue_without_inflow(cfg, st):
    st.waiting[0, 1] = 1


def _merge_queue():
    """merge with nobody on the road: lane 0 is fed only by its ramp, lane 1 by the main inflow."""
    cfg = scenarios.get("merge", {"inflow.rate": 0.0})
    return cfg, make_state([cfg])


def _ramp_unaccounted(cfg, st):
    st.next_arrival[0, 0] += 3600.0 / 100.0  # the ramp's clock moved an arrival on, nobody entered or waits


@pytest.mark.parametrize("build,corrupt,message", [
    (_ring, _overlap, "overlaps its leader"),
    (_ring, _seam, "not sorted|ring seam|overlaps"),
    (_ring, _negative_speed, "negative speed"),
    (_ring, _nan, "non-finite"),
    (_ring, _collision, "COLLISIONS"),
    (_ring, _lost_vehicle, "lane list|entered"),
    (_ring, _fuel_from_nothing, "mpg|fuel"),
    (_highway, _entered_unseen, "entered"),
    (_highway, _negative_queue, "negative queue"),
    (_lane_drop, _past_lane_end, "passes its lane's end"),
    (_lane_drop, _where_no_lane, "does not exist"),
    (_lane_drop, _wait_away_from_the_end, "waits away"),
    (_merge_queue, _queue_without_inflow, "without inflow"),
    (_merge_queue, _ramp_unaccounted, "arrivals"),
])
def test_the_checker_catches_a_corrupted_state(build, corrupt, message):
    cfg, st = build()
    start = fuzz.Start(cfg, st)
    fuzz.check_state(cfg, st, start, "clean", None)
    corrupt(cfg, st)
    with pytest.raises(fuzz.InvariantError, match=message):
        fuzz.check_state(cfg, st, start, "corrupted", None)


def test_the_checker_fails_an_overlap_of_one_ulp():
    cfg, st = _ring()
    start = fuzz.Start(cfg, st)
    lead, follow = st.order[0, 0, 0], st.order[0, 0, 1]
    bumper = st.x[0, lead] - cfg.vehicle.length
    st.x[0, follow] = np.nextafter(bumper, np.inf)  # one ulp into the leader
    with pytest.raises(fuzz.InvariantError, match="overlaps"):
        fuzz.check_state(cfg, st, start, "one ulp", None)
    st.x[0, follow] = bumper + 1e-6
    with pytest.raises(fuzz.InvariantError, match="overlaps"):
        fuzz.check_state(cfg, st, start, "deeper", None)


def test_metrics_are_nan_exactly_where_nothing_was_measured():
    """An untouched accumulator row: every ratio metric is NaN, sums are 0, and the checker agrees."""
    cfg, st = _highway()
    fuzz.check_metrics(cfg, st, "empty")
    from microsim.metrics import scenario_metrics
    m = scenario_metrics(st.acc[0], cfg, 0, 0)
    assert all(math.isnan(m[k]) for k in fuzz.NAN_IFF_NOTHING + ("mpg", "approach_speed", "mpg_segments"))
    assert m["distance_m"] == 0.0 and m["outflow_vph_per_lane"] == 0.0


def test_a_refused_config_is_a_refusal_not_a_failure():
    case = fuzz.Case("ring", (("ring.vehicles", 30), ("ring.length", 100.0)))  # spacing below the length
    assert fuzz.run_case(case) == fuzz.REFUSED
    assert fuzz.classify(case) == (fuzz.REFUSED, "")


def test_unknown_keys_and_presets_are_refusals():
    assert fuzz.classify(fuzz.Case("ring", (("no_such_group.key", 1),))) == (fuzz.REFUSED, "")
    assert fuzz.classify(fuzz.Case("no-such-preset", ())) == (fuzz.REFUSED, "")


def test_any_other_exception_is_a_failure(monkeypatch):
    def broken(*args):
        raise IndexError("kernel fell over")
    monkeypatch.setattr(fuzz, "advance", broken)
    assert fuzz.classify(fuzz.Case("ring", (("sim.horizon", 5.0),))) == (fuzz.FAILED, "IndexError: kernel fell over")


def test_a_case_prints_as_a_replay_line_that_round_trips():
    case = fuzz.Case("ring", (("idm.noise", 0.30000000000000004), ("road.approach", True), ("road.lanes", 2)))
    assert case.replay() == ("python -m tests.fuzz --replay ring idm.noise=0.30000000000000004 road.approach=true "
                             "road.lanes=2")
    from microsim.overrides import parse_set_args
    assert scenarios.get("ring", parse_set_args(case.as_sets())) == scenarios.get("ring", dict(case.overrides))


# ---- what the strategies reach -------------------------------------------------------------------

@pytest.fixture(scope="module")
def drawn():
    """Cases as the command line's first draws them (seed 0), without running them: 2000, for the 30
    pairs of preset and controller and the rarer roads. Hypothesis mines literals from the project's
    source for its draws, so an edit anywhere can move them: with 1000 cases, one such edit left no
    road with two on-ramps, where 2000 had 8."""
    out = []
    fuzz.explore(2000, 0, out.append)
    return out


def _value(case, key, default=None):
    return dict(case.overrides).get(key, default)


def _refused(case):
    try:
        fuzz.build(case)
    except fuzz.ConfigError:
        return True
    return False


def test_the_strategies_reach_every_preset_with_every_controller(drawn):
    seen = {(c.preset, _value(c, "av.controller")) for c in drawn if _value(c, "av.penetration") > 0.0}
    assert seen == {(p, k) for p in scenarios.names() for k in fuzz.CONTROLLERS}


def _layout(case):
    """The Layout of a case's drawn road.segments, None where it has none or the parser refuses it."""
    text = _value(case, "road.segments")
    if not text:
        return None
    try:
        return geometry.layout(geometry.parse(text))
    except fuzz.ConfigError:
        return None


def _ends(case, side):
    """Some lane of the case's drawn road ends before the road's end on that side of the road (a
    segment's rightmost or leftmost lane that the next segment no longer has)."""
    text = _value(case, "road.segments")
    try:
        segs = geometry.parse(text) if text else ()
    except fuzz.ConfigError:
        return False
    return any((b.first > a.first) if side == "right" else (b.last < a.last) for a, b in zip(segs, segs[1:]))


@pytest.mark.parametrize("what,condition", [
    ("poisson inflow with lane changes on several lanes",
     lambda c: _value(c, "inflow.headways") == "poisson" and _value(c, "lane_change.enabled") is True
     and _value(c, "road.lanes", 0) > 1),
    ("the desired limit model with the approach rule",
     lambda c: _value(c, "road.limit_model") == "desired" and _value(c, "road.approach") is True),
    ("8 lanes", lambda c: _value(c, "road.lanes") == 8),
    ("inflow above 5000 veh/h/lane", lambda c: _value(c, "inflow.rate", 0.0) > 5000.0),
    ("noise above 2.5", lambda c: _value(c, "idm.noise") > 2.5),
    ("full penetration", lambda c: _value(c, "av.penetration") == 1.0),
    ("the longest runs: dt near 0.1 s, near-full warm-up and horizon",
     lambda c: _value(c, "sim.dt") < 0.2 and _value(c, "sim.warmup") > 20.0 and _value(c, "sim.horizon") > 40.0),
    ("a straight road made of a segment preset", lambda c: _value(c, "road.segments") == ""),
    ("a segment preset's own road", lambda c: c.preset in ("merge", "lane-drop", "i210-network")
     and "road.segments" not in dict(c.overrides)),
    ("a drawn road with an on-ramp", lambda c: _layout(c) is not None and _layout(c).ramps),
    ("a drawn road with two on-ramps", lambda c: _layout(c) is not None and len(_layout(c).ramps) >= 2),
    ("a lane dropped on the right", lambda c: _ends(c, "right")),
    ("a lane dropped on the left", lambda c: _ends(c, "left")),
    ("a lane that ends and comes back", lambda c: _layout(c) is not None
     and any(len(ivs) >= 2 for ivs in _layout(c).intervals)),
    ("a slow last segment", lambda c: (_value(c, "road.segments") or "").endswith(":end")),
    ("six segments on four lanes", lambda c: _layout(c) is not None
     and len(_value(c, "road.segments").split(",")) == 6 and _layout(c).lanes == 4),
    ("a drawn road the parser refuses", lambda c: _value(c, "road.segments") and _layout(c) is None),
    ("a drawn road whose lanes that end take no discretionary change",
     lambda c: _layout(c) is not None and _value(c, "lane_change.into_ending") is False),
])
def test_the_strategies_reach(drawn, what, condition):
    assert any(condition(c) for c in drawn), what


def test_most_drawn_cases_are_valid(drawn):
    refused = sum(_refused(c) for c in drawn)
    assert 0 < refused < 0.35 * len(drawn)


def test_the_command_line_prints_the_counts(capsys):
    assert fuzz.main(["--cases", "20", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "refusals" in out and "failures" in out and "wall_s" in out


# ---- bugs the fuzzer found, fixed, kept as replays --------------------------------------------------

# The safety bound (microsim/kernels/integrate.py::safe_step), when the largest admissible speed
# is the one that ends the step exactly at the leader's bumper, v_s = 2G/dt - v, moves the
# follower by (v + v_s)*dt/2, which rounds past G: here the vehicle inserted at x = 0 at 10 m/s
# behind a slow leader is bounded in its first step and ends 4.4e-16 m inside its leader (step 8).
# docs/model.md section 2 promises g' >= 0, and tests/test_invariants.py asserts gaps >= 0 exactly.
# Fixed: a bounded step's position is clamped to the leader's bumper (which changes nothing else).
ROUNDING_OVERLAP = fuzz.Case("highway-1lane", (
    ("sim.dt", 0.6), ("obs.every", 0.6), ("sim.warmup", 0.0), ("sim.horizon", 5.0), ("idm.noise", 0.0),
    ("inflow.rate", 5000.0), ("inflow.depart_speed", 10.0), ("idm.b", 5.0), ("vehicle.emergency_decel", 5.0),
    ("idm.v0", 16.1), ("idm.T", 0.5)))


def test_the_safety_bound_never_ends_a_step_inside_the_leader():
    coverage = {}
    assert fuzz.run_case(ROUNDING_OVERLAP, every_step=True, coverage=coverage) == fuzz.PASSED
    assert coverage["safety bound"] == 1  # the replay still reaches the bound


# found by the fuzzer: make_state places ring vehicle k at (n - 1 - k) * spacing, and a spacing one
# ulp above vehicle.length left the gap across the seam at -1.4e-14 m (a collision counted at every
# step). The config now asks for config.RING_CLEARANCE of room, so the case is a refusal.
RING_PLACED_OVERLAPPING = fuzz.Case("ring", (
    ("ring.vehicles", 25), ("ring.length", 125.00000000000001), ("sim.warmup", 0.0), ("sim.horizon", 2.0),
    ("idm.noise", 0.0)))


def test_a_ring_too_tight_to_place_without_overlap_is_refused():
    assert fuzz.classify(RING_PLACED_OVERLAPPING, every_step=True) == (fuzz.REFUSED, "")
    roomy = fuzz.Case("ring", (("ring.vehicles", 25), ("ring.length", 125.0 + 2e-6 * 25), ("sim.warmup", 0.0),
                               ("sim.horizon", 2.0), ("idm.noise", 0.0)))
    assert fuzz.classify(roomy, every_step=True) == (fuzz.PASSED, "")


# found probing the segment geometry (tests.fuzz --replay): a lane of the first segment shorter than a
# vehicle. The main inflow would insert at x = 0 into lane 1 of "3:2:0:30,100:1:0:30", whose only
# interval [0, 3) cannot hold a 5 m vehicle; ScenarioConfig now refuses an entry stretch (the main
# inflow's or an on-ramp's) no longer than vehicle.length.
SHORT_ENTRY_LANE = fuzz.Case("i210", (("road.segments", "3:2:0:30,100:1:0:30"), ("road.lanes", 2),
                                      ("sim.warmup", 0.0), ("sim.horizon", 20.0), ("idm.noise", 0.0)))


def test_an_entry_lane_shorter_than_a_vehicle_is_refused():
    outcome, err = fuzz.classify(SHORT_ENTRY_LANE, every_step=True)
    assert outcome == fuzz.REFUSED, err
