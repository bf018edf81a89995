"""Per-scenario parameters packed as one float64 row each, so a batch sweeps them as arrays.

Column indices are module constants; `pack` is the single place that maps a validated
ScenarioConfig onto a row. Kernels read P[b, NAME] and never see a config object.
"""
import numpy as np

from microsim.config import CONTROLLERS

_NAMES = (
    # IDM humans
    "V0", "T", "A", "B", "DELTA", "S0", "NOISE",
    # vehicle
    "LEN", "A_MIN", "A_MAX", "B_EMERG",
    # lane changes
    "LC_ON", "LC_FREQ", "LC_POLITE", "LC_THRESH", "LC_BSAFE", "LC_BIAS",
    # road: ring flag, ring circumference or open-road length, limits, segment and control range
    "RING", "LENGTH", "SPEED_LIMIT", "END_SPEED", "SLOW_START", "CTRL_START", "CTRL_END",
    # inflow
    "RATE", "POISSON", "DEPART_SPEED",
    # AVs
    "PEN", "CTRL", "FS_U", "FS_C", "FS_AMAX", "FS_DX10", "FS_DX20", "FS_DX30", "FS_D1", "FS_D2", "FS_D3",
    # time
    "DT", "WARMUP_STEPS",
)
for _i, _n in enumerate(_NAMES):
    globals()[_n] = _i
NPARAM = len(_NAMES)

CTRL_IDM, CTRL_FS, CTRL_EXPERT, CTRL_POLICY = (CONTROLLERS.index(c) for c in ("idm", "fs", "expert", "policy"))


def pack(cfg):
    """One row of P for a validated ScenarioConfig."""
    r, idm, veh, lc, inf, av, fs = cfg.road, cfg.idm, cfg.vehicle, cfg.lane_change, cfg.inflow, cfg.av, cfg.av.fs
    ring = cfg.is_ring
    c0, c1 = cfg.control_range()
    row = np.zeros(NPARAM)
    vals = dict(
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
    )
    for k, v in vals.items():
        row[globals()[k]] = v
    return row
