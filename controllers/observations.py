"""The local observation of one AV (docs/model.md section 6), shared by the expert's labels and
the learned policy's inputs, so the two can never see different things.

    o = (v / 10, v_lead / 10, min(h, 100) / 100),  no leader: v_lead = 10 m/s, h = 100 m

With history, the input is the current observation followed by the last N observations
sampled every `every` steps (most recent first), zero-padded while the history is short:
dimension 3 * (N + 1).
"""
from controllers.kernel import kernel

OBS_DIM = 3               # [-]
SPEED_SCALE = 10.0        # [m/s]
GAP_CAP = 100.0           # [m]
NO_LEADER_SPEED = 10.0    # [m/s]
NO_LEADER_GAP = 100.0     # [m]


def input_dim(history):
    """Length of the policy input for N = history past observations."""
    return OBS_DIM * (history + 1)


@kernel
def observe(v, has_leader, v_lead, gap):
    """The scaled local observation (v, v_lead, h)."""
    if not has_leader:
        v_lead, gap = NO_LEADER_SPEED, NO_LEADER_GAP
    return v / SPEED_SCALE, v_lead / SPEED_SCALE, min(gap, GAP_CAP) / GAP_CAP


@kernel
def build_input(out, o0, o1, o2, hist, n_pushed):
    """Write [current, past_1 .. past_N] into out; hist is the (N, 3) ring of pushed samples,
    n_pushed how many were ever pushed (sample k lives at row k % N)."""
    out[0], out[1], out[2] = o0, o1, o2
    n_hist = hist.shape[0]
    for m in range(n_hist):
        base = OBS_DIM * (m + 1)
        if m < n_pushed:
            row = (n_pushed - 1 - m) % n_hist
            out[base], out[base + 1], out[base + 2] = hist[row, 0], hist[row, 1], hist[row, 2]
        else:
            out[base], out[base + 1], out[base + 2] = 0.0, 0.0, 0.0


@kernel
def push(hist, n_pushed, o0, o1, o2):
    """Append one observation to the ring; returns the new push count."""
    n_hist = hist.shape[0]
    if n_hist == 0:
        return n_pushed
    row = n_pushed % n_hist
    hist[row, 0], hist[row, 1], hist[row, 2] = o0, o1, o2
    return n_pushed + 1
