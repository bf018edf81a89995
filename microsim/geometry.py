"""An open road as a sequence of segments: lanes that are added and dropped, on-ramps (docs/model.md
section 4, "Road geometry").

`road.segments` is written `LENGTH:LANES:FIRST:LIMIT[:RAMP]`, segments separated by commas, entry
first. `parse` validates it into `Segment`s; `layout` turns them into what the kernels read: each
lane's intervals [S, E) (E = +inf where the interval runs to the road's end), the posted limits as
breakpoints, and each lane's inflow (the first segment's lanes take `inflow.rate`, an on-ramp's
added lane its own rate). `pack` writes that layout into the columns of the parameter row after
`microsim.params`' scalars (`GEO_*` below), where the kernels find it.
"""
import functools
import math
from typing import NamedTuple

import numpy as np

from microsim.errors import ConfigError

KEY = "road.segments"
MAX_LANES = 16      # [-] lanes of a road (road.lanes' bound)
MAX_INTERVALS = 4   # [-] intervals of one lane along the road
MAX_LIMITS = 3      # [-] changes of the numeric posted limit along the road (besides the slow segment)
END = "end"         # the LIMIT of the slow segment: road.end_speed

# the layout in the parameter row, after the scalars: per lane, GEO_LANE_COLS columns
GEO_N, GEO_RATE, GEO_START = 0, 1, 2   # its number of intervals; its inflow [veh/h]; where it enters [m]
GEO_IV = 3                             # then (S, E) of each interval [m]
GEO_LANE_COLS = GEO_IV + 2 * MAX_INTERVALS
GEO_COLS = MAX_LANES * GEO_LANE_COLS


class Segment(NamedTuple):
    length: float   # [m]
    lanes: int      # [-]
    first: int      # the road's index of its rightmost lane, 0 = the road's rightmost [-]
    limit: float    # posted limit [m/s]; nan for the slow segment (road.end_speed)
    ramp: float     # on-ramp inflow into the lane it adds on its right [veh/h]

    @property
    def last(self):
        return self.first + self.lanes - 1


class Layout(NamedTuple):
    length: float                 # the road's length [m]
    lanes: int                    # the road's lanes, max(first + lanes) [-]
    entry_end: float              # end of the first segment: where the control range starts [m]
    slow_start: float             # start of the slow segment, the road's length without one [m]
    intervals: tuple              # per lane, ((S, E), ...) with E = inf where it runs to the end [m]
    limits: tuple                 # ((x, limit), ...): from x on, the numeric limit [m, m/s]
    inflow_lanes: tuple           # the first segment's lanes
    ramps: tuple                  # ((lane, start [m], rate [veh/h]), ...)


def _fail(value, why):
    raise ConfigError(f"{KEY}={value!r} {why}; allowed: LENGTH:LANES:FIRST:LIMIT[:RAMP] per segment, "
                      "separated by commas (docs/model.md section 4)", KEY)


def _number(text, value, what):
    try:
        x = float(text)
    except ValueError:
        _fail(value, f"has {what} {text!r}, not a number")
    if not math.isfinite(x):
        _fail(value, f"has {what} {text!r}, not a finite number")
    return x


def _whole(text, value, what):
    x = _number(text, value, what)
    if x != int(x):
        _fail(value, f"has {what} {text!r}, not a whole number")
    return int(x)


