"""A learned MLP policy as plain arrays, evaluated inside the numba step.

File format (`.npz`, written by imitation.model.export): `format` = "microsim-mlp",
`version` = 1, `sizes` (L+1,) int64 layer widths from input to output, `weights` (flat
float64, layer by layer, each (out, in) row-major), `biases` (flat float64), `history` and
`every_s` (the observation spec it was trained with), and `activation` = "relu".
Hidden layers use ReLU, the output is linear. Dropout is a training-time device only.
"""
from typing import NamedTuple

import numpy as np

from controllers.kernel import kernel
from controllers.observations import input_dim
from controllers.validation import ConfigError

FORMAT = "microsim-mlp"
VERSION = 1


class PolicyArrays(NamedTuple):
    """One policy as its file holds it."""
    sizes: np.ndarray    # (L+1,) int64 layer widths
    weights: np.ndarray  # flat float64, each layer (out, in) row-major (torch's layout)
    biases: np.ndarray   # flat float64


class KernelPolicies(NamedTuple):
    """K policies of one architecture, stacked for the step kernel; scenario b runs policy
    `Params.POL` of its row. Each layer's weights are stored (in, out) row-major, the transpose
    of the file's, so that `forward`'s inner loop runs over contiguous outputs and vectorises."""
    sizes: np.ndarray    # (L+1,) int64 layer widths
    weights: np.ndarray  # (K, n_weights) float64
    biases: np.ndarray   # (K, n_biases) float64


def empty():
    """A placeholder for batches that run no policy (keeps the kernel's types stable)."""
    return KernelPolicies(np.zeros(2, np.int64), np.zeros((1, 0)), np.zeros((1, 0)))


def for_kernel(policies, names=None):
    """Stack PolicyArrays of one architecture into KernelPolicies; `names` label them in errors."""
    sizes = policies[0].sizes
    for k, pa in enumerate(policies):
        if not np.array_equal(pa.sizes, sizes):
            what = names[k] if names else f"policy {k}"
            raise ConfigError(f"av.policy={what!r} has layer sizes {pa.sizes.tolist()}, but the batch's first "
                              f"policy has {sizes.tolist()}; one batch runs one architecture")
    w = np.empty((len(policies), sum(int(sizes[k] * sizes[k + 1]) for k in range(len(sizes) - 1))))
    for k, pa in enumerate(policies):
        off = 0
        for layer in range(len(sizes) - 1):
            n_in, n_out = int(sizes[layer]), int(sizes[layer + 1])
            w[k, off:off + n_in * n_out] = pa.weights[off:off + n_in * n_out].reshape(n_out, n_in).T.ravel()
            off += n_in * n_out
    return KernelPolicies(sizes.astype(np.int64), w, np.stack([pa.biases for pa in policies]).astype(np.float64))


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
    import os
    from pathlib import Path
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, format=np.array(FORMAT), version=np.array(VERSION), sizes=np.asarray(sizes, np.int64),
                 weights=np.asarray(weights, np.float64), biases=np.asarray(biases, np.float64),
                 history=np.array(history), every_s=np.array(float(every_s)), activation=np.array("relu"),
                 **(extra or {}))
    os.replace(tmp, path)


def max_width(sizes):
    return int(np.max(sizes))


@kernel
def forward(sizes, weights, biases, x, buf_a, buf_b):
    """MLP output for input x (sizes[0],), from one policy's KernelPolicies rows, using two scratch
    buffers of at least max(sizes). Each output is its bias plus the inputs' terms in input order,
    as a dot product would sum them; looping over outputs innermost lets LLVM vectorise without
    reordering any sum."""
    n_layers = sizes.shape[0] - 1
    for q in range(sizes[0]):
        buf_a[q] = x[q]
    # unsigned offsets: no wraparound test on each access, which kept LLVM from vectorising (1.4 -> 0.5 us)
    w_off, b_off = np.uint64(0), np.uint64(0)
    src, dst = buf_a, buf_b
    for layer in range(n_layers):
        n_in, n_out = np.uint64(sizes[layer]), np.uint64(sizes[layer + 1])
        for o in range(n_out):
            dst[o] = biases[b_off + o]
        for q in range(n_in):
            xq = src[q]
            row = w_off + q * n_out
            for o in range(n_out):
                dst[o] += weights[row + o] * xq
        if layer < n_layers - 1:
            for o in range(n_out):
                dst[o] = dst[o] if dst[o] > 0.0 else 0.0
        w_off += n_in * n_out
        b_off += n_out
        src, dst = dst, src
    return src[0]
