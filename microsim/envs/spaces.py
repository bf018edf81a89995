"""The gymnasium spaces of a batch's environments: policy inputs (controllers.observations,
scaled to [0, 10] for speeds and [0, 1] for the gap) and accelerations within the bound the step
applies to the caller's actions, +-av.fs.a_max [m/s^2]."""
import numpy as np
from gymnasium import spaces


def _a_max(batch):
    # the kernel bounds each scenario by its own av.fs.a_max; the space covers the widest
    return max(c.av.fs.a_max for c in batch.configs)


def observation(batch):
    """One scenario: (max_avs, D) rows of AV inputs, zero in free rows."""
    high = np.tile(batch.high, (batch.M, 1)).astype(np.float32)
    return spaces.Box(np.zeros_like(high), high, dtype=np.float32)


def action(batch):
    """One scenario: an acceleration per row [m/s^2]; free rows are ignored."""
    a = _a_max(batch)
    return spaces.Box(-a, a, shape=(batch.M,), dtype=np.float32)


def agent_observation(batch):
    """One AV: its policy input (D,)."""
    high = batch.high.astype(np.float32)
    return spaces.Box(np.zeros_like(high), high, dtype=np.float32)


def agent_action(batch):
    """One AV: its acceleration (1,) [m/s^2]."""
    a = _a_max(batch)
    return spaces.Box(-a, a, shape=(1,), dtype=np.float32)
