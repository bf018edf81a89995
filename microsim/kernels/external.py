"""What a caller driving the AVs itself (controller "external") reads before each step: every
controlled AV's local observation, exactly as the step's own controllers build it."""
import numba as nb

from controllers.observations import build_input, observe
from microsim.jit_cache import kernel
from microsim.kernels.boundaries import av_mode, place_avs
from microsim.kernels.lane_ends import interval, mandatory
from microsim.modes import RoadKind
from microsim.params import GEO, read


@kernel
def place_pending(P, st):
    """Run the end-of-warm-up AV placement now where the next step would start it (the same draws
    from the same stream), so a caller sees those AVs before that step; the step then skips it."""
    for b in range(st.x.shape[0]):
        p = read(P, b)
        if st.step[b] == int(p.warmup_steps) and av_mode(p) and not st.placed[b]:
            place_avs(p, b, st, st.order.shape[1], st.rng[b])
            st.placed[b] = True


@kernel(parallel=True)
def observe_avs(P, st, obs, raw, vid, slot, n_avs):
    """For each scenario, the AVs inside the control range in lane order (front first): policy
    input `obs` (M, D), `raw` (M, 4) = (v [m/s], leader speed [m/s], gap [m], has leader), id and
    slot, from the state before the step (the leaders the step's accelerations will use: on a road of
    segments only within the AV's stretch of its lane, and no AV that must leave an ending lane, which
    drives as a human until it has: docs/model.md section 4). Writes
    at most M per scenario and pads the rest (zeros, id and slot -1), so the buffers can be reused;
    n_avs counts them all, so a caller can tell an overflow."""
    for b in nb.prange(st.x.shape[0]):
        p = read(P, b)
        ring = int(p.road_kind) == RoadKind.RING
        x, v, order, count = st.x[b], st.v[b], st.order[b], st.count[b]
        m, M = 0, obs.shape[1]
        for l in range(order.shape[0]):
            n = count[l]
            for k in range(n):
                i = order[l, k]
                if not st.is_av[b, i]:
                    continue
                xi = x[i]
                if not (ring or (p.ctrl_start <= xi < p.ctrl_end)):
                    continue
                has = k > 0 or ring
                if k > 0:
                    j = order[l, k - 1]
                    x_l, v_l = x[j], v[j]
                elif ring:
                    j = order[l, n - 1]
                    x_l, v_l = x[j] + p.length, v[j]
                else:
                    x_l, v_l = 0.0, 0.0
                if p.geo > 0.0:
                    e = interval(P[b, GEO:], l, xi)[1]
                    if mandatory(p, xi, e):  # it must leave its ending lane: it drives as a human, uncontrolled
                        continue
                    if not x_l < e:  # the next vehicle of the lane is on a later stretch: no leader
                        has, x_l, v_l = False, 0.0, 0.0
                gap = x_l - p.veh_length - xi if has else 0.0
                if m < M:
                    o0, o1, o2 = observe(v[i], has, v_l, gap)
                    build_input(obs[b, m], o0, o1, o2, st.hist[b, i], st.hist_n[b, i])
                    raw[b, m, 0], raw[b, m, 1], raw[b, m, 2] = v[i], v_l, gap
                    raw[b, m, 3] = 1.0 if has else 0.0
                    vid[b, m], slot[b, m] = st.vid[b, i], i
                m += 1
        n_avs[b] = m
        for r in range(min(m, M), M):
            obs[b, r, :] = 0.0
            raw[b, r, :] = 0.0
            vid[b, r], slot[b, r] = -1, -1


@kernel
def set_actions(ext_a, slot, n_avs, actions):
    """Write each observed AV's action (B, M) into its slot of ext_a (B, N)."""
    for b in range(slot.shape[0]):
        for m in range(min(n_avs[b], slot.shape[1])):
            ext_a[b, slot[b, m]] = actions[b, m]
