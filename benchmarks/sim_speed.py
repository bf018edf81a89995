"""Simulator speed in vehicle-updates per second: noisy rings by size x batch x threads, and the i210 grid.

    python -m benchmarks.sim_speed [--out DIR] [--quick]

1. Single-lane rings with noise (idm.noise = 0.3, the preset's) at the density of the 22-vehicle
   260 m ring, for 22, 1,000 and 100,000 vehicles, batch sizes 1 to 64, on 1 and 2 threads.
   Each measurement gets enough steps to last about --target-s seconds, at least --min-steps
   steps and at most --max-work vehicle-updates; a combination that cannot run --min-steps
   steps within --max-work is skipped (listed in the JSON).
2. i210 (5 lanes, congested): the 600 s evaluation window from the cached end-of-warm-up state
   (microsim.simulate.warm_states), for the preset alone (batch 1) and the 27-cell grid.
3. All 27 grid warm-ups (3600 s each) as one batch on 2 threads, uncached, with the vehicles
   on the road and waiting at the end of warm-up.

Writes DIR/sim_speed.json, sim_speed.txt and sim_speed.png (default DIR: out/bench).
"""
import time

import numpy as np

from benchmarks.cli import parser
from benchmarks.figures import line_plot
from benchmarks.machine import machine_info, thread_counts
from benchmarks.report import finish, fmt_rate, log
from benchmarks.timing import Budget, measure, public, warm_up
from benchmarks.workloads import RING_SPACING, RING_WARMUP_S, ring_config, ring_start
from microsim import scenarios
from microsim.accumulators import VEH_UPDATES
from microsim.overrides import apply_overrides
from microsim.simulate import set_threads, warm_states
from microsim.state import copy_state
from microsim.output.table import render

FULL = dict(vehicles=(22, 1_000, 100_000), batches=(1, 2, 4, 8, 16, 32, 64),
            budget=Budget(max_work=2e8, min_steps=300, target_s=1.5, repeats=3),
            i210=dict(), i210_batches=(1, 27), warmup_threads=2, ring_warmup_s=RING_WARMUP_S)
QUICK = dict(vehicles=(22, 200), batches=(1, 4),
             budget=Budget(max_work=2e6, min_steps=50, target_s=0.05, repeats=1, pilot_updates=2e4),
             i210={"sim.warmup": 20.0, "sim.horizon": 8.0}, i210_batches=(1, 27), warmup_threads=2,
             ring_warmup_s=20.0)


def ring_rows(plan, threads, budget, log):
    rows, skipped = [], []
    for n in plan["vehicles"]:
        for B in plan["batches"]:
            per_step = n * B
            if not budget.feasible(per_step):
                skipped.append({"vehicles": n, "batch": B,
                                "reason": f"{budget.min_steps} steps x {per_step} vehicles exceeds "
                                          f"max_work={budget.max_work:.3g} vehicle-updates"})
                continue
            for t in threads:
                make = lambda steps, n=n, B=B: [ring_config(n, steps=steps, seed=s) for s in range(B)]
                r = measure(make, per_step, t, budget,
                            make_state=ring_start(n, warmup_s=plan["ring_warmup_s"]))
                r.update(vehicles=n, ring_length_m=n * RING_SPACING, noise=r["result"].configs[0].idm.noise)
                rows.append(public(r))
                log(f"ring {n:>7} x B={B:<3} t={t}: {r['steps']:>8} steps  {fmt_rate(r['vups'])} M/s")
    return rows, skipped


def ring_table(rows, threads):
    by = {(r["vehicles"], r["batch"], r["threads"]): r for r in rows}
    keys = sorted({(r["vehicles"], r["batch"]) for r in rows})
    header = ["vehicles", "batch", "steps"] + [f"Mvups t={t}" for t in threads] + [f"ns/upd t={t}" for t in threads]
    if len(threads) > 1:
        header.append(f"t={threads[-1]}/t={threads[0]}")
    out = []
    for n, B in keys:
        rs = [by.get((n, B, t)) for t in threads]
        row = [n, B, rs[0]["steps"] if rs[0] else "-"]
        row += [fmt_rate(r["vups"]) if r else "-" for r in rs]
        row += [f"{r['ns_per_update']:.1f}" if r else "-" for r in rs]
        if len(threads) > 1:
            row.append(f"{rs[-1]['vups'] / rs[0]['vups']:.2f}" if rs[0] and rs[-1] else "-")
        out.append(row)
    return render(header, out, title="Noisy single-lane ring (idm.noise=0.3, 260 m per 22 vehicles), "
                                     "vehicle-updates/s in millions, best of repeats")


