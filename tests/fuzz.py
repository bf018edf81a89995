"""Scenario fuzzer: hypothesis strategies over whole scenario configs, and a checker of physical invariants.

A case is a preset plus dotted overrides, built through `microsim.scenarios.get` exactly as
`--set` builds them, so an invalid combination raises ConfigError: a refusal, counted, never a
failure. An open road is the straight one (its lengths drawn), the preset's own segments, or a drawn
`road.segments` text: 1-6 segments, lanes added and dropped on either side, on-ramps, a slow last
segment, now and then a draw the parser refuses. A valid case is run from its initial state in a
few chunks of steps (warm-up and window), and after each chunk the checker asserts, on the raw
arrays:

- positions and speeds of active vehicles are finite, speeds never negative;
- no vehicle overlaps its leader in the same lane (leaders found by sorting positions, not from
  the kernel's lane lists, which are checked separately), across a ring's seam too, not even of
  rounding depth;
- on an open road every vehicle lies inside an interval [S, E) of its lane (roads of segments,
  docs/model.md section 4): S <= x and x + length <= E, so none passes a lane's end; a vehicle
  waits (State.wait) only stopped at its lane's end;
- vehicles are conserved: initial + ENTERED = EXITED + on the road; queues never negative and,
  with deterministic headways, every arrival (main inflow and on-ramps) is on the road or waiting;
- the COLLISIONS accumulator stays 0, counters never decrease;
- every metric is finite, except the ones whose denominator measured nothing (see `check_metrics`).

The two bugs it found, a ring placed overlapped and a bounded step ending an ulp inside its
leader, are fixed (config.RING_CLEARANCE, integrate.safe_step) and kept as tests in test_fuzz.py.

    python -m tests.fuzz --cases 10000 [--seed N] [--every-step]   # exit 1 on any failure
    python -m tests.fuzz --replay PRESET KEY=VALUE ...   # one case, checked after every step

`tests/test_fuzz.py` runs a few hundred cases under pytest, derandomized.
"""
import argparse
import math
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
from hypothesis import strategies as st

from controllers.observations import input_dim
from microsim.errors import ConfigError
from microsim import accumulators as ACC
from microsim import external, policy_file, scenarios
from microsim.config import CONTROLLERS, ENERGY_SETUPS, HEADWAYS, LIMIT_MODELS
from microsim.overrides import parse_set_args
from microsim.kernels.step import SEGMENT_MPG_MAX
from microsim.metrics import scenario_metrics
from microsim.params import pack
from microsim.modes import Controller
from microsim.params import INDEX
from microsim.simulate import Stepper, load_policies
from microsim.state import make_state

# ---- ranges of the strategies: small, so a case costs milliseconds after compile -------------

DT_S = (0.1, 1.0)             # time step [s]
WARMUP_S = (0.0, 30.0)        # humans-only warm-up [s]
HORIZON_S = (5.0, 60.0)       # evaluation window [s]
LANES = (1, 8)                # [-]
NOISE = (0.0, 3.0)            # IDM noise sigma [m/s^2 s^-1/2]
INFLOW_VPH = (0.0, 6000.0)    # demand [veh/h/lane]
DEPART_SPEED = (0.0, 30.0)    # insertion speed [m/s]
END_SPEED = (0.5, 30.0)       # slow-segment limit [m/s]
ENTRY_M = (0.0, 200.0)        # entry zone [m]
SECTION_M = (1.0, 400.0)      # studied section, slow segment included [m]
RING_VEHICLES = (1, 30)       # vehicles per ring lane [-]
RING_SPACING = (1.0, 8.0)     # ring spacing in vehicle lengths; exactly 1 is refused [-]
VEHICLE_M = (2.0, 12.0)       # vehicle length when it is drawn [m]
OBS_EVERY_STEPS = (1, 10)     # history interval in steps [-]
OBS_EVERY_FREE_S = (0.1, 5.0) # a free history interval, drawn rarely: mostly refused [s]
OBS_HISTORY = (0, 6)          # [-]
LC_FREQ = (0.0, 10.0)         # lane reconsiderations [1/s]
FS_U = (0.0, 30.0)            # desired speed of the fs controller [m/s]
# drawn roads of segments (road.segments)
N_SEGMENTS = (1, 6)           # [-]
SEGMENT_M = (30.0, 600.0)     # length of a segment [m]
SEGMENT_LANES = 4             # lanes 0..3: at most 4 [-]
LIMIT_MS = (5.0, 35.0)        # a segment's posted limit [m/s]
RAMP_VPH = (50.0, 2000.0)     # an on-ramp's inflow [veh/h]
RAMP_SPEED = (0.0, 30.0)      # insertion speed from an on-ramp [m/s]
MANDATORY_M = (10.0, 400.0)   # lane_change.mandatory_distance [m]
URGENCY = (0.0, 3.0)          # lane_change.urgency [m/s^2]
STUCK_S = (1.0, 60.0)         # lane_change.stuck_after [s]
# the rest of the model, each left at the preset's value in about half the cases
OPTIONAL = {
    "idm.v0": (1.0, 40.0),                  # [m/s]
    "idm.T": (0.1, 3.0),                    # [s]
    "idm.a": (0.2, 4.0),                    # [m/s^2]
    "idm.b": (0.5, 6.0),                    # [m/s^2]
    "idm.delta": (1.0, 8.0),                # [-]
    "idm.s0": (0.0, 5.0),                   # [m]
    "vehicle.accel_min": (-10.0, -0.5),     # [m/s^2]
    "vehicle.accel_max": (0.5, 6.0),        # [m/s^2]
    "vehicle.emergency_decel": (0.5, 20.0), # [m/s^2]
    "lane_change.politeness": (0.0, 1.0),   # [-]
    "lane_change.threshold": (0.0, 1.0),    # [m/s^2]
    "lane_change.safe_decel": (0.5, 10.0),  # [m/s^2]
    "lane_change.keep_right_bias": (0.0, 1.0),  # [m/s^2]
    "av.fs.c": (0.0, 0.01),                 # [1/(m s)]
}
MAX_CHECKS = 4                # checks inside the run, besides the start and the end [-]

