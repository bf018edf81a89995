"""How the simulator's speed scales: vehicles, lanes, batch size, threads; cost per phase; bytes per slot.

    python -m benchmarks.scaling [--out DIR] [--quick]

(a) vehicles on the road, 10 to 1e5: noisy single-lane rings at the 22-vehicle/260 m density,
    and open highways (1 lane; 5 lanes with lane changes) started full at the inflow's spacing;
(b) lanes 1 to 8: a multi-lane ring (independent lanes, fixed total vehicles) and the i210
    highway with lane changes after a 600 s warm-up;
(c) batch size 1 to 256 of the 22-vehicle ring, on 1 and 2 threads;
(d) threads 1 and 2 on larger workloads.
(e) cost per step split by phase (accelerations with the noise draw, lane_changes, integrate, exits,
    inflow), each phase called from a Python loop on a 100k-vehicle 5-lane highway, in ns per
    vehicle, checked bit for bit against the compiled step;
(f) bytes of State and Work per vehicle slot.

Rates are vehicle-updates per second, best of repeats, compile excluded. (a), (b) and (e)
run on 1 thread with batch 1. Writes DIR/scaling.json, scaling.txt and scaling_*.png.
"""
import time

import numpy as np

from benchmarks.cli import parser
from benchmarks.figures import bar_plot, line_plot
from benchmarks.machine import load_average, machine_info, thread_counts
from benchmarks.report import finish, fmt_rate, log
from benchmarks.timing import Budget, measure, public, warm_up
from benchmarks.workloads import (RING_WARMUP_S, filled_highway_state, highway_config, ring_config,
                                  ring_start, state_bytes)
from microsim.errors import ConfigError
from microsim import scenarios
from microsim.overrides import apply_overrides
from microsim.energy import COEFFS, setup_arrays
from microsim.kernels import step as K
from microsim.modes import RoadKind
from microsim.params import GEO, pack, read
from microsim.simulate import Stepper, set_threads, simulate, warm_states
from microsim.state import copy_state, make_state
from microsim.output.table import render

FULL = dict(
    ring_vehicles=(10, 22, 100, 300, 1_000, 3_000, 10_000, 30_000, 100_000),
    highway_vehicles=(100, 300, 1_000, 3_000, 10_000, 30_000, 100_000),
    lanes=(1, 2, 3, 4, 5, 6, 7, 8), ring_lane_total=1680,  # divisible by 1..8
    highway_lanes_sim={"sim.warmup": 600.0, "sim.horizon": 600.0},
    batches=(1, 2, 4, 8, 16, 32, 64, 128, 256),
    thread_workloads=(("ring", 1_000, 1, 8), ("ring", 100_000, 1, 2), ("highway", 20_000, 5, 2)),
    phase_vehicles=100_000, phase_lanes=5, phase_steps=40,
    budget=Budget(max_work=2e8, min_steps=300, target_s=1.0, repeats=3), ring_warmup_s=RING_WARMUP_S,
)
QUICK = dict(
    ring_vehicles=(10, 100, 1_000), highway_vehicles=(200, 2_000),
    lanes=(1, 2, 3), ring_lane_total=168,
    highway_lanes_sim={"sim.warmup": 20.0, "sim.horizon": 8.0},
    batches=(1, 4, 16),
    thread_workloads=(("ring", 200, 1, 4),),
    phase_vehicles=2_000, phase_lanes=5, phase_steps=5,
    budget=Budget(max_work=2e6, min_steps=50, target_s=0.03, repeats=1, pilot_updates=2e4), ring_warmup_s=20.0,
)
PHASES = ("accelerations (with noise)", "lane_changes", "move (with the accumulators)", "exits", "inflow")


# ---- workloads -----------------------------------------------------------------------------

def ring_batch(n, lanes=1, B=1):
    return lambda steps: [ring_config(n, lanes=lanes, steps=steps, seed=s) for s in range(B)]


def highway_batch(n, lanes, B=1):
    preset = "highway-1lane" if lanes == 1 else "i210"
    return lambda steps: [highway_config(n, lanes=lanes, steps=steps, seed=s, preset=preset)
                          for s in range(B)]


