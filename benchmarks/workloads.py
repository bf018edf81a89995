"""The workloads the benchmarks time: Sugiyama-density rings, open highways started full, and their start states."""
import functools

import numpy as np

from microsim import scenarios
from microsim.overrides import apply_overrides
from microsim.simulate import reseed, warm_states
from microsim.snapshot import concat
from microsim.state import make_state

RING_SPACING = 260.0 / 22.0   # ring length per vehicle of the Sugiyama ring [m]
RING_WARMUP_S = 300.0         # rings are timed after this long, with their waves formed [s]


def ring_config(vehicles, lanes=1, steps=1, seed=0, noise=None):
    """The ring preset at the Sugiyama density (260 m per 22 vehicles) with `vehicles` per lane.

    No warm-up: every timed step is an evaluation-window step, accumulators and fuel included."""
    cfg = scenarios.get("ring")
    ov = {"ring.vehicles": int(vehicles), "ring.length": vehicles * RING_SPACING, "road.lanes": int(lanes),
          "sim.warmup": 0.0, "sim.horizon": steps * cfg.sim.dt, "sim.record_every": 0.0, "sim.seed": int(seed)}
    if noise is not None:
        ov["idm.noise"] = float(noise)
    return scenarios.get("ring", ov)


@functools.lru_cache(maxsize=8)
def ring_start(vehicles, lanes=1, warmup_s=RING_WARMUP_S):
    """make_state for `timing.measure`: the ring of `vehicles` per lane after warmup_s, once its
    stop-and-go waves have formed, copied for each config of the batch with the config's own
    random stream. The ring is warmed up once (1 thread, untimed) and reused.

    Timing from rest would flatter the step: a ring accelerating from rest has no stopped
    vehicles, whose creep-or-stay on the sign of their noise no branch predictor can guess."""
    cfg = apply_overrides(ring_config(vehicles, lanes), {"sim.warmup": float(warmup_s)})
    warm, _, _ = warm_states([cfg], use_cache=False, threads=1)

    def make(configs):
        st = concat([warm] * len(configs))
        reseed(st, [c.sim.seed + 1 for c in configs])  # not the warm-up's own stream
        return st
    return make


def highway_config(vehicles, lanes=5, steps=1, seed=0, preset="i210", lane_change=None):
    """An open road of the preset's kind, long enough to hold `vehicles` at the inflow's free-flow spacing.

    The entry zone and the slow segment keep the preset's lengths; the section grows."""
    base = scenarios.get(preset, {"road.lanes": int(lanes)})
    spacing = highway_spacing(base)
    length = max(vehicles / lanes * spacing, base.road.entry_length + base.road.slow_length + 10.0)
    ov = {"road.lanes": int(lanes), "road.section_length": length - base.road.entry_length,
          "sim.warmup": 0.0, "sim.horizon": steps * base.sim.dt, "sim.record_every": 0.0, "sim.seed": int(seed)}
    if lane_change is not None:
        ov["lane_change.enabled"] = bool(lane_change)
    return scenarios.get(preset, ov)


def highway_spacing(cfg):
    """Free-flow spacing of the inflow: depart speed times the headway [m]."""
    return cfg.inflow.depart_speed * 3600.0 / cfg.inflow.rate


def filled_highway_state(configs):
    """Open-road state already filled at the inflow's spacing and depart speed (slower in the slow segment).

    The simulator starts open roads empty and fills them by inflow, which takes a road-length's
    travel time; this starts them full so that large roads can be timed at once."""
    st = make_state(configs)
    for b, c in enumerate(configs):
        L, spacing = c.road.lanes, highway_spacing(c)
        per_lane = int((c.road.length - c.vehicle.length) // spacing)
        n_tot = per_lane * L
        top = int(st.n_free[b])
        slots = st.free[b, top - n_tot:top][::-1].copy()  # popped in stack order
        st.n_free[b] = top - n_tot
        for l in range(L):
            # lanes staggered by a fraction of the spacing, as the inflow is
            x = c.road.length - c.vehicle.length - (np.arange(per_lane) + (l + 0.5) / L) * spacing
            s = slots[l * per_lane:(l + 1) * per_lane]
            st.x[b, s] = x
            st.v[b, s] = np.where(x >= c.road.slow_start, min(c.road.end_speed, c.inflow.depart_speed),
                                  c.inflow.depart_speed)
            st.lane[b, s] = l
            st.active[b, s] = True
            st.order[b, l, :per_lane] = s
            st.count[b, l] = per_lane
    return st


def state_bytes(state, work=None):
    """(bytes of State arrays, bytes of Work arrays) of a batch."""
    sb = sum(a.nbytes for a in state)
    wb = sum(a.nbytes for a in work) if work is not None else 0
    return sb, wb