POLICY_HIDDEN = (4, 4)        # hidden widths of the fuzz policy [-]
POLICY_WEIGHT_STD = 0.5       # std of its random weights: outputs of order 1 m/s^2 [-]


class InvariantError(AssertionError):
    """A physical invariant or a metric rule broken by a valid config: a failure."""


def ensure(cond, where, what):
    if not cond:
        raise InvariantError(f"{where}: {what}")


# ---- the case ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    preset: str
    overrides: tuple   # ((dotted key, value), ...), as `--set` takes them
    checks: tuple = ()  # fractions of the run's steps after which the state is checked (the end always is)

    def as_sets(self):
        """The overrides as KEY=VALUE strings; floats in repr, so a replay is exact."""
        return [f"{k}={_text(v)}" for k, v in self.overrides]

    def replay(self):
        return "python -m tests.fuzz --replay " + " ".join([self.preset] + self.as_sets())


def _text(v):
    return ("true" if v else "false") if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)


# ---- the policy file the "policy" controller runs ----------------------------------------------

def policy_path(history, every_s):
    """A tiny random MLP for this observation spec, written once with the project's own writer.

    Its content depends only on (history, every_s), so concurrent fuzzers and replays share it."""
    path = Path(tempfile.gettempdir()) / "microsim-fuzz-policies" / f"mlp_h{history}_e{every_s!r}.npz"
    if not path.exists():
        sizes = [input_dim(history), *POLICY_HIDDEN, 1]
        rng = np.random.default_rng(history)
        n_w = sum(sizes[k] * sizes[k + 1] for k in range(len(sizes) - 1))
        weights = rng.normal(0.0, POLICY_WEIGHT_STD, n_w)
        biases = rng.normal(0.0, POLICY_WEIGHT_STD, sum(sizes[1:]))
        policy_file.save(path, sizes, weights, biases, history, every_s)
    return str(path)


# ---- strategies ---------------------------------------------------------------------------------

def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _rarely(draw):
    """True in about one case in eight (hypothesis favours the bound 0): for draws that are mostly refused."""
    return draw(st.integers(0, 29)) == 0


def _maybe(strategy):
    """A value or None (the preset's default stays)."""
    return st.none() | strategy


@lru_cache(maxsize=1)
def ring_presets():
    return frozenset(n for n in scenarios.names() if scenarios.get(n).is_ring)


@lru_cache(maxsize=1)
def open_presets():
    return tuple(n for n in scenarios.names() if n not in ring_presets())


@lru_cache(maxsize=None)
def preset_road(preset):
    """The preset's RoadConfig: its segments ("" for the straight road) and its speed limit."""
    return scenarios.get(preset).road


STRAIGHT, OWN, DRAWN = "straight", "own", "drawn"  # an open road's geometry


