"""Per-scenario parameters: one float64 row each in the matrix P (B, NPARAM), so a batch sweeps
them as arrays, and one `Params` record of scalars that the kernels read once per step.

`pack` is the single place that maps a validated ScenarioConfig onto a row. Kernels never see
a config object. They take `p = read(P, b)`: loading P[b, k] inside the hot loops instead keeps
LLVM from hoisting anything and measured 8 times slower on the IDM evaluation.
"""
from typing import NamedTuple

import numpy as np

from microsim.jit_cache import kernel
from microsim.config import CONTROLLERS
from microsim.energy import SETUP_NAMES, setup_arrays

APPROACH_ZONE = 200.0  # [m] the stretch before the slow segment whose mean speed is the `approach_speed` metric


class Params(NamedTuple):
    V0: float  # IDM desired speed [m/s]
    T: float  # IDM time headway [s]
    A: float  # IDM max acceleration [m/s^2]
    B: float  # IDM comfortable deceleration [m/s^2]
    DELTA: float  # IDM exponent [-]
    S0: float  # IDM jam distance [m]
    NOISE: float  # acceleration noise sigma [m/s^2 s^-1/2]
    LEN: float  # vehicle length [m]
    A_MIN: float  # lower acceleration bound [m/s^2]
    A_MAX: float  # upper acceleration bound [m/s^2]
    B_EMERG: float  # safety-bound deceleration [m/s^2]
    LC_ON: float  # 1 if lane changes run [-]
    LC_FREQ: float  # lane reconsiderations per driver [1/s]
    LC_POLITE: float  # MOBIL politeness [-]
    LC_THRESH: float  # MOBIL threshold [m/s^2]
    LC_BSAFE: float  # MOBIL safe deceleration [m/s^2]
    LC_BIAS: float  # keep-right bias [m/s^2]
    RING: float  # 1 on a ring road [-]
    LENGTH: float  # ring circumference or open-road length [m]
    SPEED_LIMIT: float  # road speed limit [m/s]
    END_SPEED: float  # slow-segment speed limit [m/s]
    SLOW_START: float  # slow-segment start, +inf on rings [m]
    CTRL_START: float  # control range start [m]
    CTRL_END: float  # control range end [m]
    RATE: float  # inflow per lane [veh/h/lane]
    POISSON: float  # 1 for Poisson headways [-]
    DEPART_SPEED: float  # insertion speed [m/s]
    PEN: float  # AV penetration [-]
    CTRL: float  # AV controller code, CTRL_* [-]
    FS_U: float  # U of the fs controller [m/s]
    FS_C: float  # gap-recovery gain [1/(m s)]
    FS_AMAX: float  # FS lower-level bound [m/s^2]
    FS_DX10: float  # FS dx1 base [m]
    FS_DX20: float  # FS dx2 base [m]
    FS_DX30: float  # FS dx3 base [m]
    FS_D1: float  # FS d1 [m/s^2]
    FS_D2: float  # FS d2 [m/s^2]
    FS_D3: float  # FS d3 [m/s^2]
    DT: float  # time step [s]
    WARMUP_STEPS: float  # warm-up length in steps [-]
    HIST_EVERY: float  # observation history interval in steps [-]
    COLLECT: float  # 1 to record (observation, expert action) pairs [-]
    KEEP: float  # fraction of AV-steps whose pair is kept [-]
    SALT: float  # per-scenario salt of the keep decision (an integer below 2^52) [-]
    LIMIT_CAP: float  # 1 if posted limits cap the acceleration (road.limit_model = cap), 0 if they lower v0 [-]
    APPROACH: float  # 1 if drivers anticipate the slow segment (road.approach) [-]
    APPROACH_START: float  # start of the approach zone whose speed is reported, +inf on rings [m]
    HALF_STEP: float  # first step of the evaluation window's second half (segment mpg) [-]
    GAL_RAV4: float  # gallons per gram of fuel, set-up "rav4" [gal/g]
    GAL_PAPER: float  # gallons per gram, set-up "paper-code" [gal/g]
    POL: float  # index of the scenario's policy among the batch's KernelPolicies [-]