def i210_rows(plan, threads, budget, log):
    cfg = scenarios.get("i210", plan["i210"])
    cells = scenarios.grid(cfg)
    quick = bool(plan["i210"])
    t0 = time.perf_counter()
    # the quick run keeps its short warm-ups out of the user's snapshot cache
    warm, warm_wall, n_cached = warm_states(cells, use_cache=not quick, threads=max(threads))
    log(f"i210 start states: {n_cached}/{len(cells)} from the cache ({time.perf_counter() - t0:.1f} s)")
    preset_index = next(i for i, c in enumerate(cells)
                        if (c.inflow.rate, c.road.end_speed) == (cfg.inflow.rate, cfg.road.end_speed))
    H = cfg.sim.horizon_steps
    rows = []
    for B in plan["i210_batches"]:
        idx = [preset_index] if B == 1 else list(range(len(cells)))[:B]
        sub = type(warm)(*(np.ascontiguousarray(a[idx]) for a in warm))
        per_step = float(sub.active.sum())
        for t in threads:
            make = lambda steps, idx=idx: [apply_overrides(cells[i], {"sim.horizon": steps * cfg.sim.dt}) for i in idx]
            r = measure(make, per_step, t, budget, make_state=lambda cfgs, sub=sub: copy_state(sub), steps=H)
            res = r["result"]
            r.update(cells=[scenarios.cell_name(cells[i]) for i in idx], lanes=cfg.road.lanes,
                     horizon_s=cfg.sim.horizon, vehicles_start=int(per_step),
                     lane_changes=int(sum(m["lane_changes"] for m in res.metrics)),
                     collisions=int(sum(m["collisions"] for m in res.metrics)))
            rows.append(public(r))
            log(f"i210 eval B={B:<2} t={t}: {r['steps']} steps  {fmt_rate(r['vups'])} M/s")
    return rows, {"cached_start_states": n_cached, "start_state_wall_s": warm_wall}, warm


def i210_warmup(plan, log):
    cfg = scenarios.get("i210", plan["i210"])
    cells = scenarios.grid(cfg)
    t = set_threads(plan["warmup_threads"])
    st, wall, _ = warm_states(cells, use_cache=False, threads=t)
    updates = float(st.acc[:, VEH_UPDATES].sum())
    on_road = st.active.sum(axis=1)
    waiting = st.waiting.sum(axis=1)
    log(f"i210 warm-up x{len(cells)} t={t}: {wall:.1f} s")
    return st, {
        "batch": len(cells), "threads": t, "warmup_s": cfg.sim.warmup, "steps": cfg.sim.warmup_steps,
        "wall_s": wall, "vehicle_updates": updates, "vups": updates / wall if wall > 0 else float("nan"),
        "vehicles_on_road": {"total": int(on_road.sum()), "mean": float(on_road.mean()),
                             "min": int(on_road.min()), "max": int(on_road.max())},
        "vehicles_waiting": {"total": int(waiting.sum()), "mean": float(waiting.mean()),
                             "min": int(waiting.min()), "max": int(waiting.max())},
        "per_cell": [{"cell": scenarios.cell_name(c), "vehicles_on_road": int(a), "vehicles_waiting": int(w)}
                     for c, a, w in zip(cells, on_road, waiting)],
    }


