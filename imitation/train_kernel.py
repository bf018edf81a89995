"""An epoch of minibatch training of one MLP as one compiled call: forward, the mean squared
error's backward and Adam, step after step (docs/model.md section 6).

torch's autograd and fused Adam on a stacked model did the same work, about a million
multiply-adds per member-step, with Python and torch's dispatch around every step. Here one call
runs every step of an epoch with no Python in between, with the activations kept feature-major
so that the loops run along the minibatch's rows with eight terms at a time (`mac`), which left
every result bit for bit as it was (the step now: `benchmarks.train_speed`, benchmarks/RESULTS.md;
against torch: docs/performance-log.md).

Dropout masks are drawn inside the kernel from a keyed hash, not a stream: unit u of row i at
Adam step t is kept when splitmix64(key + ((t B + i) H + u) * golden) / 2^64 >= p, H the hidden
units in all. A mask depends only on (key, t, i, u), so an epoch needs no generator state and a
resumed run redraws exactly the masks it would have drawn (and torch's generator, filling an
epoch's masks, cost about as much as the training on them: docs/performance-log.md).

Parameters of one member are one float32 vector `theta`: for each layer l, its weights W_l
(n_in, n_out) row-major, then its biases b_l (n_out), the layout of `imitation.model.MLP`'s
linears transposed (`pack`). Hidden layers are ReLU, then dropout: h = relu(x W + b) * keep / (1 - p)
with the masks above; the output layer is linear and scalar. The loss is the minibatch mean
of (prediction - action)^2 and Adam is torch's (no weight decay, no amsgrad):
    m = b1 m + (1 - b1) g,   v = b2 v + (1 - b2) g^2,
    theta -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
Everything is float32 as in torch; only the summation order of the products differs, so the
result equals torch's autograd and Adam to float rounding (tests/test_imitation.py checks it
against torch over a hundred steps). A member's result depends on nothing but its own inputs.

Indices are unsigned: numba's wraparound test on signed indices kept LLVM from vectorising the
inner loops (as in controllers/policy.py).
"""
import numpy as np

from microsim.jit_cache import kernel
from microsim.rng import splitmix64

ADAM_BETAS = (0.9, 0.999)  # torch's defaults [-]
ADAM_EPS = 1e-8            # [-]
_U = np.uint64
_F = np.float32


def pack(linears):
    """theta (P,) float32 of one MLP from its torch Linear layers (weight (out, in), bias (out,))."""
    parts = []
    for lin in linears:
        parts += [lin.weight.detach().T.contiguous().numpy().ravel(), lin.bias.detach().numpy().ravel()]
    return np.concatenate(parts).astype(np.float32)


def unpack(theta, sizes):
    """[(W (n_in, n_out), b (n_out,))] views into theta, one per layer."""
    out, o = [], 0
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        w = theta[o:o + n_in * n_out].reshape(n_in, n_out)
        o += n_in * n_out
        out.append((w, theta[o:o + n_out]))
        o += n_out
    return out



def mask_key(seed):
    """A member's dropout-mask key from its seed."""
    return np.uint64(splitmix64(np.uint64(seed) ^ np.uint64(0xD1B54A32D192ED03))[1])


@kernel
def kept(key, counter, p):
    """Whether hidden unit `counter` (((t B + i) H + u), see the module) survives dropout p."""
    return float(splitmix64(key + counter * _U(0x9E3779B97F4A7C15))[1] >> _U(11)) * (1.0 / 9007199254740992.0) >= p


@kernel
def _offsets(sizes, B):
    L = sizes.shape[0] - 1
    woff, boff = np.zeros(L, np.uint64), np.zeros(L, np.uint64)
    aoff, moff = np.zeros(L + 1, np.uint64), np.zeros(L, np.uint64)
    o, ao, mo = _U(0), _U(0), _U(0)
    for l in range(L):
        n_in, n_out = _U(sizes[l]), _U(sizes[l + 1])
        woff[l] = o
        o += n_in * n_out
        boff[l] = o
        o += n_out
        aoff[l] = ao
        ao += B * n_in
        moff[l] = mo
        mo += n_out
    aoff[L] = ao
    return woff, boff, aoff, moff, ao + B


@kernel
def mac(out, o, n, x, x0, x_stride, w, w0, w_stride, terms):
    """out[o + e] += x[x0 + t x_stride + e] * w[w0 + t w_stride] for e < n, the terms t = 0, 1, ...
    added one after the other, as a plain loop over t would (x is the operand along the rows
    vectorised over, w the coefficient of each term, c0 .. c7 below). The terms are taken eight at
    a time (the rest one by one) inside the loop over e, which LLVM vectorises: each out[o + e]
    is loaded and stored once per eight terms, not once per term."""
    t, terms = _U(0), _U(terms)
    while t + _U(8) <= terms:
        c0, c1 = w[w0 + t * w_stride], w[w0 + (t + _U(1)) * w_stride]
        c2, c3 = w[w0 + (t + _U(2)) * w_stride], w[w0 + (t + _U(3)) * w_stride]
        c4, c5 = w[w0 + (t + _U(4)) * w_stride], w[w0 + (t + _U(5)) * w_stride]
        c6, c7 = w[w0 + (t + _U(6)) * w_stride], w[w0 + (t + _U(7)) * w_stride]
        r = x0 + t * x_stride
        for e in range(n):
            d = out[o + e]
            d += x[r + e] * c0
            d += x[r + x_stride + e] * c1
            d += x[r + _U(2) * x_stride + e] * c2
            d += x[r + _U(3) * x_stride + e] * c3
            d += x[r + _U(4) * x_stride + e] * c4
            d += x[r + _U(5) * x_stride + e] * c5
            d += x[r + _U(6) * x_stride + e] * c6
            d += x[r + _U(7) * x_stride + e] * c7
            out[o + e] = d
        t += _U(8)
    while t < terms:
        c0, r = w[w0 + t * w_stride], x0 + t * x_stride
        for e in range(n):
            out[o + e] += x[r + e] * c0
        t += _U(1)