@st.composite
def cases(draw, geometry=None):
    """A whole scenario: preset, geometry, time grid, traffic, controller, lane changes.
    geometry=DRAWN asks for an open road of drawn segments."""
    preset = draw(st.sampled_from(open_presets() if geometry == DRAWN else scenarios.names()))
    ring = preset in ring_presets()
    ov = {}
    dt = draw(_floats(*DT_S))
    ov["sim.dt"] = dt
    ov["sim.warmup"] = draw(_floats(*WARMUP_S))
    ov["sim.horizon"] = draw(_floats(*HORIZON_S))
    ov["sim.seed"] = draw(st.integers(0, 2**32))
    if not ring and geometry is None:
        own = preset_road(preset).segments
        geometry = draw(st.sampled_from((STRAIGHT, OWN, DRAWN) if own else (STRAIGHT, DRAWN)))
    if ring or geometry == STRAIGHT:
        ov["road.lanes"] = draw(st.integers(*LANES))
    ov["idm.noise"] = draw(_floats(*NOISE))
    ov["road.limit_model"] = draw(st.sampled_from(LIMIT_MODELS))
    ov["road.approach"] = draw(st.booleans())
    length = draw(_maybe(_floats(*VEHICLE_M)))
    if length is not None:
        ov["vehicle.length"] = length
    if ring:
        _ring(draw, ov, 5.0 if length is None else length)
    else:
        _highway(draw, ov, preset, geometry)
    _observations(draw, ov, dt)
    _controller(draw, ov)
    for key, (lo, hi) in OPTIONAL.items():
        value = draw(_maybe(_floats(lo, hi)))
        if value is not None:
            ov[key] = value
    ov["energy.setup"] = draw(st.sampled_from(ENERGY_SETUPS))
    n_checks = draw(st.integers(0, MAX_CHECKS))
    checks = tuple(sorted(draw(st.lists(_floats(0.0, 1.0), min_size=n_checks, max_size=n_checks))))
    return Case(preset, tuple(ov.items()), checks)


def _ring(draw, ov, length):
    n = draw(st.integers(*RING_VEHICLES))
    ov["ring.vehicles"] = n
    ov["ring.length"] = n * length * draw(_floats(*RING_SPACING))
    ov["ring.perturbation"] = draw(st.just(0.0) | _floats(-0.9, 0.9))  # refused where it would overlap


def _highway(draw, ov, preset, geometry):
    limit = preset_road(preset).speed_limit
    if geometry == STRAIGHT:
        if preset_road(preset).segments:
            ov["road.segments"] = ""  # the preset's road made straight
        section = draw(_floats(*SECTION_M))
        ov["road.entry_length"] = draw(_floats(*ENTRY_M))
        ov["road.section_length"] = section
        ov["road.slow_length"] = section * draw(_floats(0.0, 0.99))
    else:
        if geometry == DRAWN:
            text, lanes, limit = draw(road_segments())
            ov["road.segments"] = text
            ov["road.lanes"] = lanes + 1 if _seldom(draw) else lanes  # seldom one too many: refused
            ov["road.speed_limit"] = limit
        _lane_ends(draw, ov)
    ov["road.end_speed"] = draw(_floats(END_SPEED[0], min(END_SPEED[1], limit)))
    ov["inflow.rate"] = draw(_floats(*INFLOW_VPH))
    ov["inflow.headways"] = draw(st.sampled_from(HEADWAYS))
    depart = draw(_maybe(_floats(*DEPART_SPEED)))
    if depart is not None:
        ov["inflow.depart_speed"] = depart
    ov["lane_change.enabled"] = draw(st.booleans())
    freq = draw(_maybe(_floats(*LC_FREQ)))
    if freq is not None:
        ov["lane_change.frequency"] = freq


def _lane_ends(draw, ov):
    """The keys of lane ends and on-ramps, each left at its default in about half the cases."""
    for key, (lo, hi) in (("inflow.ramp_speed", RAMP_SPEED), ("lane_change.mandatory_distance", MANDATORY_M),
                          ("lane_change.urgency", URGENCY), ("lane_change.stuck_after", STUCK_S)):
        value = draw(_maybe(_floats(lo, hi)))
        if value is not None:
            ov[key] = value
    into_ending = draw(_maybe(st.booleans()))
    if into_ending is not None:
        ov["lane_change.into_ending"] = into_ending


def _one_in(draw, n):
    """True in about one case in n, or more often: hypothesis favours the bound 0."""
    return draw(st.integers(0, n - 1)) == 0


def _seldom(draw, n=60):
    """True in about one draw in n: a value inside the range, which hypothesis does not favour (for
    the draws of every segment that the parser refuses, which would otherwise refuse most roads)."""
    return draw(st.integers(0, n - 1)) == n // 2 + 1