def run_workload(kind, n, lanes, B, t, budget, ring_warmup_s):
    """One measurement, rings timed after ring_warmup_s (workloads.ring_start); None if the budget
    skips it; {"skipped": reason} if the config is out of range."""
    try:
        (ring_batch(n, lanes, B) if kind == "ring" else highway_batch(n, lanes, B))(1)
    except ConfigError as e:
        return {"skipped": str(e)}
    if kind == "ring":
        r = measure(ring_batch(n, lanes, B), n * lanes * B, t, budget, make_state=ring_start(n, lanes, ring_warmup_s))
    else:
        r = measure(highway_batch(n, lanes, B), n * B, t, budget, make_state=filled_highway_state)
    if r is None:
        return None
    cfg = r["result"].configs[0]
    r.update(kind=kind, vehicles=n * lanes if kind == "ring" else n, lanes=lanes, slots=cfg.capacity(),
             lane_changes=int(sum(m["lane_changes"] for m in r["result"].metrics)))
    return public(r)


# ---- (a) .. (d) ----------------------------------------------------------------------------

def by_vehicles(plan, budget, log):
    rows, skipped = [], []
    for kind, lanes, sizes in (("ring", 1, plan["ring_vehicles"]), ("highway", 1, plan["highway_vehicles"]),
                               ("highway", 5, plan["highway_vehicles"])):
        for n in sizes:
            r = run_workload(kind, n, lanes, 1, 1, budget, plan["ring_warmup_s"])
            if r is None or "skipped" in r:
                why = r["skipped"] if r else "over the work budget"
                skipped.append({"kind": kind, "lanes": lanes, "vehicles": n, "reason": why})
                log(f"(a) {kind} {lanes}L {n}: skipped ({why})")
                continue
            r["series"] = f"{kind}, {lanes} lane{'s' if lanes > 1 else ''}" + (", lane changes" if kind == "highway"
                                                                              and lanes > 1 else "")
            rows.append(r)
            log(f"(a) {r['series']:<34} {n:>7} vehicles: {fmt_rate(r['vups'])} M/s")
    return rows, skipped


