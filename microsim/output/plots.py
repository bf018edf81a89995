"""Figures users look at first: time-space diagrams and grid heatmaps."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from microsim.io import save_figure  # noqa: E402

SPEED_CMAP = "RdYlGn"  # red = stopped, green = free flow


def _lane_stretches(ax, stretches, length):
    """Hatch where a lane does not exist and draw its ends (a vehicle must leave before them)."""
    edges = [0.0] + [p for s, e in stretches for p in (s, min(e, length))] + [length]
    for lo, hi in zip(edges[0::2], edges[1::2]):
        if hi > lo:
            ax.axhspan(lo, hi, facecolor="0.85", edgecolor="0.6", hatch="//", lw=0.0, zorder=0.5)
    for _, e in stretches:
        if e < length:
            ax.axhline(e, color="k", lw=1.2)


def _speed_image(t, x, v, t_edges, x_edges):
    """Mean speed per (time, position) bin; NaN where no vehicle was recorded."""
    s, _, _ = np.histogram2d(t, x, bins=(t_edges, x_edges), weights=v)
    n, _, _ = np.histogram2d(t, x, bins=(t_edges, x_edges))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def timespace(traj, path, title="", marks=(), vmax=None, dx=10.0, intervals=None):
    """Position against time coloured by speed, one panel per lane (lane 0, the rightmost, at the bottom).

    Rings draw every vehicle-frame as a dot; open roads draw the mean speed in bins of one
    record interval by dx metres, which stays readable with thousands of vehicles. AVs are
    overdrawn in black. marks: (position [m], label) pairs drawn as dashed lines. intervals: per
    lane, the stretches [S, E) where it exists (a road of segments): the rest is hatched grey and
    each lane end drawn as a solid line.
    """
    lanes = traj.lanes
    occupied = traj.lane >= 0
    vmax = vmax or max(float(traj.v[occupied].max()) if occupied.any() else 1.0, 1.0)
    fig, axes = plt.subplots(lanes, 1, figsize=(11, 2.1 * lanes + 0.8), sharex=True, squeeze=False)
    norm = matplotlib.colors.Normalize(0.0, vmax)
    rec_dt = traj.t[1] - traj.t[0] if len(traj.t) > 1 else 1.0
    t_edges = np.append(traj.t, traj.t[-1] + rec_dt) if len(traj.t) else np.array([0.0, 1.0])
    x_edges = np.arange(0.0, traj.length + dx, dx)
    for row, lane in enumerate(range(lanes - 1, -1, -1)):
        ax = axes[row, 0]
        t, x, v, av = traj.points(lane)
        if traj.ring:
            ax.scatter(t, x, c=v, s=0.6, cmap=SPEED_CMAP, norm=norm, rasterized=True, linewidths=0)
        else:
            img = _speed_image(t, x, v, t_edges, x_edges)
            ax.imshow(img.T, origin="lower", aspect="auto", cmap=SPEED_CMAP, norm=norm, interpolation="nearest",
                      extent=(t_edges[0], t_edges[-1], 0.0, x_edges[-1]))
        if av.any():
            ax.scatter(t[av], x[av], c="k", s=0.5, rasterized=True, linewidths=0)
        if intervals is not None:
            _lane_stretches(ax, intervals[lane], traj.length)
        for pos, label in marks:
            ax.axhline(pos, color="0.2", lw=0.7, ls="--")
            ax.text(t_edges[-1], pos, f" {label}", va="center", ha="left", fontsize=7, color="0.2")
        ax.set_ylim(0, traj.length)
        ax.set_ylabel(f"lane {lane}\nposition [m]")
    axes[-1, 0].set_xlabel("time [s]")
    if title:
        axes[0, 0].set_title(title + ("   (black: AVs)" if traj.av.any() else ""))
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=SPEED_CMAP)
    cb = fig.colorbar(sm, ax=axes[:, 0].tolist(), pad=0.12 if marks else 0.01, fraction=0.025)
    cb.set_label("speed [m/s]")
    save_figure(fig, path)
    plt.close(fig)


def _tick(v):
    return format(v, "g") if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def heatmaps(panels, inflows, end_speeds, path, suptitle="", xlabel="inflow [veh/h/lane]", ylabel="end speed [m/s]"):
    """A row of grid heatmaps: panels = [(title, values (len(end_speeds), len(inflows)), cmap, fmt, (vmin, vmax)
    or None), ...]; the axes are the grid's unless `xlabel`, `ylabel` name other values."""
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.2), squeeze=False)
    for ax, (title, vals, cmap, fmt, vlim) in zip(axes[0], panels):
        vals = np.asarray(vals, float)
        vmin, vmax = vlim if vlim else (np.nanmin(vals), np.nanmax(vals))
        im = ax.imshow(vals, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax)
        ax.set_xticks(range(len(inflows)), [_tick(q) for q in inflows], rotation=60, fontsize=7)
        ax.set_yticks(range(len(end_speeds)), [_tick(u) for u in end_speeds])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        for r in range(vals.shape[0]):
            for c in range(vals.shape[1]):
                if np.isfinite(vals[r, c]):
                    ax.text(c, r, format(vals[r, c], fmt), ha="center", va="center", fontsize=6)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
