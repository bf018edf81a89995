"""Frozen, validated training configs; `--set` overrides by dotted path, as for scenarios.

`preset` picks the scenario preset; `scenario.*` keys then override its fields, e.g.
`--set preset=highway-1lane --set scenario.sim.horizon=60`.
"""
from dataclasses import dataclass, field, replace

from microsim.errors import ConfigError, check_choice, check_range
from microsim import scenarios
from microsim.config import ScenarioConfig
from microsim.overrides import apply_overrides


@dataclass(frozen=True)
class ModelConfig:
    hidden: str = "32,32,32"       # hidden layer widths, comma-separated [-]
    dropout: float = 0.5           # dropout probability while training (the authors' code) [-]

    def __post_init__(self):
        try:
            widths = self.widths
        except ValueError:
            raise ConfigError(f"hidden={self.hidden!r} must be comma-separated positive integers", "hidden") from None
        if not widths or min(widths) < 1 or max(widths) > 4096:
            raise ConfigError(f"hidden={self.hidden!r} must be 1 to 4096 units per layer", "hidden")
        check_range("dropout", self.dropout, 0.0, 1.0, hi_open=True)

    @property
    def widths(self):
        return tuple(int(w) for w in self.hidden.split(",") if w.strip())


@dataclass(frozen=True)
class DaggerConfig:
    initial_rollouts: int = 20     # expert rollouts that seed the dataset [-]
    epochs: int = 100              # DAgger epochs [-]
    rollouts_per_epoch: int = 5    # policy rollouts added per epoch [-]
    steps_per_epoch: int = 1000    # minibatch steps per epoch [-]
    batch_size: int = 128          # [-]
    lr: float = 1e-3               # Adam learning rate [-]
    keep: float = 0.03             # share of AV-steps in the control range kept as (observation, action) pairs [-]
    cells: str = "grid"            # rollout cells: "grid" (random among the 27) or "single" (the scenario's own)

    def __post_init__(self):
        check_range("initial_rollouts", self.initial_rollouts, 1, 10_000)
        check_range("epochs", self.epochs, 0, 100_000)
        check_range("rollouts_per_epoch", self.rollouts_per_epoch, 1, 10_000)
        check_range("steps_per_epoch", self.steps_per_epoch, 0, 10_000_000)
        check_range("batch_size", self.batch_size, 1, 1_000_000)
        check_range("lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("keep", self.keep, 0.0, 1.0, lo_open=True)
        check_choice("cells", self.cells, ("grid", "single"))


ROAD = "i210-network"  # the study's road: the authors' I-210 subnetwork (docs/model.md section 4)


@dataclass(frozen=True)
class TrainConfig:
    preset: str = ROAD             # scenario preset the rollouts run on
    scenario: ScenarioConfig = field(default_factory=lambda: scenarios.get(ROAD))
    seed: int = 0                  # seeds cells, rollouts, initial weights and minibatches [-]
    threads: int = 2               # numba and torch threads; 0 = all cores [-]
    model: ModelConfig = field(default_factory=ModelConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)

    def __post_init__(self):
        check_choice("preset", self.preset, scenarios.names())
        check_range("seed", self.seed, 0, 2**62)
        check_range("threads", self.threads, 0, 256)
        if self.scenario.is_ring:
            raise ConfigError(f"preset={self.preset!r} is a ring; imitation trains on open roads")

    @property
    def history(self):
        return self.scenario.obs.history

    @property
    def gap_recovery(self):
        return self.scenario.av.fs.c


def build(overrides=None, base=None):
    """TrainConfig from dotted overrides; `preset` is applied first, then everything else."""
    ov = dict(overrides or {})
    cfg = base or TrainConfig()
    if "preset" in ov:
        name = ov.pop("preset")
        cfg = replace(cfg, preset=name, scenario=scenarios.get(name) if name in scenarios.names() else cfg.scenario)
        cfg = replace(cfg)  # validates preset
    return apply_overrides(cfg, ov)