@st.composite
def road_segments(draw):
    """(road.segments text, its lanes, its first numeric limit): 1-6 segments of 30-600 m on lanes 0..3,
    each keeping, adding or dropping a lane on either side of the one before, with now and then an
    on-ramp feeding a lane added on the right that no other inflow feeds, a change of limit, a slow
    last segment. Rarely a segment jumps anywhere, a ramp lands where none is allowed, a lone slow
    segment: draws the parser may refuse, which count as refusals."""
    n = draw(st.integers(*N_SEGMENTS))
    top = SEGMENT_LANES - 1
    lo = draw(st.integers(0, top))
    hi = draw(st.integers(lo, top))
    limit = first_limit = round(draw(_floats(*LIMIT_MS)), 2)
    fed = set(range(lo, hi + 1))  # a lane takes one inflow: the main one, or one ramp's
    parts = []
    for k in range(n):
        added_right = False
        if k > 0:
            if _seldom(draw):  # anywhere, maybe sharing no lane with the previous segment
                lo = draw(st.integers(0, top))
                hi = draw(st.integers(lo, top))
            else:
                right = draw(st.sampled_from(("keep", "add", "drop")))
                left = draw(st.sampled_from(("keep", "add", "drop")))
                lo2 = max(0, lo - 1 if right == "add" else lo + 1 if right == "drop" else lo)
                hi2 = min(top, hi + 1 if left == "add" else hi - 1 if left == "drop" else hi)
                if lo2 <= hi2 and lo2 <= hi and hi2 >= lo:  # else every lane dropped: keep them
                    added_right = lo2 < lo
                    lo, hi = lo2, hi2
            if _one_in(draw, 4):
                limit = round(draw(_floats(*LIMIT_MS)), 2)
        length = round(draw(_floats(*SEGMENT_M)), 2)
        slow = k == n - 1 and (n > 1 or _rarely(draw)) and _one_in(draw, 4)
        fields = [repr(length), str(hi - lo + 1), str(lo), "end" if slow else repr(limit)]
        if (added_right and lo not in fed and not _one_in(draw, 3)) or _seldom(draw):
            fields.append(repr(round(draw(_floats(*RAMP_VPH)), 1)))
            fed.add(lo)
        parts.append(":".join(fields))
    lanes = max(int(p.split(":")[1]) + int(p.split(":")[2]) for p in parts)
    return ",".join(parts), lanes, first_limit


def _observations(draw, ov, dt):
    ov["obs.history"] = draw(st.integers(*OBS_HISTORY))
    # a whole number of steps, or rarely a free value, which the config mostly refuses
    if _rarely(draw):
        ov["obs.every"] = draw(_floats(*OBS_EVERY_FREE_S))
    else:
        ov["obs.every"] = draw(st.integers(*OBS_EVERY_STEPS)) * dt


def _controller(draw, ov):
    kind = draw(st.sampled_from(CONTROLLERS))
    ov["av.controller"] = kind
    # the bound 1 (every vehicle an AV) drawn on purpose: hypothesis mixes in constants from the
    # modules already imported, so how often a plain float draw hits it depended on test order
    ov["av.penetration"] = 1.0 if _rarely(draw) else draw(_floats(0.0, 1.0))
    if kind == "fs":
        ov["av.u"] = draw(_floats(*FS_U))
    if kind == "policy":
        # the file's spec is the case's own: a mismatch would only be a refusal (load_policies)
        ov["av.policy"] = policy_path(ov["obs.history"], ov["obs.every"])


# ---- running a case -----------------------------------------------------------------------------

REFUSED, PASSED, FAILED = "refused", "passed", "failed"


EXTERNAL_ACTION = 6.0  # the external controller's random actions lie in +-this, beyond every bound [m/s^2]


def advance(P, state, n_steps, pol=None):
    """Step `state` in place by n_steps of the batch kernel, as simulate() does; under the external
    controller, one step at a time with random actions (the step must bound them)."""
    stepper = Stepper(P, state, pol=pol)
    if int(P[0, INDEX["controller"]]) != Controller.EXTERNAL:
        stepper.step(n_steps)
        return
    for _ in range(n_steps):
        view = external.observe(stepper, max_avs=state.x.shape[1])
        r = np.random.default_rng(int(state.step[0]))
        external.act(stepper, view, r.uniform(-EXTERNAL_ACTION, EXTERNAL_ACTION, view.mask.shape))
        stepper.step(1)


def build(case):
    """(cfg, P, KernelPolicies) of a case; ConfigError when the config or its policy is refused."""
    cfg = scenarios.get(case.preset, dict(case.overrides))
    pol, index = load_policies([cfg])
    return cfg, pack(cfg, policy=index[0])[None], pol


def check_points(case, total, every_step=False):
    """Step counts after which the state is checked, increasing, ending at `total`."""
    if every_step:
        return list(range(1, total + 1))
    return sorted({int(f * total) for f in case.checks if 0 < int(f * total) < total} | {total})


def run_case(case, every_step=False, coverage=None):
    """REFUSED or PASSED; raises InvariantError (or whatever the simulator raised) on a failure.
    A passed case adds what it exercised to `coverage` (a dict of counts), if given."""
    try:
        cfg, P, pol = build(case)
    except ConfigError:
        return REFUSED
    state = make_state([cfg])
    _run_checked(case, cfg, P, pol, state, every_step)
    if coverage is not None:
        _count_coverage(coverage, cfg, state)
    return PASSED


def _run_checked(case, cfg, P, pol, state, every_step):
    """Run the case's steps in chunks, checking after each."""
    total = cfg.sim.warmup_steps + cfg.sim.horizon_steps
    start = Start(cfg, state)
    prev = check_state(cfg, state, start, "step 0", None)
    done = 0
    for stop in check_points(case, total, every_step):
        advance(P, state, stop - done, pol)
        done = stop
        prev = check_state(cfg, state, start, f"step {done}", prev)
    check_metrics(cfg, state, f"end (step {done})")


