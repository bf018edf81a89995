"""Driving the AVs from outside the kernel (controller "external", e.g. an RL policy in Python).

Each step: `view = observe(stepper, max_avs)` gives every controlled AV (inside the control range)
its local observation, built by the same code the expert's labels and the learned policy use, with
an alive mask and an id that is never reused within a run; `act(stepper, view, actions)` hands
one acceleration per AV [m/s^2] to the next `stepper.step(n)`, which holds it for those n steps.
The step treats them as the learned policy's outputs: the lower-level bound +-av.fs.a_max, the
approach rule, the vehicle bounds, the hard speed cap and the safety bound, all counted as usual.
"""
from typing import NamedTuple

import numpy as np

from microsim.errors import ConfigError
from microsim.kernels.external import observe_avs, place_pending, set_actions


class AVView(NamedTuple):
    """The controlled AVs of a batch before a step, padded to M per scenario."""
    obs: np.ndarray      # (B, M, D) float64 policy inputs (docs/model.md section 6) [-]
    raw: np.ndarray      # (B, M, 4) float64 own speed [m/s], leader speed [m/s], gap [m], has a leader (1/0)
    vid: np.ndarray      # (B, M) int64 vehicle ids, -1 in padding [-]
    slot: np.ndarray     # (B, M) int32 state slots, -1 in padding [-]
    mask: np.ndarray     # (B, M) bool a controlled AV is there
    n: np.ndarray        # (B,) int64 controlled AVs per scenario [-]


def observe(stepper, max_avs, out=None):
    """The controlled AVs of every scenario of `stepper` (a microsim.simulate.Stepper) before its next
    step; `out`, an AVView of the same shape from an earlier call, is reused instead of new arrays
    (an env step then allocates nothing here)."""
    st = stepper.state
    B = st.x.shape[0]
    D = stepper.work.obs_in.shape[1]
    if out is not None and out.obs.shape == (B, max_avs, D):
        obs, raw, vid, slot, n = out.obs, out.raw, out.vid, out.slot, out.n
    else:
        obs, raw = np.empty((B, max_avs, D)), np.empty((B, max_avs, 4))
        vid, slot, n = np.empty((B, max_avs), np.int64), np.empty((B, max_avs), np.int32), np.empty(B, np.int64)
    place_pending(stepper.P, st)  # at the end of warm-up, the AVs exist before the first step
    observe_avs(stepper.P, st, obs, raw, vid, slot, n)
    if (n > max_avs).any():
        b = int(np.argmax(n))
        raise ConfigError(f"max_avs={max_avs} is below the {int(n[b])} controlled AVs of scenario {b}; "
                          f"allowed: at least the most AVs a scenario holds in its control range", "max_avs")
    mask = np.arange(max_avs)[None, :] < n[:, None]
    return AVView(obs, raw, vid, slot, mask, n)


def act(stepper, view, actions):
    """Set the accelerations (B, M) [m/s^2] of the AVs in `view` for the stepper's next steps."""
    actions = np.asarray(actions, np.float64)
    if actions.shape != view.mask.shape:
        raise ValueError(f"actions have shape {actions.shape}; the view has {view.mask.shape} (scenarios, max_avs)")
    if not np.isfinite(actions[view.mask]).all():
        raise ValueError("actions must be finite for every AV in the view")
    set_actions(stepper.work.ext_a, view.slot, view.n, actions)
