"""A learned MLP policy as plain arrays, evaluated inside the numba step.

Hidden layers use ReLU, the output is linear; dropout is a training-time device only. The
policy file that holds these arrays is read and written by `microsim/policy_file.py`.
"""
from typing import NamedTuple

import numpy as np

from controllers.kernel import kernel

class PolicyArrays(NamedTuple):
    """One policy as its file holds it."""
    sizes: np.ndarray    # (L+1,) int64 layer widths
    weights: np.ndarray  # flat float64, each layer (out, in) row-major (torch's layout)
    biases: np.ndarray   # flat float64


class KernelPolicies(NamedTuple):
    """K policies of one architecture, stacked for the step kernel; scenario b runs policy
    `Params.pol` of its row. Each layer's weights are stored (in, out) row-major, the transpose
    of the file's, so that `forward`'s inner loop runs over contiguous outputs and vectorises."""
    sizes: np.ndarray    # (L+1,) int64 layer widths
    weights: np.ndarray  # (K, n_weights) float64
    biases: np.ndarray   # (K, n_biases) float64


def empty():
    """A placeholder for batches that run no policy (keeps the kernel's types stable)."""
    return KernelPolicies(np.zeros(2, np.int64), np.zeros((1, 0)), np.zeros((1, 0)))


def for_kernel(policies):
    """Stack PolicyArrays of one architecture (the caller checks that their sizes agree) into KernelPolicies."""
    sizes = policies[0].sizes
    w = np.empty((len(policies), sum(int(sizes[k] * sizes[k + 1]) for k in range(len(sizes) - 1))))
    for k, pa in enumerate(policies):
        off = 0
        for layer in range(len(sizes) - 1):
            n_in, n_out = int(sizes[layer]), int(sizes[layer + 1])
            w[k, off:off + n_in * n_out] = pa.weights[off:off + n_in * n_out].reshape(n_out, n_in).T.ravel()
            off += n_in * n_out
    return KernelPolicies(sizes.astype(np.int64), w, np.stack([pa.biases for pa in policies]).astype(np.float64))


def max_width(sizes):
    return int(np.max(sizes))


@kernel
def forward(sizes, weights, biases, x, buf_a, buf_b):
    """MLP output for input x (sizes[0],), from one policy's KernelPolicies rows, using two scratch
    buffers of at least max(sizes). Each output is its bias plus the inputs' terms in input order,
    as a dot product would sum them; looping over outputs innermost lets LLVM vectorise without
    reordering any sum, and taking the inputs four at a time in that loop (still in order, in a
    register) quarters the loads and stores of the outputs (docs/performance-log.md)."""
    n_layers = sizes.shape[0] - 1
    for q in range(sizes[0]):
        buf_a[q] = x[q]
    # unsigned offsets: no wraparound test on each access, which kept LLVM from vectorising (docs/performance-log.md)
    one, two, three, four = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)  # unsigned: int64 * uint64 is a float
    w_off, b_off = np.uint64(0), np.uint64(0)
    src, dst = buf_a, buf_b
    for layer in range(n_layers):
        n_in, n_out = np.uint64(sizes[layer]), np.uint64(sizes[layer + 1])
        for o in range(n_out):
            dst[o] = biases[b_off + o]
        q = np.uint64(0)
        while q + four <= n_in:
            x0, x1, x2, x3 = src[q], src[q + one], src[q + two], src[q + three]
            r0 = w_off + q * n_out
            r1, r2, r3 = r0 + n_out, r0 + two * n_out, r0 + three * n_out
            for o in range(n_out):
                d = dst[o]
                d += weights[r0 + o] * x0
                d += weights[r1 + o] * x1
                d += weights[r2 + o] * x2
                d += weights[r3 + o] * x3
                dst[o] = d
            q += four
        while q < n_in:
            xq = src[q]
            row = w_off + q * n_out
            for o in range(n_out):
                dst[o] += weights[row + o] * xq
            q += one
        if layer < n_layers - 1:
            for o in range(n_out):
                dst[o] = dst[o] if dst[o] > 0.0 else 0.0
        w_off += n_in * n_out
        b_off += n_out
        src, dst = dst, src
    return src[0]