# what a passed case exercised, from its accumulators: the fuzzer prints how many cases saw each
COVERAGE = {
    "AV-steps": ACC.AV_STEPS, "lane changes": ACC.LANE_CHANGES, "exits": ACC.EXITED,
    "safety bound": ACC.SAFETY, "hard stops": ACC.HARD_STOPS, "mpg segments": ACC.SEG_N_RAV4,
}


def _count_coverage(coverage, cfg, state):
    acc = state.acc[0]
    for name, col in COVERAGE.items():
        coverage[name] = coverage.get(name, 0) + int(acc[col] > 0)
    coverage["queues"] = coverage.get("queues", 0) + int(state.waiting[0].sum() > 0)
    segments = bool(cfg.road.segments) and not cfg.is_ring
    coverage["roads of segments"] = coverage.get("roads of segments", 0) + int(segments)
    coverage["on-ramps"] = coverage.get("on-ramps", 0) + int(not cfg.is_ring and bool(cfg.road.layout().ramps))
    coverage["lane-end waits"] = coverage.get("lane-end waits", 0) + int(acc[ACC.LANE_END_WAITS] > 0)
    coverage["policy AV-steps"] = coverage.get("policy AV-steps", 0) + int(
        cfg.av.controller == "policy" and acc[ACC.AV_STEPS] > 0)


# ---- the checker --------------------------------------------------------------------------------

class Start:
    """What the checker needs from the initial state: its vehicles and the inflow clock."""

    def __init__(self, cfg, state):
        self.vehicles = int(state.active[0].sum())  # rings start full, open roads empty
        self.next_arrival = state.next_arrival[0].copy()


class Seen(NamedTuple):
    """The previous check's accumulators and positions."""
    acc: np.ndarray
    x: np.ndarray


def check_state(cfg, state, start, where, prev):
    """Assert the invariants of scenario 0 of `state`; returns what the next check compares with."""
    x, v, a, lane, active = state.x[0], state.v[0], state.a[0], state.lane[0], state.active[0]
    ensure(np.isfinite(x[active]).all() and np.isfinite(v[active]).all(), where, "non-finite position or speed")
    ensure(np.isfinite(a[active]).all(), where, "non-finite acceleration")
    ensure((v[active] >= 0.0).all(), where, f"negative speed {v[active].min() if active.any() else 0}")
    ensure(((lane[active] >= 0) & (lane[active] < cfg.road.lanes)).all(), where, "lane index out of range")
    for l in range(cfg.road.lanes):
        _check_lane(cfg, state, l, where)
    _check_slots(state, where)
    if not cfg.is_ring:
        _check_intervals(cfg, state, where)
    _check_conservation(cfg, state, start, where)
    acc = state.acc[0].copy()
    ensure(np.isfinite(acc).all(), where, "non-finite accumulator")
    ensure(acc[ACC.COLLISIONS] == 0, where, f"COLLISIONS = {acc[ACC.COLLISIONS]:g}")
    if prev is not None:
        # every column is a count or a sum of non-negative terms (distances too: nobody reverses)
        shrunk = [ACC.NAMES[k] for k in range(ACC.NACC) if acc[k] < prev.acc[k]]
        ensure(not shrunk, where, f"accumulators decreased: {shrunk}")
    if cfg.is_ring:
        # a ring's slots never change hands, and an unwrapped position never decreases
        ensure(prev is None or (x[active] >= prev.x[active]).all(), where, "a ring position decreased")
    else:
        ensure((x[active] >= 0.0).all() and (x[active] <= cfg.road.length).all(), where,
               "an active vehicle lies off the road (exits run at the end of every step)")
    check_metrics(cfg, state, where)
    return Seen(acc, x.copy())


def _check_lane(cfg, state, l, where):
    """No overlap with the leader, leaders found from the positions; the kernel's list agrees."""
    x, active, length = state.x[0], state.active[0], cfg.vehicle.length
    idx = np.flatnonzero(active & (state.lane[0] == l))
    front_first = idx[np.argsort(-x[idx], kind="stable")]
    gaps = x[front_first[:-1]] - length - x[front_first[1:]]
    if len(gaps):
        k = int(np.argmin(gaps))
        f, ld = front_first[k + 1], front_first[k]
        ensure(gaps[k] >= 0.0, where, f"lane {l}: slot {f} at x={float(x[f])!r} overlaps its leader {ld} at "
                                       f"x={float(x[ld])!r} (gap {gaps[k]:.3g} m)")
    if cfg.is_ring and len(idx):
        seam = x[front_first[-1]] + cfg.ring.length - length - x[front_first[0]]
        ensure(seam >= 0.0, where, f"lane {l}: overlap across the ring seam (gap {seam:.3g} m)")
    listed = state.order[0, l, :state.count[0, l]]
    ensure(sorted(listed.tolist()) == sorted(idx.tolist()), where,
           f"lane {l}: the lane list is not the lane's vehicles")
    ensure((np.diff(x[listed]) < 0.0).all(), where, f"lane {l}: the lane list is not sorted front first")


