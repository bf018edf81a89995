"""Where a ring step's time goes: each pass of a lane's step (microsim/kernels/lane_passes.py), timed alone.

    python -m benchmarks.lane_passes [--out DIR] [--quick] [--repeats N]

One run of LANE_RUN vehicles is taken from the noisy 1,000-vehicle ring in its wave regime (after
benchmarks.workloads.RING_WARMUP_S), gathered into lane order as the step gathers it, and every
pass of the fused step (no lane changes) is called on it in a compiled loop, one pass at a time,
in ns per vehicle (best of --repeats). The sum is set beside the whole step's ns per vehicle-update
measured on the same ring (benchmarks.timing), which also pays for the calls between the passes
and for the per-step work outside them. One thread. Writes DIR/lane_passes.json and .txt.
"""
import time

import numba as nb
import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import machine_info
from benchmarks.report import finish, log
from benchmarks.timing import Budget, best_call_time, measure
from benchmarks.workloads import RING_WARMUP_S, ring_config, ring_start
from microsim import accumulators as ACC
from microsim.energy import COEFFS, coeff_tuple, fuel_rates, setup_arrays
from microsim.kernels import lane_passes as LP
from microsim.kernels import step as K
from microsim.params import pack, read
from microsim.rng import NOISE, step_word
from microsim.simulate import set_threads
from microsim.output.table import render

VEHICLES = 1_000  # [-] the ring's vehicles


def _rows(state, run):
    """The first `run` vehicles of the ring's lane, gathered into lane order, and the lane's scratch."""
    order_l = state.order[0, 0, :run].copy()
    rows = np.zeros((LP.LANE_ROWS, run))
    flags = np.zeros((LP.FLAG_ROWS, run), np.uint8)
    LP.gather(order_l, run, state.x[0], state.v[0], state.is_av[0], rows[LP.X], rows[LP.V], flags[LP.AV])
    return order_l, rows, flags


def pass_table(state, cfg, reps, repeats):
    p = read(pack(cfg)[None], 0)
    run = min(LP.LANE_RUN, int(state.count[0, 0]))
    order_l, R, F = _rows(state, run)
    xs, vs, fr, cp, rw, ac, at, eps = (R[LP.X], R[LP.V], R[LP.FREE], R[LP.CAP], R[LP.RAW], R[LP.A_CMD], R[LP.A_TOT],
                                       R[LP.EPS])
    xn, vn, am, ar, f1, f2 = R[LP.X_NEW], R[LP.V_NEW], R[LP.A_MET], R[LP.A_REAL], R[LP.FUEL1], R[LP.FUEL2]
    avs, ok, code = F[LP.AV], F[LP.OK], F[LP.CODE]
    x0, v0 = xs[0] + 30.0, vs[0]
    sig = p.noise * np.sqrt(p.dt)
    word, seeds = step_word(0, NOISE), state.vseed[0, order_l[0]:order_l[0] + run].copy()
    miss = F[LP.MISS]
    sums, acc, seg = np.zeros(LP.N_SUMS, np.int64), np.zeros(ACC.NACC), state.seg[0].copy()
    models, _ = setup_arrays()  # the fuel models of the two set-ups, for humans and for AVs
    c1_h, c1_av = coeff_tuple(COEFFS, models[0, 0]), coeff_tuple(COEFFS, models[0, 1])
    c2_h, c2_av = coeff_tuple(COEFFS, models[1, 0]), coeff_tuple(COEFFS, models[1, 1])
    x, v, a = state.x[0].copy(), state.v[0].copy(), state.a[0].copy()
    # every pass once, in the step's order, so that each later one sees real inputs
    LP.human_accels(p, xs, vs, run, True, x0, v0, fr, rw)
    LP.approach_caps(p, xs, vs, run, cp)
    LP.bounded(p, rw, cp, run, ac)
    LP.noise_draws(p, xs, avs, seeds, run, sig, word, eps, miss)
    LP.applied(p, ac, eps, run, at)
    LP.capped(p, xs, vs, run, ac, at)
    LP.moves(p, xs, vs, at, run, xn, vn)
    LP.bound_holds(p, xn, vn, run, True, x0, v0, ok)
    LP.settle(p, xs, vs, at, ac, ok, run, True, x0, v0, xn, vn, am, code)
    passes = {
        "load x, v, AV flag (gather or copy)": lambda k: _rep_load(k, order_l, run, x, v, state.is_av[0], xs, vs, avs),
        "IDM (free term, interaction)": lambda k: _rep_idm(k, p, xs, vs, run, x0, v0, fr, rw),
        "approach caps": lambda k: _rep_caps(k, p, xs, vs, run, cp),
        "bounds": lambda k: _rep_bounded(k, p, rw, cp, run, ac),
        "AV branch (no AVs: the test)": lambda k: _rep_avs(k, avs, run),
        "noise draws (counter-based ziggurat)": lambda k: _rep_noise(k, p, xs, avs, seeds, run, sig, word,
                                                                     eps, miss),
        "applied + hard cap": lambda k: _rep_applied(k, p, xs, vs, ac, eps, run, at),
        "unbounded moves": lambda k: _rep_moves(k, p, xs, vs, at, run, xn, vn),
        "safety-bound test": lambda k: _rep_holds(k, p, xn, vn, run, x0, v0, ok),
        "settle": lambda k: _rep_settle(k, p, xs, vs, at, ac, ok, run, x0, v0, xn, vn, am, code),
        "fuel rates": lambda k: _rep_fuel(k, c1_h, c1_av, c2_h, c2_av, vs, am, avs, run, f1, f2),
        "realised |accel|": lambda k: _rep_real(k, p, vs, vn, run, ar),
        "metric sums": lambda k: _rep_sums(k, p, run, xs, vs, xn, ar, am, rw, avs, f1, f2, sums),
        "paper's segments": lambda k: _rep_segs(k, p, acc, run, order_l, xs, xn, f1, f2, seg),
        "store x, v, a (scatter or copy)": lambda k: _rep_store(k, order_l, run, xn, vn, am, x, v, a),
    }
    rows = []
    for name, fn in passes.items():
        t = best_call_time(fn, reps, repeats)
        rows.append({"pass": name, "ns_per_vehicle": t / run * 1e9})
    return run, rows


