"""What the study runs, as data: the methods compared (the imitated variants among them), the
study cell, the ablation's cases, the robustness sweeps and the diagnostics, each a change of the
evaluation scenario as dotted overrides (microsim.overrides); the metrics kept; and `Plan` (how
much of it: seeds, workers, threads, overrides). `imitation.evaluations` turns it into batches,
`imitation.study` schedules them, `imitation.report` and `imitation.claims` read it."""
from dataclasses import dataclass

from imitation import config as tconfig
from microsim import scenarios

ROAD = tconfig.ROAD  # the preset every part of the study runs on

REFERENCES = {"baseline": "idm", "expert": "expert"}  # method: the AVs' controller ("idm": all human)
VARIANTS = {  # imitated method: its scenario as dotted overrides, in training and evaluation
    "imitated_history": {"obs.history": 5, "av.fs.c": 0.001},        # history N [steps], gap recovery c [1/(m s)]
    "imitated_current": {"obs.history": 0, "av.fs.c": 0.001},
    "imitated_no_gap_recovery": {"obs.history": 5, "av.fs.c": 0.0},
}
METHODS = tuple(REFERENCES) + tuple(VARIANTS)
KEYS = ("mpg", "mpg_paper_code", "mpg_segments", "mpg_segments_paper_code", "accel_abs_mean", "accel_abs_mean_paper",
        "outflow_vph_per_lane", "mean_speed", "speed_std", "approach_speed")
EVAL_HORIZON = 1200.0     # [s] the authors' evaluation scripts: 3000 steps after the warm-up
ROLLOUT_HORIZON = 600.0   # [s] the DAgger rollouts' window after the warm-up


@dataclass(frozen=True)
class Cell:
    """One cell of boundary conditions."""
    inflow: float       # [veh/h/lane]
    end_speed: float    # [m/s]

    def overrides(self):
        return {"inflow.rate": self.inflow, "road.end_speed": self.end_speed}

    @property
    def label(self):
        return f"{self.inflow:g} veh/h/lane, {self.end_speed:g} m/s"


STUDY_CELL = Cell(inflow=2100.0, end_speed=5.0)  # the ablation's cell; the robustness sweeps keep its inflow

ABLATION = {  # paper Figure 5 at the study cell, method: its case's title
    "imitated_no_gap_recovery": "without gap recovery", "imitated_current": "without history",
    "imitated_history": "final approach", "expert": "expert", "baseline": "baseline"}

PENETRATIONS = (0.025, 0.05, 0.075, 0.1)        # AV share [-]; the paper's is 0.05
HUMAN_A = (0.9, 1.1, 1.3, 1.5, 1.7)             # IDM a of the humans [m/s^2]; the paper's is 1.3
LC_FREQUENCY = (0.25, 0.5, 1.0, 2.0, 4.0)       # lane reconsiderations per second [1/s]; ours is 1.0
SWEEPS = {  # paper Figure 6, name: (the dotted key swept, its values, the end speeds [m/s] each runs at)
    "penetration": ("av.penetration", PENETRATIONS, scenarios.GRID_END_SPEEDS),
    "human_a": ("idm.a", HUMAN_A, (STUDY_CELL.end_speed,)),
    "lane_change_frequency": ("lane_change.frequency", LC_FREQUENCY, (STUDY_CELL.end_speed,)),
}
ROBUST_METHODS = ("baseline", "expert", "imitated_current", "imitated_history")

DIAGNOSED = ("baseline", "expert")  # the methods each diagnostic runs over the grid
DIAGNOSTICS = {  # one thing changed, name: (the report's title, the change as dotted overrides)
    "no_lane_changes": ("no lane changes", {"lane_change.enabled": False}),
    "no_noise": ("no human noise", {"idm.noise": 0.0}),
    "desired": ("SUMO's limit semantics (desired)", {"road.limit_model": "desired"}),  # the paper's: cap
    "approach": ("approach rule on", {"road.approach": True}),
    "window_600": ("600 s window", {"sim.horizon": ROLLOUT_HORIZON}),  # the evaluations': EVAL_HORIZON
    "straight_road": ("the straight road (preset i210)", {"road.segments": "", "road.lanes": 5}),  # the study's: ROAD
}

PARTS = ("warmups", "train", "grid", "ablation", "robustness", "diagnostics", "figures")  # timings.json's wall parts


def sweep_cells(name):
    """A robustness sweep's cells at the study cell's inflow, values outermost:
    [(value, end speed [m/s], dotted overrides)]."""
    key, values, end_speeds = SWEEPS[name]
    return [(x, u, {"inflow.rate": STUDY_CELL.inflow, "road.end_speed": u, key: x})
            for x in values for u in end_speeds]


def diagnostic_overrides(name, eval_horizon):
    """A diagnostic's dotted overrides; a window it shortens stays at most half the evaluations'
    `eval_horizon` [s] (a quick plan's evaluations are shorter than the rollouts)."""
    ov = dict(DIAGNOSTICS[name][1])
    if "sim.horizon" in ov:
        ov["sim.horizon"] = min(ov["sim.horizon"], eval_horizon / 2)
    return ov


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
    ov = {"seed": seed, "threads": plan.train_threads}
    ov.update({f"scenario.{k}": v for k, v in VARIANTS[variant].items()})
    ov.update(dict(plan.train_overrides))
    return ov


def train_config(plan, variant, seed):
    return tconfig.build(train_overrides(plan, variant, seed))
