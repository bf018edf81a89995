"""Policy files: a learned MLP as plain arrays on disk, read into controllers.policy's layout.

Format (`.npz`, written by imitation.model.export): `format` = "microsim-mlp", `version` = 1,
`sizes` (L+1,) int64 layer widths from input to output, `weights` (flat float64, layer by layer,
each (out, in) row-major), `biases` (flat float64), `history` and `every_s` (the observation
spec it was trained with), and `activation` = "relu".
"""
import numpy as np

from controllers.observations import input_dim
from controllers.policy import PolicyArrays
from microsim.errors import ConfigError
from microsim.io import write_npz

FORMAT = "microsim-mlp"
VERSION = 1


def load(path):
    """(PolicyArrays, meta) from a policy file; raises ConfigError on anything malformed."""
    try:
        with np.load(path, allow_pickle=False) as z:
            fmt, ver = str(z["format"]), int(z["version"])
            sizes = z["sizes"].astype(np.int64)
            w, b = z["weights"].astype(np.float64), z["biases"].astype(np.float64)
            history, every_s = int(z["history"]), float(z["every_s"])
            act = str(z["activation"])
    except (OSError, KeyError, ValueError) as e:
        raise ConfigError(f"av.policy={str(path)!r} is not a readable policy file: {e}") from None
    if fmt != FORMAT or ver != VERSION:
        raise ConfigError(f"av.policy={str(path)!r} has format {fmt!r} v{ver}; this code reads {FORMAT!r} v{VERSION}")
    if act != "relu" or sizes.ndim != 1 or len(sizes) < 2 or sizes[-1] != 1 or (sizes <= 0).any():
        raise ConfigError(f"av.policy={str(path)!r} has an unsupported layout (sizes {sizes.tolist()}, {act})")
    n_w = int(sum(sizes[k] * sizes[k + 1] for k in range(len(sizes) - 1)))
    n_b = int(sizes[1:].sum())
    if w.size != n_w or b.size != n_b or not (np.isfinite(w).all() and np.isfinite(b).all()):
        raise ConfigError(f"av.policy={str(path)!r} is corrupt: {w.size} weights and {b.size} biases for sizes "
                          f"{sizes.tolist()}, or non-finite values")
    if sizes[0] != input_dim(history):
        raise ConfigError(f"av.policy={str(path)!r} takes {sizes[0]} inputs but history={history} gives "
                          f"{input_dim(history)}")
    return PolicyArrays(sizes, w, b), {"history": history, "every_s": every_s}


def save(path, sizes, weights, biases, history, every_s, extra=None):
    """Write a policy file atomically."""
    write_npz(path, format=np.array(FORMAT), version=np.array(VERSION), sizes=np.asarray(sizes, np.int64),
              weights=np.asarray(weights, np.float64), biases=np.asarray(biases, np.float64),
              history=np.array(history), every_s=np.array(float(every_s)), activation=np.array("relu"),
              **(extra or {}))