@kernel
def adam_epoch(theta, m, v, t0, obs, act, idx, sizes, lr, p, key):
    """Train one member in place for idx.shape[0] steps; returns the mean of the steps' losses.

    theta, m, v: (P,) float32 parameters and Adam moments; t0: Adam steps done before; obs (n * D,)
    float32, the member's observations row-major; act (n,) float32; idx (steps, B) rows of each
    minibatch; sizes: layer widths (D, hidden..., 1); p: the dropout probability; key: the member's
    mask key (`mask_key`).

    Activations are kept feature-major, a (width, B) block per layer, so the forward pass and the
    backward pass into a layer's input run along the minibatch's rows (`mac`); the weights'
    gradients need the output gradients row-major too (dz beside dzT)."""
    L = sizes.shape[0] - 1
    steps, B = idx.shape[0], _U(idx.shape[1])
    D, P = _U(sizes[0]), _U(theta.shape[0])
    H = _U(0)
    widest = _U(0)
    for l in range(L + 1):
        widest = max(widest, _U(sizes[l]))
        if 0 < l < L:
            H += _U(sizes[l])
    woff, boff, aoff, moff, n_act = _offsets(sizes, B)
    A = np.zeros(n_act, np.float32)      # each layer's input, then the output: (width, B) blocks
    dmask = np.zeros(n_act, np.float32)  # d(activation)/d(pre-activation): scale or 0, as A
    dz = np.zeros(B * widest, np.float32)   # the gradient at a layer's output, (B, width) row-major
    dzT = np.zeros(B * widest, np.float32)  # the same, (width, B)
    daT = np.zeros(B * widest, np.float32)  # the gradient at a layer's input, (width, B)
    grad = np.zeros(P, np.float32)
    zero = _F(0.0)
    fscale = _F(1.0 / (1.0 - p))
    b1, b2 = ADAM_BETAS
    total = 0.0
    for s in range(steps):
        for i in range(B):
            r = _U(idx[s, i])
            for k in range(D):
                A[k * B + i] = obs[r * D + k]
        # forward: each output is its bias plus the inputs' terms in input order
        for l in range(L):
            n_in, n_out = _U(sizes[l]), _U(sizes[l + 1])
            wo, bo, ai, az = woff[l], boff[l], aoff[l], aoff[l + 1]
            for j in range(n_out):
                zr = az + j * B
                for i in range(B):
                    A[zr + i] = theta[bo + j]
                mac(A, zr, B, A, ai, B, theta, wo + j, n_out, n_in)
                if l < L - 1:
                    kr = (_U(t0) + _U(s)) * B * H + moff[l] + j  # row i's counter: kr + i H
                    for i in range(B):
                        z = A[zr + i]
                        f = fscale if (z > zero) & kept(key, kr + i * H, p) else zero
                        dmask[zr + i] = f
                        A[zr + i] = z * f
        # the minibatch mean of the squared error, and its gradient at the output
        loss = 0.0
        ol = aoff[L]
        for i in range(B):
            e = A[ol + i] - act[_U(idx[s, i])]
            loss += e * e
            dz[i] = dzT[i] = _F(2.0) * e / _F(B)
        total += loss / float(B)
        # backward: db = sum dz and dW = x^T dz (rows in order), dx = dz W^T
        for l in range(L - 1, -1, -1):
            n_in, n_out = _U(sizes[l]), _U(sizes[l + 1])
            wo, bo, ai = woff[l], boff[l], aoff[l]
            for q in range(wo, bo + n_out):
                grad[q] = zero
            for i in range(B):
                for j in range(n_out):
                    grad[bo + j] += dz[i * n_out + j]
            for k in range(n_in):  # W's row k: the rows' dz (along j) times their inputs x_ik, i in order
                mac(grad, wo + k * n_out, n_out, dz, _U(0), n_out, A, ai + k * B, _U(1), B)
            if l > 0:
                for k in range(n_in):
                    for i in range(B):
                        daT[k * B + i] = zero
                    mac(daT, k * B, B, dzT, _U(0), B, theta, wo + k * n_out, _U(1), n_out)
                for k in range(n_in):
                    for i in range(B):
                        dzT[k * B + i] = daT[k * B + i] * dmask[ai + k * B + i]
                for i in range(B):
                    for k in range(n_in):
                        dz[i * n_in + k] = dzT[k * B + i]
        # Adam
        t = t0 + s + 1
        step_size = _F(lr / (1.0 - b1 ** t))
        bc2 = _F(np.sqrt(1.0 - b2 ** t))
        fb1, fb2, c1, c2, eps = _F(b1), _F(b2), _F(1.0 - b1), _F(1.0 - b2), _F(ADAM_EPS)
        for q in range(P):
            g = grad[q]
            mq = fb1 * m[q] + c1 * g
            vq = fb2 * v[q] + c2 * g * g
            m[q] = mq
            v[q] = vq
            theta[q] -= step_size * mq / (np.sqrt(vq) / bc2 + eps)
    return total / max(steps, 1)


def compile_now():
    """Compile adam_epoch for the argument types imitation.dagger passes (or read it from the cache)."""
    sizes = np.array([3, 2, 1], np.int64)
    theta = np.zeros(3 * 2 + 2 + 2 + 1, np.float32)
    adam_epoch(theta, theta.copy(), theta.copy(), 0, np.zeros(3, np.float32), np.zeros(1, np.float32),
               np.zeros((1, 1), np.int64), sizes, 1e-3, 0.5, mask_key(0))
