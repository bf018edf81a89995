"""Metrics from the online accumulators (docs/architecture.md contract), per scenario and averaged over grids.

Units: mean_speed, speed_std, approach_speed [m/s]; accel_abs_mean* [m/s^2]; mpg* [mile/gal];
outflow_vph_per_lane [veh/h/lane]; wall_s [s]; counts [-]. Speed and acceleration statistics
are over all vehicle-steps in the evaluation window inside the control range.
"""
import math

import numpy as np

from microsim import accumulators as ACC
from microsim.energy import mpg

FUEL_COLUMNS = {"rav4": ACC.FUEL_RAV4, "paper-code": ACC.FUEL_PAPER}
SEGMENT_COLUMNS = {"rav4": ACC.SEG_MPG_RAV4, "paper-code": ACC.SEG_MPG_PAPER}  # each followed by its count
LEAN_MISSING = ("speed_std", "accel_abs_mean_realized", "accel_abs_mean_paper", "mpg_segments", "mpg_segments_paper_code",
                "approach_speed")  # NaN under sim.metrics = lean
GRID_KEYS = ("mpg", "mpg_paper_code", "mpg_segments", "mpg_segments_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
             "accel_abs_mean_realized", "mean_speed", "speed_std", "approach_speed", "outflow_vph_per_lane")


def scenario_metrics(acc, cfg, vehicles_final, vehicles_waiting, steps=0, updates_before=0.0, vehicles_stuck=0):
    """The metrics of one scenario from its accumulator row: the one place that builds the dict of
    the metrics contract (docs/architecture.md). `steps` is the evaluation window's length and
    `updates_before` the VEH_UPDATES accumulator at its start, so `vehicle_updates` counts the
    window's vehicle-updates only; `vehicles_stuck` those stopped at a lane's end for lane_change.stuck_after."""
    n = acc[ACC.VEH_STEPS]
    mean_v = acc[ACC.SUM_V] / n if n > 0 else float("nan")
    var_v = max(acc[ACC.SUM_V2] / n - mean_v * mean_v, 0.0) if n > 0 else float("nan")
    m = {
        "mean_speed": mean_v,
        "speed_std": math.sqrt(var_v),
        "accel_abs_mean": acc[ACC.SUM_ABS_A] / n if n > 0 else float("nan"),
        "accel_abs_mean_realized": acc[ACC.SUM_ABS_A_REAL] / n if n > 0 else float("nan"),
        "mpg": mpg(acc[ACC.DIST], acc[FUEL_COLUMNS[cfg.energy.setup]], cfg.energy.setup),
        "mpg_by_setup": {s: mpg(acc[ACC.DIST], acc[c], s) for s, c in FUEL_COLUMNS.items()},
        "energy_setup": cfg.energy.setup,
        "distance_m": acc[ACC.DIST],
        "vehicle_steps_control_range": int(n),
        "av_share": acc[ACC.AV_STEPS] / n if n > 0 else float("nan"),
        "vehicles_final": int(vehicles_final),
        "vehicles_waiting": int(vehicles_waiting),
        "vehicles_stuck": int(vehicles_stuck),
        "lane_end_waits": int(acc[ACC.LANE_END_WAITS]),
        "collisions": int(acc[ACC.COLLISIONS]),
        "safety_interventions": int(acc[ACC.SAFETY]),
        "safety_hard_stops": int(acc[ACC.HARD_STOPS]),
        "lane_changes": int(acc[ACC.LANE_CHANGES]),
        "lane_change_conflicts": int(acc[ACC.LC_CONFLICTS]),
        "vehicle_updates": int(acc[ACC.VEH_UPDATES] - updates_before),
        "vehicles_entered": int(acc[ACC.ENTERED]),
        "vehicles_exited": int(acc[ACC.EXITED]),
    }
    m["mpg_paper_code"] = m["mpg_by_setup"]["paper-code"]
    # the paper's definitions (docs/model.md section 7): |accel| as a mean of per-step means of the
    # raw command, and mpg as the mean of per-vehicle 50 m segment values
    eval_steps = acc[ACC.EVAL_STEPS]
    m["accel_abs_mean_paper"] = acc[ACC.SUM_STEP_A_PAPER] / eval_steps if eval_steps > 0 else float("nan")
    m["mpg_segments_by_setup"] = {s: (acc[c] / acc[c + 1] if acc[c + 1] > 0 else float("nan"))
                                  for s, c in SEGMENT_COLUMNS.items()}
    m["mpg_segments"] = m["mpg_segments_by_setup"][cfg.energy.setup]
    m["mpg_segments_paper_code"] = m["mpg_segments_by_setup"]["paper-code"]
    m["mpg_segments_recorded"] = int(acc[SEGMENT_COLUMNS[cfg.energy.setup] + 1])
    if not cfg.is_ring:
        m["outflow_vph_per_lane"] = acc[ACC.EXITS] / cfg.sim.horizon * 3600.0 / cfg.road.inflow_lanes
        n_appr = acc[ACC.N_APPROACH]
        m["approach_speed"] = acc[ACC.SUM_V_APPROACH] / n_appr if n_appr > 0 else float("nan")
    if cfg.sim.metrics == "lean":  # not summed (microsim/config.py METRICS)
        for k in LEAN_MISSING:
            if k in m:
                m[k] = float("nan")
    m["metrics"] = cfg.sim.metrics
    m["steps"] = int(steps)
    return m


def grid_average(cells):
    """Mean and standard deviation over cells of each GRID_KEYS metric present."""
    out = {}
    for k in GRID_KEYS:
        vals = [c[k] for c in cells if k in c]
        if vals:
            out[k] = float(np.mean(vals))
            out[k + "_std"] = float(np.std(vals))
    return out