def parse(value):
    """The Segments of a road.segments text; ConfigError naming the key, the value and the rule broken."""
    segs = []
    for k, part in enumerate(value.split(",")):
        fields = [f.strip() for f in part.split(":")]
        if len(fields) not in (4, 5):
            _fail(value, f"has segment {k} {part.strip()!r} with {len(fields)} fields, not 4 or 5")
        length = _number(fields[0], value, f"segment {k}'s LENGTH")
        lanes = _whole(fields[1], value, f"segment {k}'s LANES")
        first = _whole(fields[2], value, f"segment {k}'s FIRST")
        limit = math.nan if fields[3] == END else _number(fields[3], value, f"segment {k}'s LIMIT")
        ramp = _number(fields[4], value, f"segment {k}'s RAMP") if len(fields) == 5 else 0.0
        if not 0.0 < length <= 1e6:
            _fail(value, f"has segment {k} of LENGTH {length:g} m; a segment is (0, 1e6] m long")
        if lanes < 1 or first < 0 or first + lanes > MAX_LANES:
            _fail(value, f"has segment {k} with LANES {lanes} from FIRST {first}; lanes 0..{MAX_LANES - 1} exist, "
                         "at least one a segment")
        if limit == limit and not 0.0 < limit <= 100.0:
            _fail(value, f"has segment {k} with LIMIT {limit:g} m/s; allowed (0, 100] or {END!r}")
        if not 0.0 <= ramp <= 10000.0:
            _fail(value, f"has segment {k} with RAMP {ramp:g} veh/h; allowed [0, 10000]")
        segs.append(Segment(length, lanes, first, limit, ramp))
    for k, (a, s) in enumerate(zip(segs, segs[1:]), start=1):
        if s.first > a.last or s.last < a.first:
            _fail(value, f"has segment {k} (lanes {s.first}..{s.last}) sharing no lane with segment {k - 1} "
                         f"(lanes {a.first}..{a.last}); consecutive segments share at least one")
        if s.ramp > 0.0 and s.first >= a.first:
            _fail(value, f"has a RAMP on segment {k}, which adds no lane on its right (FIRST {s.first}, "
                         f"previous {a.first})")
        if s.first < a.first - 1 and s.ramp > 0.0:
            _fail(value, f"has a RAMP on segment {k}, which adds {a.first - s.first} lanes on its right; a ramp "
                         "feeds one added lane")
    if segs[0].ramp > 0.0:
        _fail(value, "has a RAMP on segment 0; the first segment takes inflow.rate")
    # a lane has one queue of arrivals (State.waiting, next_arrival): one inflow a lane
    fed = {l: "the main inflow (segment 0)" for l in range(segs[0].first, segs[0].last + 1)}
    for k, s in enumerate(segs):
        if s.ramp > 0.0:
            if s.first in fed:
                _fail(value, f"has a RAMP on segment {k} into lane {s.first}, which {fed[s.first]} already feeds; "
                             "a lane takes one inflow")
            fed[s.first] = f"the RAMP of segment {k}"
    slow = [k for k, s in enumerate(segs) if s.limit != s.limit]
    if slow and slow != [len(segs) - 1]:
        _fail(value, f"has LIMIT {END!r} on segment {slow[0]}; only the last segment can be the slow one")
    numeric = [s.limit for s in segs if s.limit == s.limit]
    changes = sum(b != a for a, b in zip(numeric, numeric[1:]))
    if changes > MAX_LIMITS:
        _fail(value, f"changes its numeric LIMIT {changes} times; at most {MAX_LIMITS}")
    if not numeric:
        _fail(value, "has only the slow segment; the segments before it set the limit")
    return tuple(segs)


@functools.lru_cache(maxsize=64)
def of_text(value):
    """The Layout of a road.segments text, parsed once per text (a config reads it for every property)."""
    return layout(parse(value))


def layout(segs):
    """The kernels' view of a road of Segments (positions are the running sums of the lengths)."""
    starts = [0.0]
    for s in segs:
        starts.append(starts[-1] + s.length)
    length = starts[-1]
    n_lanes = max(s.first + s.lanes for s in segs)
    intervals = []
    for l in range(n_lanes):
        ivs, open_at = [], None
        for k, s in enumerate(segs):
            here = s.first <= l <= s.last
            if here and open_at is None:
                open_at = starts[k]
            if not here and open_at is not None:
                ivs.append((open_at, starts[k]))
                open_at = None
        if open_at is not None:
            ivs.append((open_at, math.inf))
        intervals.append(tuple(ivs))
    limits, last = [], None
    for k, s in enumerate(segs):
        if s.limit == s.limit and s.limit != last:
            limits.append((starts[k], s.limit))
            last = s.limit
    ramps = tuple((s.first, starts[k], s.ramp) for k, s in enumerate(segs) if s.ramp > 0.0)
    slow_start = starts[-2] if segs[-1].limit != segs[-1].limit else length
    return Layout(length, n_lanes, starts[1], slow_start, tuple(intervals), tuple(limits),
                  tuple(range(segs[0].first, segs[0].last + 1)), ramps)


def check_intervals(value, lay):
    """Refuse a road one of whose lanes comes and goes more than MAX_INTERVALS times."""
    for l, ivs in enumerate(lay.intervals):
        if len(ivs) > MAX_INTERVALS:
            _fail(value, f"gives lane {l} {len(ivs)} separate stretches; at most {MAX_INTERVALS}")


def pack(lay, rate):
    """The GEO_COLS columns of a parameter row: per lane its intervals, inflow and entry point.
    `rate` is the main inflow per lane [veh/h/lane]."""
    row = np.zeros(GEO_COLS)
    for l, ivs in enumerate(lay.intervals):
        c = l * GEO_LANE_COLS
        row[c + GEO_N] = len(ivs)
        for j, (s, e) in enumerate(ivs):
            row[c + GEO_IV + 2 * j], row[c + GEO_IV + 2 * j + 1] = s, e
        row[c + GEO_START] = math.inf
    for l in lay.inflow_lanes:
        row[l * GEO_LANE_COLS + GEO_RATE] = rate
        row[l * GEO_LANE_COLS + GEO_START] = 0.0
    for l, start, ramp in lay.ramps:
        row[l * GEO_LANE_COLS + GEO_RATE] = ramp
        row[l * GEO_LANE_COLS + GEO_START] = start
    return row


def uniform(lanes, rate, ring=False):
    """The GEO columns of a road with every lane from end to end (a ring, or the straight road)."""
    row = np.zeros(GEO_COLS)
    for l in range(lanes):
        c = l * GEO_LANE_COLS
        row[c + GEO_N] = 1
        row[c + GEO_IV], row[c + GEO_IV + 1] = (-math.inf if ring else 0.0), math.inf
        row[c + GEO_RATE] = 0.0 if ring else rate
        row[c + GEO_START] = math.inf if ring else 0.0
    return row