NAMES = Params._fields
NPARAM = len(NAMES)
INDEX = {n: i for i, n in enumerate(NAMES)}

# controller codes (the index in config.CONTROLLERS)
CTRL_IDM, CTRL_FS, CTRL_EXPERT, CTRL_POLICY = (CONTROLLERS.index(c) for c in ("idm", "fs", "expert", "policy"))


@kernel
def read(P, b):
    """The Params of scenario b."""
    r = P[b]
    return Params(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11], r[12], r[13], r[14], r[15], r[16], r[17], r[18], r[19], r[20], r[21], r[22], r[23], r[24], r[25], r[26], r[27], r[28], r[29], r[30], r[31], r[32], r[33], r[34], r[35], r[36], r[37], r[38], r[39], r[40], r[41], r[42], r[43], r[44], r[45], r[46], r[47], r[48], r[49], r[50])


def pack(cfg, collect=0.0, salt=0, policy=0):
    """One row of P for a validated ScenarioConfig; `collect` > 0 records expert-labelled pairs at that
    keep fraction; `policy` is the index of the scenario's policy in the batch."""
    return _pack(cfg, collect, salt, policy)


def _pack(cfg, collect, salt, policy):
    r, idm, veh, lc, inf, av, fs = cfg.road, cfg.idm, cfg.vehicle, cfg.lane_change, cfg.inflow, cfg.av, cfg.av.fs
    ring = cfg.is_ring
    c0, c1 = cfg.control_range()
    _, gal_per_g = setup_arrays()
    vals = Params(
        V0=idm.v0, T=idm.T, A=idm.a, B=idm.b, DELTA=idm.delta, S0=idm.s0, NOISE=idm.noise,
        LEN=veh.length, A_MIN=veh.accel_min, A_MAX=veh.accel_max, B_EMERG=veh.emergency_decel,
        LC_ON=float(lc.enabled and not ring and r.lanes > 1 and lc.frequency > 0),
        LC_FREQ=lc.frequency, LC_POLITE=lc.politeness, LC_THRESH=lc.threshold,
        LC_BSAFE=lc.safe_decel, LC_BIAS=lc.keep_right_bias,
        RING=float(ring), LENGTH=cfg.ring.length if ring else r.length,
        SPEED_LIMIT=r.speed_limit, END_SPEED=r.speed_limit if ring else r.end_speed,
        SLOW_START=np.inf if ring else r.slow_start, CTRL_START=c0, CTRL_END=c1,
        RATE=0.0 if ring else inf.rate, POISSON=float(inf.headways == "poisson"), DEPART_SPEED=inf.depart_speed,
        PEN=av.penetration, CTRL=float(CONTROLLERS.index(av.controller)),
        FS_U=av.u, FS_C=fs.c, FS_AMAX=fs.a_max, FS_DX10=fs.dx10, FS_DX20=fs.dx20, FS_DX30=fs.dx30,
        FS_D1=fs.d1, FS_D2=fs.d2, FS_D3=fs.d3,
        DT=cfg.sim.dt, WARMUP_STEPS=float(cfg.sim.warmup_steps),
        HIST_EVERY=float(round(cfg.obs.every / cfg.sim.dt)), COLLECT=float(collect > 0), KEEP=float(collect),
        SALT=float(int(salt) % 2**52),
        LIMIT_CAP=float(r.limit_model == "cap"), APPROACH=float(r.approach),
        APPROACH_START=np.inf if ring else r.slow_start - APPROACH_ZONE,
        HALF_STEP=float(cfg.sim.warmup_steps + cfg.sim.horizon_steps // 2),
        GAL_RAV4=gal_per_g[SETUP_NAMES.index("rav4")], GAL_PAPER=gal_per_g[SETUP_NAMES.index("paper-code")],
        POL=float(policy),
    )
    return np.array(vals, dtype=np.float64)