@nb.njit(cache=True)
def _rep_load(k, o, n, x, v, av, xs, vs, avs):
    for _ in range(k):
        LP.load(o, n, x, v, av, xs, vs, avs)


@nb.njit(cache=True)
def _rep_idm(k, p, xs, vs, n, x0, v0, fr, rw):
    for _ in range(k):
        LP.human_accels(p, xs, vs, n, True, x0, v0, fr, rw)


@nb.njit(cache=True)
def _rep_caps(k, p, xs, vs, n, cp):
    for _ in range(k):
        LP.approach_caps(p, xs, vs, n, cp)


@nb.njit(cache=True)
def _rep_bounded(k, p, rw, cp, n, ac):
    for _ in range(k):
        LP.bounded(p, rw, cp, n, ac)


@nb.njit(cache=True)
def _rep_avs(k, avs, n):
    c = 0
    for _ in range(k):
        for q in range(n):
            if avs[q]:
                c += 1
    return c


@nb.njit(cache=True)
def _rep_noise(k, p, xs, avs, seeds, n, sig, word, eps, miss):
    for _ in range(k):
        LP.noise_draws(p, xs, avs, seeds, n, sig, word, eps, miss)


@nb.njit(cache=True)
def _rep_applied(k, p, xs, vs, ac, eps, n, at):
    for _ in range(k):
        LP.applied(p, ac, eps, n, at)
        LP.capped(p, xs, vs, n, ac, at)


@nb.njit(cache=True)
def _rep_moves(k, p, xs, vs, at, n, xn, vn):
    for _ in range(k):
        LP.moves(p, xs, vs, at, n, xn, vn)


@nb.njit(cache=True)
def _rep_holds(k, p, xn, vn, n, x0, v0, ok):
    for _ in range(k):
        LP.bound_holds(p, xn, vn, n, True, x0, v0, ok)


@nb.njit(cache=True)
def _rep_settle(k, p, xs, vs, at, ac, ok, n, x0, v0, xn, vn, am, code):
    for _ in range(k):
        LP.settle(p, xs, vs, at, ac, ok, n, True, x0, v0, xn, vn, am, code)


@nb.njit(cache=True)
def _rep_fuel(k, c1_h, c1_av, c2_h, c2_av, vs, am, avs, n, f1, f2):
    for _ in range(k):
        fuel_rates(c1_h, c1_av, c2_h, c2_av, vs, am, avs, n, f1, f2)


@nb.njit(cache=True)
def _rep_real(k, p, vs, vn, n, ar):
    for _ in range(k):
        LP.realised(p, vs, vn, n, ar)


@nb.njit(cache=True)
def _rep_sums(k, p, n, xs, vs, xn, ar, am, rw, avs, f1, f2, sums):
    for _ in range(k):
        LP.evaluation_sums(p, n, xs, vs, xn, ar, am, rw, avs, f1, f2, sums, 1)


@nb.njit(cache=True)
def _rep_segs(k, p, acc, n, o, xs, xn, f1, f2, seg):
    for _ in range(k):
        K.paper_segments(p, acc, True, n, o, LP.is_run(o, n), xs, xn, f1, f2, seg)


@nb.njit(cache=True)
def _rep_store(k, o, n, xn, vn, am, x, v, a):
    for _ in range(k):
        LP.store(LP.is_run(o, n), o, n, xn, vn, am, x, v, a)


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], threads=False)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    repeats = args.repeats or (1 if args.quick else 5)
    reps = 20 if args.quick else 4000
    warmup_s = 20.0 if args.quick else RING_WARMUP_S
    set_threads(1)
    make = ring_start(VEHICLES, warmup_s=warmup_s)
    cfg = ring_config(VEHICLES, steps=200 if args.quick else 3000)
    state = make([cfg])
    run, rows = pass_table(state, cfg, reps, repeats)
    whole = measure(lambda steps: [ring_config(VEHICLES, steps=steps)], VEHICLES, 1,
                    Budget(repeats=repeats, min_steps=50 if args.quick else 300,
                           target_s=0.05 if args.quick else 1.5), make_state=make)
    total = sum(r["ns_per_vehicle"] for r in rows)
    for r in rows:
        r["share_of_sum"] = r["ns_per_vehicle"] / total
    table = render(["pass", "ns/vehicle", "share"],
                   [[r["pass"], f"{r['ns_per_vehicle']:.2f}", f"{r['share_of_sum']:.0%}"] for r in rows]
                   + [["sum of the passes", f"{total:.2f}", ""],
                      ["whole step (benchmarks.timing)", f"{whole['ns_per_update']:.2f}", ""]],
                   title=f"The passes of a lane's step, alone: a run of {run} vehicles of the noisy "
                         f"{VEHICLES}-vehicle ring after {warmup_s:g} s, 1 thread, best of {repeats}")
    log(table)
    data = {"machine": machine_info(threads_measured=(1,)), "run_vehicles": run, "passes": rows, "sum_ns": total,
            "whole_step_ns_per_update": whole["ns_per_update"], "whole_step_mvups": whole["vups"] / 1e6}
    finish(args.out, "lane_passes", data, [table], t_start)


if __name__ == "__main__":
    main()
