"""Columns of State.acc: online sums, over the evaluation window unless noted.

Metric sums (VEH_STEPS .. SUM_ABS_A_REAL, and EVAL_STEPS .. SEG_N_PAPER) cover vehicles inside
the control range only.
"""
VEH_STEPS = 0           # vehicle-steps in the control range [-]
SUM_V = 1               # sum of speeds [m/s]
SUM_V2 = 2              # sum of squared speeds [m^2/s^2]
DIST = 3                # distance travelled [m]
FUEL_RAV4 = 4           # fuel, set-up "rav4" [g]
FUEL_PAPER = 5          # fuel, set-up "paper-code" [g]
SUM_ABS_A = 6           # sum of |commanded noise-free acceleration after safety| [m/s^2]
SUM_ABS_A_REAL = 7      # sum of |realized acceleration (v' - v)/dt, noise included| [m/s^2]
AV_STEPS = 8            # AV-steps in the control range [-]
EXITS = 9               # vehicles leaving the downstream end [-]
LANE_CHANGES = 10       # accepted lane changes [-]
SAFETY = 11             # safety-bound interventions, whole run [-]
HARD_STOPS = 12         # bounded steps that needed more than the emergency deceleration, whole run [-]
COLLISIONS = 13         # vehicles found overlapping their leader, whole run (must stay 0) [-]
VEH_UPDATES = 14        # vehicles integrated, whole run [-]
ENTERED = 15            # vehicles inserted, whole run [-]
EXITED = 16             # vehicles that left, whole run [-]
LC_CONFLICTS = 17       # lane-change proposals refused because another vehicle claimed the gap [-]
EVAL_STEPS = 18         # steps with at least one vehicle in the control range [-]
SUM_STEP_A_PAPER = 19   # sum over steps of the step's mean |raw command| (the paper's |accel|) [m/s^2]
SUM_V_APPROACH = 20     # sum of speeds in the APPROACH_ZONE metres before the slow segment [m/s]
N_APPROACH = 21         # vehicle-steps there [-]
SEG_MPG_RAV4 = 22       # sum of the recorded 50 m segment mpg values below 100, set-up "rav4" [mile/gal]
SEG_N_RAV4 = 23         # number of those values [-]
SEG_MPG_PAPER = 24      # the same, set-up "paper-code" [mile/gal]
SEG_N_PAPER = 25        # [-]
LANE_END_WAITS = 26     # vehicle-steps stopped at a lane's end, waiting for a gap (roads of segments) [-]

NACC = 27  # columns [-]
# the column names in column order (for tables and the oracle test)
NAMES = tuple(sorted((n for n, v in dict(globals()).items() if n.isupper() and n != "NACC" and isinstance(v, int)),
                     key=globals().get))
assert len(NAMES) == NACC and [globals()[n] for n in NAMES] == list(range(NACC)), "columns must be 0..NACC-1"
