"""What the study runs: the imitated variants, the methods compared, the metrics kept, the
robustness sweeps, and `Plan` (how much of it: seeds, workers, threads, overrides)."""
from dataclasses import dataclass

from imitation import config as tconfig

VARIANTS = {  # name: (history N, gap-recovery c)
    "imitated_history": (5, 0.001),
    "imitated_current": (0, 0.001),
    "imitated_no_gap_recovery": (5, 0.0),
}
METHODS = ("baseline", "expert") + tuple(VARIANTS)
KEYS = ("mpg", "mpg_paper_code", "mpg_segments", "mpg_segments_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
        "outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed")
EVAL_HORIZON = 1200.0  # [s] the authors' evaluation scripts: 3000 steps after the warm-up (DAgger rollouts: 600 s)
PENETRATIONS = (0.025, 0.05, 0.075, 0.1)
HUMAN_A = (0.9, 1.1, 1.3, 1.5, 1.7)             # IDM a of the humans [m/s^2]; the paper's is 1.3
LC_FREQUENCY = (0.25, 0.5, 1.0, 2.0, 4.0)       # lane reconsiderations per second; ours is 1.0
PARTS = ("warmups", "train", "grid", "ablation", "robustness", "diagnostics", "figures")  # timings.json's wall parts
ROBUST_METHODS = ("baseline", "expert", "imitated_current", "imitated_history")


@dataclass(frozen=True)
class Plan:
    """How much of the study to run; `quick()` is a tiny version of every step."""
    seeds: int = 5
    workers: int = 2                 # processes training DAgger groups side by side
    train_threads: int = 1           # numba threads of each worker's rollouts (torch always runs on 1)
    threads: int = 2                 # numba threads of the warm-ups in the main process (the evaluations run
                                     # on the `workers` processes, one thread each, or on the engine given)
    train_overrides: tuple = ()      # (key, value) pairs applied to every TrainConfig
    eval_overrides: tuple = (("sim.horizon", EVAL_HORIZON),)  # applied to every evaluation scenario

    @classmethod
    def quick(cls):
        short = (("scenario.sim.warmup", 300.0), ("scenario.sim.horizon", 60.0))
        return cls(seeds=2, train_overrides=short + (
            ("dagger.initial_rollouts", 2), ("dagger.epochs", 2), ("dagger.rollouts_per_epoch", 2),
            ("dagger.steps_per_epoch", 50)), eval_overrides=(("sim.warmup", 300.0), ("sim.horizon", 120.0)))


def train_overrides(plan, variant, seed):
    """The training settings of one DAgger run, as dotted overrides."""
    history, c = VARIANTS[variant]
    ov = {"seed": seed, "threads": plan.train_threads, "scenario.obs.history": history, "scenario.av.fs.c": c}
    ov.update(dict(plan.train_overrides))
    return ov


def train_config(plan, variant, seed):
    return tconfig.build(train_overrides(plan, variant, seed))