def i210_tables(rows, warm):
    t1 = render(["batch", "threads", "steps", "veh on road", "wall s", "Mvups", "ns/upd"],
                [[r["batch"], r["threads"], r["steps"], f"{r['vehicles_mean']:.0f}", f"{r['wall_s']:.2f}",
                  fmt_rate(r["vups"]), f"{r['ns_per_update']:.1f}"] for r in rows],
                title="i210 evaluation window from the end-of-warm-up state (batch 1: the preset; 27: the grid)")
    v, w = warm["vehicles_on_road"], warm["vehicles_waiting"]
    t2 = render(["batch", "threads", "steps", "wall s", "Mvups", "on road mean [min, max]", "waiting total [max]"],
                [[warm["batch"], warm["threads"], warm["steps"], f"{warm['wall_s']:.1f}", fmt_rate(warm["vups"]),
                  f"{v['mean']:.0f} [{v['min']}, {v['max']}]", f"{w['total']} [{w['max']}]"]],
                title=f"i210 grid warm-ups ({warm['warmup_s']:g} s each) as one batch, uncached")
    return [t1, t2]


def plot(path, rows, threads):
    series = []
    for n in sorted({r["vehicles"] for r in rows}):
        for t in threads:
            rs = sorted((r for r in rows if r["vehicles"] == n and r["threads"] == t), key=lambda r: r["batch"])
            series.append((f"{n} vehicles, {t} thread{'s' if t > 1 else ''}",
                           [r["batch"] for r in rs], [r["vups"] / 1e6 for r in rs]))
    line_plot(path, series, "batch size [scenarios]", "vehicle-updates per second [millions]",
              "Noisy ring: simulator speed against batch size", logx=True)


def main(argv=None):
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--max-work", type=float, default=None, help="vehicle-updates per measurement, at most")
    ap.add_argument("--min-steps", type=int, default=None, help="steps per measurement, at least")
    ap.add_argument("--target-s", type=float, default=None, help="wall seconds one measurement aims at")
    ap.add_argument("--no-i210", action="store_true", help="rings only")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    plan = dict(QUICK if args.quick else FULL)
    b = plan["budget"]
    plan["budget"] = Budget(max_work=args.max_work or b.max_work, min_steps=args.min_steps or b.min_steps,
                            target_s=args.target_s if args.target_s is not None else b.target_s,
                            repeats=args.repeats or b.repeats, pilot_updates=b.pilot_updates)
    budget = plan["budget"]
    threads = thread_counts(args.threads)
    warm_s = warm_up(threads)
    data = {"benchmark": "sim_speed", "quick": args.quick, "machine": machine_info(threads),
            "units": {"vups": "vehicle-updates per second", "wall_s": "s", "ns_per_update": "ns"},
            "settings": {"max_work": budget.max_work, "min_steps": budget.min_steps, "target_s": budget.target_s,
                         "repeats": budget.repeats, "threads": threads, "warm_up_s": warm_s,
                         "rate": "best of repeats; vups_median is the median"}}
    rows, skipped = ring_rows(plan, threads, budget, log)
    data["ring"], data["ring_skipped"] = rows, skipped
    tables = [ring_table(rows, threads)]
    if skipped:
        tables[0] += "\nskipped: " + ", ".join(f"{s['vehicles']} x B={s['batch']}" for s in skipped)
    if not args.no_i210:
        data["i210_eval"], data["i210_start"], start = i210_rows(plan, threads, budget, log)
        fresh, data["i210_warmup"] = i210_warmup(plan, log)
        # a cached snapshot must equal a fresh warm-up; if not, the cache is stale (the step's
        # semantics changed without a SNAPSHOT_VERSION bump) and the evaluation timings start elsewhere
        same = all(np.array_equal(getattr(start, f), getattr(fresh, f)) for f in ("x", "v", "lane", "active"))
        data["i210_start"]["matches_uncached_warmup"] = bool(same)
        tables += i210_tables(data["i210_eval"], data["i210_warmup"])
        if not same:
            tables[-2] += ("\nWARNING: the cached start states differ from a fresh warm-up with this code "
                           "(stale snapshot cache?)")
    data["machine"] = machine_info(threads, load=data["machine"]["load_average_1_5_15min"])
    plot(args.out / "sim_speed.png", rows, threads)
    finish(args.out, "sim_speed", data, tables, t_start)
    return data


if __name__ == "__main__":
    main()
