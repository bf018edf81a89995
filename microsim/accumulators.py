"""Columns of State.acc: online sums, over the evaluation window unless noted.

Metric sums (VEH_STEPS .. SUM_ABS_A_REAL, and EVAL_STEPS .. SEG_N_PAPER) cover vehicles inside
the control range only.
"""
_NAMES = (
    "VEH_STEPS",       # vehicle-steps in the control range [-]
    "SUM_V",           # sum of speeds [m/s]
    "SUM_V2",          # sum of squared speeds [m^2/s^2]
    "DIST",            # distance travelled [m]
    "FUEL_RAV4",       # fuel, set-up "rav4" [g]
    "FUEL_PAPER",      # fuel, set-up "paper-code" [g]
    "SUM_ABS_A",       # sum of |commanded noise-free acceleration after safety| [m/s^2]
    "SUM_ABS_A_REAL",  # sum of |realized acceleration (v' - v)/dt, noise included| [m/s^2]
    "AV_STEPS",        # AV-steps in the control range [-]
    "EXITS",           # vehicles leaving the downstream end [-]
    "LANE_CHANGES",    # accepted lane changes [-]
    "SAFETY",          # safety-bound interventions, whole run [-]
    "HARD_STOPS",      # bounded steps that needed more than the emergency deceleration, whole run [-]
    "COLLISIONS",      # vehicles found overlapping their leader, whole run (must stay 0) [-]
    "VEH_UPDATES",     # vehicles integrated, whole run [-]
    "ENTERED",         # vehicles inserted, whole run [-]
    "EXITED",          # vehicles that left, whole run [-]
    "LC_CONFLICTS",    # lane-change proposals refused because another vehicle claimed the gap [-]
    "EVAL_STEPS",      # steps with at least one vehicle in the control range [-]
    "SUM_STEP_A_PAPER",  # sum over steps of the step's mean |raw command| (the paper's |accel|) [m/s^2]
    "SUM_V_APPROACH",  # sum of speeds in the APPROACH_ZONE metres before the slow segment [m/s]
    "N_APPROACH",      # vehicle-steps there [-]
    "SEG_MPG_RAV4",    # sum of the recorded 50 m segment mpg values below 100, set-up "rav4" [mile/gal]
    "SEG_N_RAV4",      # number of those values [-]
    "SEG_MPG_PAPER",   # the same, set-up "paper-code" [mile/gal]
    "SEG_N_PAPER",     # [-]
)
for _i, _n in enumerate(_NAMES):
    globals()[_n] = _i
NACC = len(_NAMES)
NAMES = _NAMES
