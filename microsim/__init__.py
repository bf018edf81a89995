"""microsim: a batched, numba-compiled microsimulator for mixed-autonomy highway traffic."""
from microsim.errors import ConfigError
from microsim import energy, metrics, scenarios
from microsim.config import ScenarioConfig
from microsim.simulate import Result, simulate

__all__ = ["ConfigError", "ScenarioConfig", "Result", "simulate", "scenarios", "energy", "metrics"]
