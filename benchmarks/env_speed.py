"""The RL environments' speed beside the raw kernel: MixedAutonomyVectorEnv on the same work as a Stepper.

    python -m benchmarks.env_speed [--out DIR] [--quick] [--threads N ...] [--repeats N]

For the ring and i210 presets at num_envs 1, 8 and 27 (copies of the preset, one end-of-warm-up
state, each sub-env its own stream), with one simulation step per env step and with each action
held 2 s (env.action_every): the vector env is reset, stepped PILOT env steps untimed, then the
env steps that make `sim_steps` simulation steps, with a fixed action (zero acceleration: the env
alone, no policy), are timed, observations, rows, actions, rewards and infos included. The raw kernel steps a copy of
the same state (controller external, the same zero actions) the same number of simulation steps
in one Stepper call ("raw": no observation, no Python per step), and again in one call per env
step ("raw/call": the env's call pattern without the env, which shows what stepping a batch a
few steps at a time costs the kernel itself, cache refills and call included). Each reports
vehicle-updates per second (the increase of the VEH_UPDATES accumulator over the wall seconds),
best of --repeats. The target: the vector env on i210 with 27 scenarios keeps at least half of
the raw kernel's vehicle-updates per second. highway-env's highway-fast-v0 is timed beside them
when highway-env is installed.

Writes DIR/env_speed.json and env_speed.txt (default DIR: out/bench).
"""
import importlib.util
import time

import numpy as np

from benchmarks.cli import parser
from benchmarks.machine import machine_info, thread_counts
from benchmarks.report import finish, fmt_rate, log
from microsim.accumulators import VEH_UPDATES
from microsim.envs import MixedAutonomyVectorEnv
from microsim.simulate import Stepper, set_threads
from microsim.state import copy_state
from microsim.output.table import render

PILOT = 20          # untimed env steps before each timed run [-]
TARGET = 0.5        # env vups / raw vups the i210 x 27 row must reach [-]
ACTION_EVERY = (0.0, 2.0)  # env.action_every: one simulation step per env step, and an action held 2 s [s]
# sim_steps: simulation steps timed per measurement (env steps = sim_steps / steps per env step)
FULL = dict(presets={"ring": {}, "i210": {}}, sim_steps={"ring": 1000, "i210": 600}, num_envs=(1, 8, 27),
            repeats=5, use_cache=True, highway_env_steps=200)
QUICK = dict(presets={"ring": {"sim.warmup": 20.0, "sim.horizon": 60.0},
                      "i210": {"sim.warmup": 60.0, "sim.horizon": 60.0}},
             sim_steps={"ring": 30, "i210": 30}, num_envs=(1, 8, 27), repeats=1, use_cache=False, highway_env_steps=5)


def _updates(state):
    return float(state.acc[:, VEH_UPDATES].sum())


def time_env(env, steps, threads, action):
    """(wall [s], vehicle-updates) of `steps` env steps after a reset and an untimed pilot."""
    set_threads(threads, env.num_envs)
    env.reset(seed=0)
    for _ in range(PILOT):
        env.step(action)
    u0 = _updates(env.batch.state)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return time.perf_counter() - t0, _updates(env.batch.state) - u0


def time_raw(env, steps, threads, per_call):
    """(wall [s], vehicle-updates) of the kernel alone from the env's start: `steps` env steps' worth
    of simulation steps in one call, or (per_call) one call per env step as the env makes them."""
    set_threads(threads, env.num_envs)
    env.reset(seed=0)  # the same start, its AVs placed, zero actions held
    raw = Stepper.of(env.batch.configs, copy_state(env.batch.state))
    k = env.batch.k
    raw.step(PILOT * k)
    u0 = _updates(raw.state)
    t0 = time.perf_counter()
    if per_call:
        for _ in range(steps):
            raw.step(k)
    else:
        raw.step(steps * k)
    return time.perf_counter() - t0, _updates(raw.state) - u0


