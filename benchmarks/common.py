"""Shared helpers of the benchmark scripts: machine info, threads, scenario builders, timing, output.

Every rate is in vehicle-updates per second (docs/style.md): the sum over steps of the vehicles on
the road, divided by the wall seconds of the simulation loop. The loop is timed by
`microsim.simulate` itself (`Result.wall_s`), so JIT compilation, state set-up and file output
are excluded; every measurement is preceded by an untimed pilot run of the same shapes.
"""
import argparse
import functools
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from microsim import scenarios
from microsim.io import write_json
from microsim.simulate import set_threads as _set_threads
from microsim.simulate import simulate
from microsim.state import State, make_state
from microsim.table import render

DEFAULT_OUT = Path("out") / "bench"
RING_SPACING = 260.0 / 22.0   # ring length per vehicle of the Sugiyama ring [m]
RING_WARMUP_S = 300.0         # rings are timed after this long, with their waves formed [s]
# settings that change how numba's threads behave (OMP_WAIT_POLICY=passive, for one, stops idle
# OpenMP workers spinning, which matters on a loaded machine)
ENV_KEYS = ("NUMBA_NUM_THREADS", "NUMBA_THREADING_LAYER", "OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT",
            "KMP_BLOCKTIME", "NUMBA_DISABLE_JIT")


# ---- machine and threads -------------------------------------------------------------------

def _cpuinfo():
    model, phys = None, set()
    try:
        cur = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines() + [""]:
            if not line.strip():
                if "physical id" in cur or "core id" in cur:
                    phys.add((cur.get("physical id"), cur.get("core id")))
                cur = {}
                continue
            k, _, v = line.partition(":")
            k, v = k.strip(), v.strip()
            cur[k] = v
            if k == "model name" and model is None:
                model = v
    except OSError:
        pass
    return model or platform.processor() or "unknown", len(phys) or None


def load_average():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def git_revision():
    """(commit, has uncommitted changes) of the working tree, or (None, None) outside git."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None, None
    if rev.returncode != 0:
        return None, None
    return rev.stdout.strip(), bool(dirty.stdout.strip())


def machine_info(threads_measured=()):
    """CPU, cores, library versions and thread settings, for the JSON header."""
    model, physical = _cpuinfo()
    commit, dirty = git_revision()
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel region has run yet
        layer = None
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "cpu_model": model,
        "logical_cores": os.cpu_count(),
        "physical_cores": physical,
        "usable_cores": affinity,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "numba": numba.__version__,
        "numpy": np.__version__,
        "numba_num_threads_max": numba.config.NUMBA_NUM_THREADS,
        "numba_threading_layer": layer,
        "threads_measured": sorted(set(int(t) for t in threads_measured)),
        "load_average_1_5_15min": load_average(),
        "env": {k: os.environ[k] for k in ENV_KEYS if k in os.environ},
        "git_commit": commit,
        "git_dirty": dirty,
    }


def set_threads(n):
    """Set numba's thread count (clamped to NUMBA_NUM_THREADS); returns the count in effect."""
    return _set_threads(n)


def thread_counts(requested):
    """The requested thread counts that this machine can run, deduplicated, in order."""
    out = []
    for t in requested:
        t = max(1, min(int(t), numba.config.NUMBA_NUM_THREADS))
        if t not in out:
            out.append(t)
    return out


# ---- scenarios -----------------------------------------------------------------------------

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
    """make_state for `measure`: the ring of `vehicles` per lane after warmup_s, once its
    stop-and-go waves have formed, copied for each config of the batch with the config's own
    random stream. The ring is warmed up once (1 thread, untimed) and reused.

    Timing from rest would flatter the step: a ring accelerating from rest has no stopped
    vehicles, whose creep-or-stay on the sign of their noise no branch predictor can guess."""
    from microsim.config import apply_overrides
    from microsim.simulate import reseed, warm_states
    from microsim.snapshot import concat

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


def copy_state(st):
    return State(*(np.array(a, copy=True) for a in st))


def state_bytes(state, work=None):
    """(bytes of State arrays, bytes of Work arrays) of a batch."""
    sb = sum(a.nbytes for a in state)
    wb = sum(a.nbytes for a in work) if work is not None else 0
    return sb, wb


