"""Per-lane ordered slot lists (front first) and their maintenance."""
from microsim.jit_cache import kernel


@kernel
def insertion_index(order_l, n, x, xq):
    """Number of vehicles in a lane list strictly ahead of position xq (binary search)."""
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) >> 1
        if x[order_l[mid]] > xq:
            lo = mid + 1
        else:
            hi = mid
    return lo


@kernel
def drop_front(order_l, n, m):
    """Remove the first m entries of a lane list; returns the new count."""
    for k in range(n - m):
        order_l[k] = order_l[k + m]
    return n - m


@kernel
def rebuild_lane(order_l, n, lane_id, lane, x, inc, n_inc, tmp):
    """Keep the entries still in lane `lane_id`, merge the incoming ones (any order), return the count."""
    # incoming are few: insertion sort them front first
    for p in range(1, n_inc):
        s = inc[p]
        q = p - 1
        while q >= 0 and x[inc[q]] < x[s]:
            inc[q + 1] = inc[q]
            q -= 1
        inc[q + 1] = s
    k, m, out = 0, 0, 0
    while k < n or m < n_inc:
        if k < n and lane[order_l[k]] != lane_id:
            k += 1
            continue
        if m < n_inc and (k >= n or x[inc[m]] > x[order_l[k]]):
            tmp[out] = inc[m]
            m += 1
        else:
            tmp[out] = order_l[k]
            k += 1
        out += 1
    for q in range(out):
        order_l[q] = tmp[q]
    return out
