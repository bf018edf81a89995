"""Fixed AV slots: each controlled AV keeps one of a scenario's max_avs observation rows from the
step it enters the control range to the step it leaves, so row m means one vehicle at a time."""
import numpy as np

from microsim.jit_cache import kernel


@kernel
def arrange(held, by_state_slot, obs, vid, slot, n, high, obs_out, mask_out, vid_out, slot_out, row_of):
    """Place the AVs of a view (microsim.external.AVView fields obs, vid, slot, n; in view order)
    into their rows. held (B, M): the vehicle id in each row after the last call, -1 = free, updated;
    by_state_slot (B, N): the row last given to the vehicle in each state slot (checked against
    held, since slots are reused). Writes obs_out (B, M, D) float32 clipped to [0, high] (only a
    gap's rounding can leave it), mask_out, vid_out and slot_out (the state slot; -1 in free rows)
    and row_of (B, M): each view entry's row."""
    B, M = held.shape
    seen = np.zeros(M, np.bool_)
    for b in range(B):
        m = min(n[b], M)
        seen[:] = False
        for q in range(m):
            j = by_state_slot[b, slot[b, q]]
            if j >= 0 and held[b, j] == vid[b, q]:
                seen[j] = True
                row_of[b, q] = j
            else:
                row_of[b, q] = -1
        for j in range(M):
            if not seen[j]:
                held[b, j] = -1  # its AV left the control range (or the episode restarted)
        free = 0
        for q in range(m):
            if row_of[b, q] < 0:
                while held[b, free] >= 0:
                    free += 1
                held[b, free] = vid[b, q]
                by_state_slot[b, slot[b, q]] = free
                row_of[b, q] = free
        for j in range(M):
            if held[b, j] < 0:  # a free row; the held ones are written below, each row once
                mask_out[b, j] = False
                vid_out[b, j] = -1
                slot_out[b, j] = -1
                for d in range(obs_out.shape[2]):
                    obs_out[b, j, d] = 0.0
        for q in range(m):
            j = row_of[b, q]
            mask_out[b, j] = True
            vid_out[b, j] = vid[b, q]
            slot_out[b, j] = slot[b, q]
            for d in range(obs_out.shape[2]):
                obs_out[b, j, d] = min(max(obs[b, q, d], 0.0), high[d])
        for q in range(m, M):
            row_of[b, q] = 0


@kernel
def gather_actions(actions, row_of, n, out):
    """out (B, M) in view order: each view entry's action from its row of `actions` (B, M)."""
    for b in range(actions.shape[0]):
        for q in range(min(n[b], actions.shape[1])):
            out[b, q] = actions[b, row_of[b, q]]
