"""Hand-built states for tests: vehicles placed exactly where a test wants them."""
import numpy as np

from microsim.params import pack
from microsim.kernels.work import make_work
from microsim.state import empty_state
from microsim import rng


def place(st, b, vehicles, slots, free=None):
    """Put vehicles [(lane, x [m], v [m/s], is_av, a [m/s^2]), ...] into scenario b of an empty State whose
    stream is set, the k-th (vehicle id k) into slot slots[k]; lane lists sorted front first (ties in placement order); the free
    stack becomes `free` (bottom first), by default the slots left over, in the order given."""
    for k, (lane, x, v, av, a) in enumerate(vehicles):
        i = slots[k]
        st.x[b, i], st.v[b, i], st.a[b, i], st.lane[b, i] = x, v, a, lane
        st.active[b, i], st.is_av[b, i] = True, av
        st.vid[b, i], st.vseed[b, i] = k, rng.vehicle_seed(st.rng[b, 0], k)  # under the stream already set
    for lane in range(st.order.shape[1]):
        in_lane = sorted((k for k, veh in enumerate(vehicles) if veh[0] == lane), key=lambda k: -vehicles[k][1])
        st.order[b, lane, :len(in_lane)] = [slots[k] for k in in_lane]
        st.count[b, lane] = len(in_lane)
    rest = list(slots[len(vehicles):]) if free is None else list(free)
    st.free[b, :len(rest)] = rest
    st.n_free[b] = len(rest)


def highway_state(cfg, vehicles, seed=0):
    """(State, Work, P) of one scenario with `vehicles` = [(lane, x [m], v [m/s], is_av), ...], each
    taking the top of the free stack in turn, as an insertion would; no arrivals."""
    st = empty_state(1, cfg.road.lanes, cfg.capacity(), cfg.obs.history)
    st.rng[:] = rng.make_states([seed])
    st.next_arrival[:] = np.inf
    stack = [int(i) for i in st.free[0, :st.n_free[0]]]
    n = len(vehicles)
    place(st, 0, [(lane, x, v, av, 0.0) for lane, x, v, av in vehicles], stack[::-1], free=stack[:len(stack) - n])
    return st, make_work(1, st.order.shape[1], st.x.shape[1]), pack(cfg)[None]


def crafted_state(cfg, lanes, capacity=None, rng_seed=0, perm_seed=0):
    """One scenario from explicit vehicles, lanes[l] = [(x, v, is_av), ...], in shuffled slots; arrivals
    due at once when the config has an inflow."""
    N = capacity or cfg.capacity()
    st = empty_state(1, cfg.road.lanes, N)
    st.rng[:] = rng.make_states([rng_seed])
    perm = [int(s) for s in np.random.default_rng(perm_seed).permutation(N)]
    vehicles = [(l, x, v, av, 0.0) for l, vehs in enumerate(lanes) for x, v, av in sorted(vehs, key=lambda t: -t[0])]
    place(st, 0, vehicles, perm)
    st.next_arrival[0] = np.inf if cfg.inflow.rate <= 0 else 0.0
    return st


def compute_accelerations(st, wk, P, lanes):
    """Run phase 2 (accelerations, noise drawn inside) of scenario 0 at the state's current step."""
    from controllers import policy
    from microsim.energy import COEFFS, setup_arrays
    from microsim.kernels.step import advance_lanes
    from microsim.params import GEO, read
    from microsim.state import no_data
    p = read(P, 0)
    advance_lanes(p, P[0, GEO:], 0, int(st.step[0]), st, wk, lanes, policy.empty(), no_data(1),
                  setup_arrays()[0], COEFFS, True, False, 1)
    return p