def measure(preset, overrides, num_envs, threads, sim_steps, repeats, use_cache):
    env = MixedAutonomyVectorEnv(preset, num_envs, overrides, threads=threads, use_cache=use_cache)
    action = np.zeros(env.action_space.shape, np.float32)
    k = env.batch.k
    steps = max(1, sim_steps // k)
    assert (PILOT + steps) * k <= env.batch.horizon_steps, "the timed steps stay within one episode"
    # the three interleaved, so that a burst of load on the shared machine falls on all of them
    runs = [(time_env(env, steps, threads, action), time_raw(env, steps, threads, False),
             time_raw(env, steps, threads, True)) for _ in range(max(1, repeats))]
    (e_wall, e_upd), (r_wall, r_upd), (c_wall, c_upd) = (min((r[j] for r in runs), key=lambda w: w[0])
                                                          for j in range(3))
    row = {"scenario": preset, "num_envs": num_envs, "threads": set_threads(threads, num_envs),
           "action_every_s": k * env.batch.configs[0].sim.dt,
           "max_avs": env.batch.M, "env_steps": steps, "sim_steps_per_env_step": k,
           "vehicles_mean": e_upd / (steps * k * num_envs),
           "env_wall_s": e_wall, "env_steps_per_s": steps / e_wall, "env_vups": e_upd / e_wall,
           "raw_wall_s": r_wall, "raw_steps_per_s": steps / r_wall, "raw_vups": r_upd / r_wall,
           "raw_per_call_wall_s": c_wall, "raw_per_call_vups": c_upd / c_wall}
    row["env_over_raw"] = row["env_vups"] / row["raw_vups"]
    row["env_over_raw_per_call"] = row["env_vups"] / row["raw_per_call_vups"]
    env.close()
    return row


def highway_env_row(steps):
    """highway-env's highway-fast-v0, one env, random actions: env steps/s and vehicle-updates/s
    (vehicles on its road times its simulation steps per env step), or None if not installed."""
    if importlib.util.find_spec("highway_env") is None:
        return None
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers its ids)
    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    base = env.unwrapped
    per_step = base.config["simulation_frequency"] // base.config["policy_frequency"]
    updates, t0 = 0, time.perf_counter()
    for _ in range(steps):
        updates += len(base.road.vehicles) * per_step
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    wall = time.perf_counter() - t0
    env.close()
    return {"scenario": "highway-env highway-fast-v0", "num_envs": 1, "env_steps": steps, "env_wall_s": wall,
            "env_steps_per_s": steps / wall, "env_vups": updates / wall}


def table(rows, extra):
    body = [[r["scenario"], r["num_envs"], r["threads"], f"{r['action_every_s']:g}",
             f"{r['vehicles_mean'] * r['num_envs']:.0f}", r["env_steps"], f"{r['env_steps_per_s']:.0f}",
             fmt_rate(r["env_vups"]), fmt_rate(r["raw_vups"]), fmt_rate(r["raw_per_call_vups"]),
             f"{r['env_over_raw']:.2f}", f"{r['env_over_raw_per_call']:.2f}"] for r in rows]
    body += [[r["scenario"], 1, "-", "-", "-", r["env_steps"], f"{r['env_steps_per_s']:.0f}",
              f"{r['env_vups'] / 1e6:.4f}", "-", "-", "-", "-"] for r in extra]
    return render(["scenario", "num_envs", "threads", "action s", "vehicles", "env steps", "env steps/s",
                   "env Mvups", "raw Mvups", "raw/call Mvups", "env/raw", "env/raw/call"], body,
                  title="MixedAutonomyVectorEnv against the raw kernel on the same work (zero actions), best of repeats")


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], repeats_help="timed runs per measurement (default 5, quick 1)")
    ap.set_defaults(threads=[2])
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    plan = QUICK if args.quick else FULL
    repeats = args.repeats or plan["repeats"]
    threads = thread_counts(args.threads)
    data = {"benchmark": "env_speed", "quick": args.quick, "machine": machine_info(threads),
            "units": {"env_vups": "vehicle-updates per second", "env_steps_per_s": "env steps per second",
                      "wall_s": "s"},
            "settings": {"repeats": repeats, "pilot_env_steps": PILOT, "threads": threads, "action": "zero",
                         "presets": plan["presets"], "action_every_s": ACTION_EVERY, "sim_steps": plan["sim_steps"],
                         "target_env_over_raw_i210_27": TARGET}}
    rows = []
    for preset, overrides in plan["presets"].items():
        for every in ACTION_EVERY:
            for n in plan["num_envs"]:
                for t in sorted({min(t, n) for t in threads}):  # threads beyond the batch would idle
                    r = measure(preset, {**overrides, "env.action_every": every}, n, t, plan["sim_steps"][preset],
                                repeats, plan["use_cache"])
                    rows.append(r)
                    log(f"{preset} x {n:<2} every {r['action_every_s']:g} s t={t}: {r['env_steps_per_s']:.0f} env "
                        f"steps/s, {fmt_rate(r['env_vups'])} Mvups (raw {fmt_rate(r['raw_vups'])}, "
                        f"{r['env_over_raw']:.2f})")
    hw = highway_env_row(plan["highway_env_steps"])
    data["rows"], data["highway_env"] = rows, hw
    target = [r for r in rows if r["scenario"] == "i210" and r["num_envs"] == 27 and r["sim_steps_per_env_step"] == 1]
    data["target_met"] = bool(target) and all(r["env_over_raw"] >= TARGET for r in target)
    notes = [f"target (i210 x 27, one simulation step per env step, keeps >= {TARGET:.0%} of the raw kernel's vups): "
             f"{'met' if data['target_met'] else 'NOT met'}",
             "highway-env: " + ("timed above" if hw else "not installed, not timed")]
    data["machine"] = machine_info(threads, load=data["machine"]["load_average_1_5_15min"])
    finish(args.out, "env_speed", data, [table(rows, [hw] if hw else [])], t_start, notes=notes)
    return data


if __name__ == "__main__":
    main()
