"""Hand-built states for tests: vehicles placed exactly where a test wants them."""
import numpy as np

from microsim.params import pack
from microsim.state import empty_state, make_work
from microsim import rng


def highway_state(cfg, vehicles, seed=0):
    """Single-scenario State with `vehicles` = [(lane, x [m], v [m/s], is_av), ...]; lane lists sorted front first."""
    st = empty_state(1, cfg.road.lanes, cfg.capacity(), cfg.obs.history)
    st.rng[:] = rng.make_states([seed])
    st.next_arrival[:] = np.inf
    for lane, x, v, av in vehicles:
        st.n_free[0] -= 1
        i = st.free[0, st.n_free[0]]
        st.x[0, i], st.v[0, i], st.lane[0, i] = x, v, lane
        st.active[0, i], st.is_av[0, i] = True, av
    for lane in range(cfg.road.lanes):
        slots = [i for i in range(st.x.shape[1]) if st.active[0, i] and st.lane[0, i] == lane]
        slots.sort(key=lambda i: -st.x[0, i])
        st.order[0, lane, :len(slots)] = slots
        st.count[0, lane] = len(slots)
    return st, make_work(1, st.x.shape[1]), pack(cfg)[None]


def compute_accelerations(st, wk, P, lanes):
    """Run phase 2 (accelerations, noise drawn inside) of scenario 0 at the state's current step."""
    from controllers import policy
    from microsim.energy import COEFFS, setup_arrays
    from microsim.kernels.step import sweep
    from microsim.params import read
    from microsim.state import no_data
    p = read(P, 0)
    sweep(p, 0, int(st.step[0]), st, wk, lanes, st.rng[0], policy.empty(), no_data(1), setup_arrays()[0], COEFFS,
          True, False)
    return p