# ---- timing --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Budget:
    """How much work one measurement may take.

    steps = per-step work scaled to fill `target_s` at the pilot's rate, within
    [min_steps, max_work / per_step]; a combination whose max_work allows fewer than
    min_steps steps is skipped."""
    max_work: float = 2e8        # vehicle-updates per measurement, at most [-]
    min_steps: int = 300         # steps per measurement, at least [-]
    target_s: float = 1.5        # wall time one measurement aims at [s]
    repeats: int = 3             # timed runs per measurement (best and median reported) [-]
    pilot_updates: float = 2e6   # vehicle-updates of the untimed pilot run, at most [-]

    def max_steps(self, per_step):
        return int(self.max_work // max(per_step, 1))

    def feasible(self, per_step):
        return self.max_steps(per_step) >= self.min_steps


def _run(configs, threads, state):
    res = simulate(configs, threads=threads, use_cache=False, state=state)
    updates = int(sum(m["vehicle_updates"] for m in res.metrics))
    return res, updates


def measure(make_configs, per_step, threads, budget, make_state=None, steps=None):
    """Time simulate() on the batch make_configs(steps); returns a dict of rates, or None if skipped.

    make_configs(steps) -> list of ScenarioConfig whose evaluation window is `steps` steps.
    per_step: expected vehicle-updates per step of the whole batch (for the step count).
    make_state(configs) -> fresh end-of-warm-up State, or None to let simulate build it.
    steps: fix the step count instead of deriving it from the budget.
    """
    if steps is None and not budget.feasible(per_step):
        return None
    fresh = (lambda cfgs: make_state(cfgs) if make_state else None)
    # pilot: untimed; loads the compiled kernel, starts the thread pool, estimates the rate
    p_steps = max(5, min(budget.min_steps, int(budget.pilot_updates // max(per_step, 1))))
    if steps is not None:
        p_steps = min(p_steps, steps)
    cfgs = make_configs(p_steps)
    res, upd = _run(cfgs, threads, fresh(cfgs))
    compile_s = res.compile_s
    if steps is None:
        rate = upd / res.wall_s if res.wall_s > 0 and upd > 0 else 1e7
        want = int(budget.target_s * rate / max(per_step, 1))
        steps = max(budget.min_steps, min(want, budget.max_steps(per_step)))
    cfgs = make_configs(steps)
    walls, updates, last = [], [], None
    for _ in range(max(1, budget.repeats)):
        st = fresh(cfgs)
        last, upd = _run(cfgs, threads, st)
        walls.append(last.wall_s)
        updates.append(upd)
    rates = [u / w for u, w in zip(updates, walls) if w > 0]
    best = max(rates) if rates else float("nan")
    return {
        "threads": set_threads(threads),
        "batch": len(cfgs),
        "steps": steps,
        "vehicle_updates": updates[-1],
        "vehicles_mean": updates[-1] / steps / len(cfgs),
        "wall_s": min(walls),
        "wall_s_all": walls,
        "vups": best,
        "vups_median": statistics.median(rates) if rates else float("nan"),
        "ns_per_update": 1e9 / best if best > 0 else float("nan"),
        "compile_s": compile_s,
        "result": last,
    }


def public(row):
    """A measurement row without the in-memory Result (for JSON)."""
    return {k: v for k, v in row.items() if k != "result"}


def warm_up(threads):
    """Load the compiled kernels and start numba's thread pool for every thread count, untimed."""
    t0 = time.perf_counter()
    for t in threads:
        simulate(ring_config(22, steps=5), threads=t, use_cache=False)
        simulate([highway_config(50, lanes=2, steps=5)] * 2, threads=t, use_cache=False,
                 state=filled_highway_state([highway_config(50, lanes=2, steps=5)] * 2))
    return time.perf_counter() - t0


# ---- output --------------------------------------------------------------------------------

def parser(description, default_out=DEFAULT_OUT):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, default=default_out, help=f"output directory (default {default_out})")
    ap.add_argument("--quick", action="store_true", help="tiny version that runs in a few seconds (smoke test)")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per measurement (default 3, quick 1)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    return ap


def fmt_rate(v):
    return "-" if v is None or v != v else f"{v / 1e6:.2f}"


def write_text(path, text):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def finish(out, name, data, tables, t_start):
    """Print the tables, then write DIR/name.json and DIR/name.txt."""
    data["total_s"] = time.perf_counter() - t_start
    data["machine"]["load_average_end_1_5_15min"] = load_average()
    text = "\n\n".join(tables) + "\n"
    print(text)
    out = Path(out)
    write_json(out / f"{name}.json", data)
    write_text(out / f"{name}.txt", header_line(data["machine"]) + "\n\n" + text)
    print(f"wrote {out / (name + '.json')} and {name}.txt ({data['total_s']:.1f} s)")


def header_line(m):
    return (f"{m['cpu_model']} | {m['logical_cores']} logical cores | numba {m['numba']} "
            f"({m['numba_threading_layer']}) | numpy {m['numpy']} | threads {m['threads_measured']} | "
            f"load {m['load_average_1_5_15min']}")


__all__ = ["Budget", "DEFAULT_OUT", "measure", "public", "machine_info", "set_threads", "thread_counts",
           "ring_config", "ring_start", "highway_config", "filled_highway_state", "copy_state", "state_bytes",
           "warm_up", "parser", "finish", "render", "fmt_rate", "header_line"]


# ---- figures -------------------------------------------------------------------------------

def line_plot(path, series, xlabel, ylabel, title, logx=True, logy=False):
    """series: [(label, xs, ys), ...] drawn as marked lines; saved atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from microsim.io import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, xs, ys in series:
        pts = [(x, y) for x, y in zip(xs, ys) if y is not None and y == y]
        if pts:
            ax.plot(*zip(*pts), marker="o", ms=3, label=label)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_ylim(bottom=0 if not logy else None)
    if series:
        ax.legend(fontsize=7)
    save_figure(fig, path)
    plt.close(fig)