@lru_cache(maxsize=64)
def lane_intervals(road):
    """Per lane, the arrays (S, E) of its intervals, S increasing (E = +inf to the road's end)."""
    return tuple((np.array([s for s, _ in ivs]), np.array([e for _, e in ivs])) for ivs in road.layout().intervals)


@lru_cache(maxsize=64)
def lane_rates(road, rate):
    """Each lane's inflow [veh/h]: the main inflow on the first segment's lanes, a ramp's own on its lane."""
    lay = road.layout()
    q = np.zeros(road.lanes)
    q[list(lay.inflow_lanes)] = rate
    for l, _, ramp in lay.ramps:
        q[l] = ramp
    return q


def _check_intervals(cfg, state, where):
    """Every vehicle inside an interval [S, E) of its lane, S <= x and E - length - x >= 0 (x + length
    <= E, as the gap the overlap check and the kernel compute); a wait only stopped at a lane's end."""
    x, v, lane, active, wait = state.x[0], state.v[0], state.lane[0], state.active[0], state.wait[0]
    length = cfg.vehicle.length
    ensure(np.isfinite(wait[active]).all() and (wait[active] >= 0.0).all(), where, "negative or non-finite wait")
    ends = np.full(x.shape, np.inf)
    for l, (S, E) in enumerate(lane_intervals(cfg.road)):
        idx = np.flatnonzero(active & (lane == l))
        if not len(idx):
            continue
        j = np.searchsorted(S, x[idx], side="right") - 1
        inside = (j >= 0) & (x[idx] < E[np.maximum(j, 0)])
        if not inside.all():
            i = idx[~inside][0]
            ensure(False, where, f"lane {l}: slot {i} at x={float(x[i])!r}, where the lane does not exist "
                                 f"(its intervals {[(float(a), float(b)) for a, b in zip(S, E)]})")
        e = E[j]
        gap = e - length - x[idx]
        k = int(np.argmin(gap))
        ensure(gap[k] >= 0.0, where, f"lane {l}: slot {idx[k]} at x={float(x[idx[k]])!r} passes its lane's end "
                                     f"at {float(e[k])!r} (gap {gap[k]:.3g} m)")
        ends[idx] = e
    waits = active & (wait > 0.0)
    at_end = (ends < np.inf) & (v < 0.1) & (ends - (x + length) <= length)
    ensure(at_end[waits].all(), where, "a vehicle waits away from its lane's end")


def _check_slots(state, where):
    free = state.free[0, :state.n_free[0]]
    N = state.x.shape[1]
    ensure(len(set(free.tolist())) == len(free) and not state.active[0][free].any(), where, "free stack corrupt")
    ensure(len(free) + state.active[0].sum() == N, where, "slots lost")


def _check_conservation(cfg, state, start, where):
    acc, waiting, on_road = state.acc[0], state.waiting[0], int(state.active[0].sum())
    ensure((waiting >= 0).all(), where, f"negative queue {waiting.tolist()}")
    entered, exited = acc[ACC.ENTERED], acc[ACC.EXITED]
    ensure(start.vehicles + entered == exited + on_road, where,
           f"initial {start.vehicles} + entered {entered:g} != exited {exited:g} + on the road {on_road}")
    if cfg.is_ring:
        ensure(entered == 0 and exited == 0 and waiting.sum() == 0, where, "a ring gained or lost vehicles")
        return
    # each lane's own inflow: the main one on the first segment's lanes, an on-ramp's on its lane
    rates = lane_rates(cfg.road, cfg.inflow.rate)
    fed = rates > 0.0
    ensure((waiting[~fed] == 0).all(), where, f"a queue on a lane without inflow {waiting.tolist()}")
    if not fed.any():
        ensure(entered == 0 and waiting.sum() == 0, where, "vehicles arrived with no inflow")
        return
    # every arrival up to the step's end time has been taken in (the kernel's own clock expression)
    t = int(state.step[0]) * cfg.sim.dt
    ensure((state.next_arrival[0] > t).all(), where, f"an arrival is overdue at t={t:g} s")
    if cfg.inflow.headways == "deterministic":
        # each lane's clock advanced by one of its headways per arrival; a tiny rate has an infinite
        # headway and a clock that never moved, a lane without inflow one that stays at +inf
        na, na0 = state.next_arrival[0], start.next_arrival
        moved = na != na0
        ensure(not (moved & ~fed).any(), where, "the clock of a lane without inflow moved")
        arrivals = np.rint((na[moved] - na0[moved]) / (3600.0 / rates[moved])).sum()
        ensure(arrivals == entered + waiting.sum(), where,
               f"{arrivals:g} arrivals != entered {entered:g} + waiting {int(waiting.sum())}")


