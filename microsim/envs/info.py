"""The info an env step or reset reports, per scenario row, in gymnasium's vector layout: each key
holds an array over sub-environments beside a boolean `_key` saying which rows have it, exactly
as gymnasium.vector.SyncVectorEnv gathers the infos of single environments.

    mask (M,) bool               a controlled AV is in the row
    vid (M,) int64               its vehicle id, never reused (-1 in free rows)
    n_avs int64                  controlled AVs [-]
    <component> float64          each reward component of a step, in its unit (rewards.COMPONENTS)
"""
import numpy as np


def reset_values(mask, vid):
    """{key: (B, ...)} of a reset."""
    return {"mask": mask, "vid": vid, "n_avs": mask.sum(axis=1, dtype=np.int64)}


def step_values(components, mask, vid):
    """{key: (B, ...)} of a step: the reward components, then what a reset reports."""
    return {**components, **reset_values(mask, vid)}


def batched(values, present):
    """The vector info of the rows `present` (B,) bool: zeros elsewhere; keys no row has are left out."""
    out = {}
    if not present.any():
        return out
    every = present.all()
    for k, v in values.items():
        if every:
            a = v  # the step's own fresh array
        else:
            a = np.zeros_like(v)
            a[present] = v[present]
        out[k], out["_" + k] = a, present.copy()
    return out


def merged(first, second):
    """Vector infos of disjoint rows, as one (arrays added, masks or-ed)."""
    out = dict(first)
    for k, v in second.items():
        if k not in out:
            out[k] = v
        elif k.startswith("_"):
            out[k] = out[k] | v
        else:
            out[k] = out[k] + v  # zero in the other's rows
    return out


def row(values, b):
    """The single-environment info of row b."""
    return {k: v[b].copy() if isinstance(v, np.ndarray) and v.ndim > 1 else v[b] for k, v in values.items()}
