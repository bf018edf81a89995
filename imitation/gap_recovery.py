"""Paper Figure 3: a Follower Stopper behind a scripted leader, before and after an error opens a gap.

The leader cruises at U. The follower starts at the Follower Stopper's equilibrium, then an
error (a forced slowdown for `error_s` seconds) opens a large gap. With c = 0 the original
controller has no reason to close it (for h > dx3 it commands U, the leader's speed); with
gap recovery (c = 0.001) the command U + c*(h - dx3)^2 pulls it back towards its prior trajectory.
"""
from dataclasses import dataclass

import numpy as np

from controllers.follower_stopper import fs_command_speed, track_speed
from microsim.config import FollowerStopperParams
from microsim.kernels.integrate import ballistic


@dataclass(frozen=True)
class GapRecoveryCase:
    u: float = 5.0          # desired speed U and leader speed [m/s]
    gap0: float = 8.0       # initial gap [m]
    error_at: float = 20.0  # start of the forced slowdown [s]
    error_s: float = 8.0    # duration of the forced slowdown [s]
    error_speed: float = 0.5  # follower's speed command during the error [m/s]
    duration: float = 240.0  # [s]
    dt: float = 0.4         # [s]


def run(c, case=GapRecoveryCase(), fs=FollowerStopperParams()):
    """Time series (t, gap, v_follower, x_follower, x_leader) for gap-recovery gain c."""
    n = int(round(case.duration / case.dt))
    t = np.arange(n + 1) * case.dt
    xl, vl = case.gap0 + 5.0, case.u
    xf, vf = 0.0, case.u
    out = np.zeros((n + 1, 4))
    out[0] = (case.gap0, vf, xf, xl)
    for k in range(n):
        gap = xl - 5.0 - xf
        if case.error_at <= t[k] < case.error_at + case.error_s:
            v_cmd = case.error_speed
        else:
            v_cmd = fs_command_speed(gap, vf, vl, case.u, c, fs.dx10, fs.dx20, fs.dx30, fs.d1, fs.d2, fs.d3)
        a = track_speed(v_cmd, vf, case.dt, fs.a_max)
        xf, vf = ballistic(xf, vf, a, case.dt)
        xl += vl * case.dt
        out[k + 1] = (xl - 5.0 - xf, vf, xf, xl)
    return t, out[:, 0], out[:, 1], out[:, 2], out[:, 3]


def figure(path, cs=(0.0, 0.001), case=GapRecoveryCase()):
    """Gap and speed against time for each c, plus the position error against the error-free trajectory."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from microsim.io import save_figure

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    colors = {0.0: "tab:green", 0.001: "tab:orange"}
    summary = {}
    for c in cs:
        t, gap, v, xf, xl = run(c, case)
        ref = case.u * t  # where the follower would be without the error
        lab = "original (c = 0)" if c == 0 else f"gap recovery (c = {c:g})"
        col = colors.get(c)
        axes[0].plot(t, gap, label=lab, color=col)
        axes[1].plot(t, v, label=lab, color=col)
        axes[2].plot(t, ref - xf, label=lab, color=col)
        summary[c] = {"gap_end_m": float(gap[-1]), "max_gap_m": float(gap.max()), "lag_end_m": float(ref[-1] - xf[-1])}
    for ax, yl in zip(axes, ("gap to leader [m]", "follower speed [m/s]", "lag behind prior trajectory [m]")):
        ax.axvspan(case.error_at, case.error_at + case.error_s, color="0.85", label="error")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(yl)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Follower Stopper behind a leader at U = {case.u:g} m/s, with and without gap recovery")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return summary