# Which metrics may be NaN (they are never None): exactly those whose denominator measured nothing.
# n = VEH_STEPS, the vehicle-steps inside the control range in the evaluation window.
# - mean_speed, speed_std, accel_abs_mean, accel_abs_mean_realized, av_share: NaN iff n == 0.
# - accel_abs_mean_paper: NaN iff no step evaluated a vehicle (EVAL_STEPS == 0), i.e. iff n == 0.
# - mpg, mpg_by_setup[s], mpg_paper_code: NaN iff that set-up burnt 0 g there. That includes n == 0,
#   but also n > 0 with every vehicle-step in a fuel cut: the rav4 fit floors at 0 g/s above
#   5.98 m/s and the midsize sedan's (paper-code humans) everywhere, and both go negative braking
#   at speed, so a short window of hard braking can burn nothing.
# - mpg_segments*: NaN iff no 50 m segment value was recorded under that set-up; else in (0, 100).
# - approach_speed (open roads only): NaN iff no vehicle-step in the approach zone.
# - outflow_vph_per_lane: open roads only, always finite.
# Everything else is a finite count or sum, never negative.
NAN_IFF_NOTHING = ("mean_speed", "speed_std", "accel_abs_mean", "accel_abs_mean_realized", "av_share")
COUNTS = ("vehicle_steps_control_range", "vehicles_final", "vehicles_waiting", "collisions", "safety_interventions",
          "safety_hard_stops", "lane_changes", "lane_change_conflicts", "vehicle_updates", "vehicles_entered",
          "vehicles_exited", "mpg_segments_recorded", "vehicles_stuck", "lane_end_waits")
FUEL = {"rav4": ACC.FUEL_RAV4, "paper-code": ACC.FUEL_PAPER}
SEGMENTS = {"rav4": ACC.SEG_N_RAV4, "paper-code": ACC.SEG_N_PAPER}


def _nan_iff(m, key, empty, where):
    val = m[key]
    ensure(val is not None and isinstance(val, float), where, f"metric {key}={val!r} is not a float")
    if empty:
        ensure(math.isnan(val), where, f"metric {key}={val!r} with nothing measured (expected NaN)")
    else:
        ensure(math.isfinite(val) and val >= 0.0, where, f"metric {key}={val!r} (expected finite and >= 0)")


def check_metrics(cfg, state, where):
    """The metrics of the accumulator row as it stands, against the NaN rules above."""
    acc = state.acc[0]
    stuck = ((state.wait[0] >= cfg.lane_change.stuck_after) & state.active[0]).sum()
    m = scenario_metrics(acc, cfg, state.active[0].sum(), state.waiting[0].sum(), vehicles_stuck=stuck)
    n = acc[ACC.VEH_STEPS]
    ensure((acc[ACC.EVAL_STEPS] > 0) == (n > 0), where, "EVAL_STEPS > 0 must mean vehicle-steps were evaluated")
    for key in NAN_IFF_NOTHING:
        _nan_iff(m, key, n == 0, where)
    _nan_iff(m, "accel_abs_mean_paper", acc[ACC.EVAL_STEPS] == 0, where)
    for setup, col in FUEL.items():
        ensure(acc[col] >= 0.0, where, f"negative fuel under {setup}")
        _nan_iff(m["mpg_by_setup"], setup, acc[col] == 0.0, where)
        _nan_iff(m["mpg_segments_by_setup"], setup, acc[SEGMENTS[setup]] == 0, where)
        seg = m["mpg_segments_by_setup"][setup]
        ensure(math.isnan(seg) or 0.0 < seg < SEGMENT_MPG_MAX, where, f"mpg_segments {setup}={seg!r}")
    _nan_iff(m, "mpg", acc[FUEL[cfg.energy.setup]] == 0.0, where)
    ensure(n > 0 or (acc[ACC.FUEL_RAV4] == 0 and acc[ACC.FUEL_PAPER] == 0), where, "fuel with nothing measured")
    ensure(math.isfinite(m["distance_m"]) and m["distance_m"] >= 0.0, where, f"distance_m={m['distance_m']!r}")
    ensure(n > 0 or m["distance_m"] == 0.0, where, "distance with nothing measured")
    for key in COUNTS:
        ensure(isinstance(m[key], int) and m[key] >= 0, where, f"count {key}={m[key]!r}")
    ensure(m["collisions"] == 0, where, "collisions metric != 0")
    if cfg.is_ring or all(e == math.inf for ivs in cfg.road.layout().intervals for _, e in ivs):
        # no lane ends anywhere: nobody waits at one
        ensure(m["lane_end_waits"] == 0 and m["vehicles_stuck"] == 0 and not state.wait[0].any(), where,
               "a wait at a lane's end on a road without one")
    if cfg.is_ring:
        ensure("outflow_vph_per_lane" not in m and "approach_speed" not in m, where, "open-road metric on a ring")
    else:
        ensure(math.isfinite(m["outflow_vph_per_lane"]) and m["outflow_vph_per_lane"] >= 0.0, where,
               f"outflow_vph_per_lane={m['outflow_vph_per_lane']!r}")
        _nan_iff(m, "approach_speed", acc[ACC.N_APPROACH] == 0, where)