def by_lanes(plan, budget, log):
    rows = []
    total = plan["ring_lane_total"]
    for L in plan["lanes"]:
        r = run_workload("ring", total // L, L, 1, 1, budget, plan["ring_warmup_s"])
        r["series"] = f"ring, {total} vehicles"
        rows.append(r)
        log(f"(b) ring {L} lanes: {fmt_rate(r['vups'])} M/s")
    for L in plan["lanes"]:
        cfg = scenarios.get("highway-1lane" if L == 1 else "i210", {"road.lanes": L, **plan["highway_lanes_sim"]})
        set_threads(1)
        warm, warm_wall, _ = warm_states([cfg], use_cache=False, threads=1)
        per_step = float(warm.active.sum())
        H = cfg.sim.horizon_steps
        make = lambda steps, cfg=cfg: [apply_overrides(cfg, {"sim.horizon": steps * cfg.sim.dt})]
        r = measure(make, per_step, 1, budget, make_state=lambda cfgs, w=warm: copy_state(w), steps=H)
        m = r["result"].metrics[0]
        r = public(r)
        r.update(kind="highway", lanes=L, vehicles=int(per_step), slots=cfg.capacity(), warmup_s=cfg.sim.warmup,
                 warmup_wall_s=warm_wall, lane_changes=int(m["lane_changes"]),
                 vehicles_waiting=int(m["vehicles_waiting"]),
                 series=f"highway after {cfg.sim.warmup:g} s warm-up" + (", lane changes" if L > 1 else ""))
        rows.append(r)
        log(f"(b) highway {L} lanes: {int(per_step)} vehicles, {fmt_rate(r['vups'])} M/s")
    return rows


def by_batch(plan, threads, budget, log):
    rows = []
    for B in plan["batches"]:
        for t in threads:
            r = run_workload("ring", 22, 1, B, t, budget, plan["ring_warmup_s"])
            if r is None or "skipped" in r:
                continue
            rows.append(r)
            log(f"(c) ring 22 x B={B:<3} t={t}: {fmt_rate(r['vups'])} M/s")
    return rows


def by_threads(plan, threads, budget, log):
    rows = []
    for kind, n, lanes, B in plan["thread_workloads"]:
        for t in threads:
            r = run_workload(kind, n, lanes, B, t, budget, plan["ring_warmup_s"])
            if r is None or "skipped" in r:
                continue
            rows.append(r)
            log(f"(d) {kind} {n} x{lanes}L B={B} t={t}: {fmt_rate(r['vups'])} M/s")
    return rows


# ---- (e) phases ----------------------------------------------------------------------------

class _Phases:
    """The step kernel's phases, called one by one from Python, in run_scenario's order for a
    road with lane changes (accelerations sweep, lane changes, move sweep; a road without them
    does both sweeps in one pass, which is bit-identical).

    The buffers (Work, policy placeholder, data, record) come from the simulator's own Stepper,
    so they match what run_batch receives; the phase calls mirror run_scenario and must follow
    it when its phases change (`phase_loop_matches_kernel` in the output says whether they do)."""

    def __init__(self, cfgs, st):
        P = np.stack([pack(c) for c in cfgs])
        r = Stepper(P, st)
        self.P, self.st, self.wk, self.pol, self.data = r.P, r.state, r.work, r.pol, r.data
        self.models = setup_arrays()[0]
        self.n_lanes = st.order.shape[1]

    def step(self, times):
        st, wk, pol, data, L, pc = self.st, self.wk, self.pol, self.data, self.n_lanes, time.perf_counter
        for b in range(st.x.shape[0]):
            p, geo = read(self.P, b), self.P[b, GEO:]
            s = int(st.step[b])
            ev = s >= int(p.warmup_steps)
            t1 = pc()
            K.advance_lanes(p, geo, b, s, st, wk, L, pol, data, self.models, COEFFS, True, False, 1)
            t2 = pc()
            if p.lc_on > 0.0:
                K.lane_changes(p, geo, b, st, wk, L)
            t3 = pc()
            K.advance_lanes(p, geo, b, s, st, wk, L, pol, data, self.models, COEFFS, False, True, 1)
            t4 = pc()
            t5 = t6 = t4
            if int(p.road_kind) != RoadKind.RING:
                K.exits(p, b, st, L, ev)
                t5 = pc()
                if p.geo > 0.0:
                    K.inflow_lanes(p, geo, b, st, L, (s + 1) * p.dt, ev, st.rng[b])
                else:
                    K.inflow(p, b, st, L, (s + 1) * p.dt, ev, st.rng[b])
                t6 = pc()
            st.step[b] = s + 1
            for name, dt in zip(PHASES, (t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
                times[name] += dt


def _run_kernel(cfgs, st, steps):
    """The compiled step through the public API: simulate() from state st (modified in place), 1 thread."""
    cfgs = [apply_overrides(c, {"sim.horizon": steps * c.sim.dt}) for c in cfgs]
    res = simulate(cfgs, threads=1, use_cache=False, state=st)
    return res.wall_s, res.state


def phases(plan, log):
    set_threads(1)
    n, L, steps = plan["phase_vehicles"], plan["phase_lanes"], plan["phase_steps"]
    cfgs = [highway_config(n, lanes=L, steps=steps)]
    base = filled_highway_state(cfgs)
    # untimed: compile the Python-facing entry points and settle the first transient step
    tiny_cfg = [highway_config(40, lanes=L, steps=1)]
    tiny = _Phases(tiny_cfg, filled_highway_state(tiny_cfg))
    scratch = {k: 0.0 for k in PHASES}
    for _ in range(3):
        tiny.step(scratch)
    # dispatch overhead: the same calls on a 40-vehicle road, per call
    over = {k: 0.0 for k in PHASES}
    reps = 200
    for _ in range(reps):
        tiny.step(over)
    dispatch_us = {k: v / reps * 1e6 for k, v in over.items()}

    ph = _Phases(cfgs, copy_state(base))
    kernel_state = copy_state(base)
    times = {k: 0.0 for k in PHASES}
    vehicles = 0
    for _ in range(steps):
        vehicles += int(ph.st.active.sum())
        ph.step(times)
    t_kernel, kernel_state = _run_kernel(cfgs, kernel_state, steps)
    # simulate() drops the (unused) observation history of runs without a policy, so it is not compared
    same = all(np.array_equal(getattr(ph.st, f), getattr(kernel_state, f), equal_nan=True)
               for f in ph.st._fields if f != "hist")
    total = sum(times.values())
    rows = [{"phase": k, "s": times[k], "ns_per_vehicle": times[k] / vehicles * 1e9, "share": times[k] / total,
             "dispatch_us_per_call": dispatch_us[k]} for k in PHASES]
    slots = base.x.shape[1]
    log(f"(e) phases on {vehicles // steps} vehicles x {L} lanes, {steps} steps: "
        f"sum {total / vehicles * 1e9:.1f} ns/vehicle, kernel {t_kernel / vehicles * 1e9:.1f}; "
        f"identical to the kernel: {same}")
    return {
        "scenario": f"open highway, {L} lanes, lane changes, started full at the inflow spacing",
        "vehicles_mean": vehicles / steps, "slots": slots, "lanes": L, "steps": steps, "threads": 1,
        "phases": rows,
        "sum_ns_per_vehicle": total / vehicles * 1e9,
        "kernel_ns_per_vehicle": t_kernel / vehicles * 1e9,
        "kernel_s": t_kernel,
        "phase_loop_matches_kernel": bool(same),
    }


# ---- (f) bytes -----------------------------------------------------------------------------

def bytes_per_slot(plan):
    cases = [("ring 22 vehicles, 1 lane", [ring_config(22)], None),
             (f"ring {plan['ring_lane_total']} vehicles, 8 lanes", [ring_config(plan["ring_lane_total"] // 8, 8)],
              None),
             ("i210 (5 lanes)", [scenarios.get("i210")], None),
             ("i210 grid batch (27 x 5 lanes)", scenarios.grid(scenarios.get("i210")), None),
             ("highway 8 lanes", [scenarios.get("i210", {"road.lanes": 8})], None),
             (f"highway {plan['phase_vehicles']} vehicles, {plan['phase_lanes']} lanes",
              [highway_config(plan["phase_vehicles"], lanes=plan["phase_lanes"])], "filled")]
    rows = []
    for name, cfgs, fill in cases:
        st = filled_highway_state(cfgs) if fill else make_state(cfgs)
        B, N = st.x.shape
        work = Stepper(np.stack([pack(c) for c in cfgs]), st).work  # as simulate sizes it
        sb, wb = state_bytes(st, work)
        row = {"case": name, "batch": B, "slots": N, "lanes": st.order.shape[1],
               "state_bytes_per_slot": sb / (B * N), "work_bytes_per_slot": wb / (B * N),
               "bytes_per_slot": (sb + wb) / (B * N), "total_mb": (sb + wb) / 1e6}
        active = int(st.active.sum())
        if fill:
            row["bytes_per_vehicle_on_road"] = (sb + wb) / active
        rows.append(row)
    return rows


# ---- tables and plots ----------------------------------------------------------------------

def tables(data, threads):
    out = []
    a = data["vehicles"]
    out.append(render(["series", "vehicles", "slots", "steps", "Mvups", "ns/upd"],
                      [[r["series"], r["vehicles"], r["slots"], r["steps"], fmt_rate(r["vups"]),
                        f"{r['ns_per_update']:.1f}"] for r in a],
                      title="(a) vehicles on the road (batch 1, 1 thread)"))
    if data.get("vehicles_skipped"):
        out[-1] += "\nskipped: " + "; ".join(f"{s['kind']} {s['lanes']} lane(s) {s['vehicles']} vehicles ({s['reason']})"
                                           for s in data["vehicles_skipped"])
    b = data["lanes"]
    out.append(render(["series", "lanes", "vehicles", "steps", "lane changes", "Mvups", "ns/upd"],
                      [[r["series"], r["lanes"], r["vehicles"], r["steps"], r["lane_changes"], fmt_rate(r["vups"]),
                        f"{r['ns_per_update']:.1f}"] for r in b],
                      title="(b) lanes (batch 1, 1 thread)"))
    c = data["batch"]
    by = {(r["batch"], r["threads"]): r for r in c}
    batches = sorted({r["batch"] for r in c})
    hdr = ["batch"] + [f"Mvups t={t}" for t in threads] + ([f"t={threads[-1]}/t={threads[0]}"] if len(threads) > 1
                                                            else [])
    rows = []
    for B in batches:
        rs = [by.get((B, t)) for t in threads]
        row = [B] + [fmt_rate(r["vups"]) if r else "-" for r in rs]
        if len(threads) > 1:
            row.append(f"{rs[-1]['vups'] / rs[0]['vups']:.2f}" if rs[0] and rs[-1] else "-")
        rows.append(row)
    out.append(render(hdr, rows, title="(c) batch size, 22-vehicle noisy ring"))
    d = data["threads"]
    keys = []
    for r in d:
        k = (r["kind"], r["vehicles"], r["lanes"], r["batch"])
        if k not in keys:
            keys.append(k)
    rows = []
    for k in keys:
        rs = [next((r for r in d if (r["kind"], r["vehicles"], r["lanes"], r["batch"]) == k and r["threads"] == t),
                   None) for t in threads]
        row = [f"{k[0]} {k[1]} veh, {k[2]} lane{'s' if k[2] > 1 else ''}", k[3]]
        row += [fmt_rate(r["vups"]) if r else "-" for r in rs]
        if len(threads) > 1:
            row.append(f"{rs[-1]['vups'] / rs[0]['vups']:.2f}" if rs[0] and rs[-1] else "-")
        rows.append(row)
    out.append(render(["workload", "batch"] + hdr[1:], rows, title="(d) threads"))
    e = data["phases"]
    out.append(render(["phase", "ns/vehicle", "share", "dispatch us/call"],
                      [[r["phase"], f"{r['ns_per_vehicle']:.1f}", f"{100 * r['share']:.1f}%",
                        f"{r['dispatch_us_per_call']:.1f}"] for r in e["phases"]]
                      + [["sum of phases", f"{e['sum_ns_per_vehicle']:.1f}", "", ""],
                         ["compiled step", f"{e['kernel_ns_per_vehicle']:.1f}", "", ""]],
                      title=f"(e) cost per step by phase: {e['scenario']}, {e['vehicles_mean']:.0f} vehicles on "
                            f"{e['slots']} slots, {e['steps']} steps, 1 thread; phase loop identical to the "
                            f"compiled step: {e['phase_loop_matches_kernel']}"))
    ratio = e["sum_ns_per_vehicle"] / e["kernel_ns_per_vehicle"]
    if ratio > 1.3:
        out[-1] += (f"\nWARNING: the phases called one by one cost {ratio:.2f}x the compiled step: some compile "
                    "slower on their own than inside the parallel run_batch, so read their shares with care")
    f = data["bytes"]
    out.append(render(["case", "batch", "slots", "lanes", "state B/slot", "work B/slot", "total B/slot", "MB"],
                      [[r["case"], r["batch"], r["slots"], r["lanes"], f"{r['state_bytes_per_slot']:.1f}",
                        f"{r['work_bytes_per_slot']:.1f}", f"{r['bytes_per_slot']:.1f}", f"{r['total_mb']:.2f}"]
                       for r in f],
                      title="(f) bytes of State + Work per vehicle slot"))
    return out


def plots(out, data, threads):
    def series_of(rows, x):
        names = []
        for r in rows:
            if r["series"] not in names:
                names.append(r["series"])
        return [(s, [r[x] for r in rows if r["series"] == s], [r["vups"] / 1e6 for r in rows if r["series"] == s])
                for s in names]

    ylab = "vehicle-updates per second [millions]"
    line_plot(out / "scaling_vehicles.png", series_of(data["vehicles"], "vehicles"),
              "vehicles on the road", ylab, "(a) speed against road size (batch 1, 1 thread)")
    line_plot(out / "scaling_lanes.png", series_of(data["lanes"], "lanes"),
              "lanes", ylab, "(b) speed against lanes (batch 1, 1 thread)", logx=False)
    c = data["batch"]
    line_plot(out / "scaling_batch.png",
              [(f"{t} thread{'s' if t > 1 else ''}", [r["batch"] for r in c if r["threads"] == t],
                [r["vups"] / 1e6 for r in c if r["threads"] == t]) for t in threads],
              "batch size [scenarios]", ylab, "(c) 22-vehicle ring: speed against batch size")
    e = data["phases"]
    bar_plot(out / "scaling_phases.png", [r["phase"] for r in e["phases"]], [r["ns_per_vehicle"] for r in e["phases"]],
             "ns per vehicle per step",
             f"(e) cost by phase, {e['vehicles_mean']:.0f} vehicles, {e['lanes']} lanes "
             f"(compiled step: {e['kernel_ns_per_vehicle']:.0f} ns)")


def main(argv=None):
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--target-s", type=float, default=None, help="wall seconds one measurement aims at")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    plan = QUICK if args.quick else FULL
    b = plan["budget"]
    budget = Budget(max_work=b.max_work, min_steps=b.min_steps,
                    target_s=args.target_s if args.target_s is not None else b.target_s,
                    repeats=args.repeats or b.repeats, pilot_updates=b.pilot_updates)
    threads = thread_counts(args.threads)
    warm_s = warm_up(threads)
    load0 = load_average()
    data = {"benchmark": "scaling", "quick": args.quick,
            "units": {"vups": "vehicle-updates per second", "ns_per_update": "ns", "ns_per_vehicle": "ns",
                      "bytes_per_slot": "bytes"},
            "settings": {"max_work": budget.max_work, "min_steps": budget.min_steps, "target_s": budget.target_s,
                         "repeats": budget.repeats, "threads": threads, "warm_up_s": warm_s,
                         "rate": "best of repeats; vups_median is the median"}}
    data["vehicles"], data["vehicles_skipped"] = by_vehicles(plan, budget, log)
    data["lanes"] = by_lanes(plan, budget, log)
    data["batch"] = by_batch(plan, threads, budget, log)
    data["threads"] = by_threads(plan, threads, budget, log)
    data["phases"] = phases(plan, log)
    data["bytes"] = bytes_per_slot(plan)
    data["machine"] = machine_info(threads, load=load0)
    args.out.mkdir(parents=True, exist_ok=True)
    plots(args.out, data, threads)
    finish(args.out, "scaling", data, tables(data, threads), t_start)
    return data


if __name__ == "__main__":
    main()