# ---- command line -------------------------------------------------------------------------------

def _import_the_project():
    """Import every module of the project's packages. Hypothesis mixes the literal constants of
    the non-test modules already imported into its draws, so without this the cases of a seed
    depended on which tests had run before (a lazily imported module added its constants)."""
    import importlib
    import pkgutil
    root = Path(__file__).resolve().parent.parent
    for pkg in ("controllers", "microsim", "imitation", "benchmarks"):
        for m in pkgutil.walk_packages([str(root / pkg)], prefix=f"{pkg}."):
            if not m.name.endswith(".__main__"):  # that one runs its command line
                importlib.import_module(m.name)


def explore(n_cases, seed, on_case):
    """Run n_cases drawn cases through on_case(case), generation only: a failure is counted by
    on_case, not raised, so the run goes on and the counts cover every case. The draws of a seed
    are the same whatever ran before in the process."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hyp_seed

    _import_the_project()

    @hyp_seed(seed)
    @settings(max_examples=n_cases, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(cases())
    def one(case):
        on_case(case)

    one()


def classify(case, every_step=False, coverage=None):
    """(outcome, error text): REFUSED, PASSED, or FAILED with the exception's message."""
    try:
        return run_case(case, every_step, coverage), ""
    except Exception as e:  # noqa: BLE001 -- anything but a ConfigError refusal is a failure
        return FAILED, "".join(traceback.format_exception_only(type(e), e)).strip()


def fuzz(n_cases, seed, every_step=False):
    import numba
    from tqdm import tqdm
    from microsim.simulate import set_threads
    threads = numba.get_num_threads()
    set_threads(1)  # one scenario per batch: a second thread would only idle
    counts = {REFUSED: 0, PASSED: 0, FAILED: 0}
    coverage = {}
    failures = []
    bar = tqdm(total=n_cases, unit="case", dynamic_ncols=True)

    def on_case(case):
        outcome, err = classify(case, every_step, coverage)
        counts[outcome] += 1
        if outcome == FAILED:
            failures.append((case, err))
        bar.update(1)
        bar.set_postfix(refused=counts[REFUSED], failed=counts[FAILED], refresh=False)

    t0 = time.perf_counter()
    try:
        explore(n_cases, seed, on_case)
    finally:
        wall = time.perf_counter() - t0
        bar.close()
        numba.set_num_threads(threads)
    return counts, coverage, failures, wall


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1000, help="cases to draw [-]")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed [-]")
    ap.add_argument("--every-step", action="store_true", help="check after every step (slower)")
    ap.add_argument("--failures", metavar="FILE", help="write every failure's message and replay line here")
    ap.add_argument("--replay", nargs="+", metavar=("PRESET", "KEY=VALUE"),
                    help="run one case, checked after every step, instead of fuzzing")
    args = ap.parse_args(argv)
    if args.replay:
        return replay(args.replay[0], args.replay[1:])
    from microsim.output.table import render
    counts, coverage, failures, wall = fuzz(args.cases, args.seed, args.every_step)
    total = sum(counts.values())
    print(render(["cases", "passed", "refusals", "failures", "wall_s"],
                 [[total, counts[PASSED], counts[REFUSED], counts[FAILED], wall]],
                 title=f"scenario fuzzer, seed {args.seed}"))
    print("\n" + render(["passed cases with", "cases"], sorted(coverage.items())))
    if failures:
        case, err = failures[0]
        print(f"\nfirst failure: {err}\nreplay (checked after every step):\n  {case.replay()}")
        if args.failures:
            Path(args.failures).write_text("".join(f"# {e}\n{c.replay()}\n" for c, e in failures))
            print(f"all {len(failures)} failures, with their replays: {args.failures}")
        return 1
    return 0


def replay(preset, sets):
    """One case from its printed overrides, checked after every step; the policy file is re-made."""
    ov = parse_set_args(sets)
    if ov.get("av.controller") == "policy":
        try:
            cfg = scenarios.get(preset, {k: v for k, v in ov.items() if k != "av.policy"} | {"av.controller": "idm"})
            ov["av.policy"] = policy_path(cfg.obs.history, cfg.obs.every)  # the same file, made again if gone
        except ConfigError:
            pass  # refused below, as the run itself would be
    outcome, err = classify(Case(preset, tuple(ov.items())), True, {})
    print(outcome + (f": {err}" if err else ""))
    return 1 if outcome == FAILED else 0


if __name__ == "__main__":
    sys.exit(main())
