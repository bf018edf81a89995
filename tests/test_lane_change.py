"""MOBIL properties (docs/model.md section 3) on hand-built and random states."""
import numpy as np
from hypothesis import given, strategies as st_

from builders import compute_accelerations, highway_state
from controllers.idm import idm_accel
from microsim import scenarios
from microsim.kernels.lane_change import best_change, mobil, propose
from microsim.kernels.lanes import insertion_index
from microsim.params import pack, read
from microsim.rng import LOOK, step_word


def _cfg(**ov):
    base = {"road.lanes": 3, "idm.noise": 0.0, "lane_change.frequency": 100.0, "lane_change.keep_right_bias": 0.0}
    base.update(ov)
    return scenarios.get("i210", base)


def _proposals(cfg, vehicles):
    st, wk, P = highway_state(cfg, vehicles)
    p = compute_accelerations(st, wk, P, cfg.road.lanes)
    n = propose(p, st.x[0], st.v[0], wk.free_term[0], wk.cap[0], wk.a_cmd[0], st.is_av[0], st.order[0], st.count[0],
                st.vseed[0], step_word(st.step[0], LOOK), cfg.road.lanes, wk.prop[0], wk.prop_tl[0], wk.prop_j[0], wk.prop_nf[0], wk.prop_a[0],
                wk.prop_raw[0], wk.lc_rows[0], wk.lc_x[0])
    return [(int(wk.prop[0, m]), int(wk.prop_tl[0, m])) for m in range(n)], st


def test_no_incentive_when_all_lanes_are_equal():
    cfg = _cfg()
    veh = [(lane, 700.0 + 20.0 * k, 8.0 + 0.1 * k, False) for lane in range(3) for k in range(10)]
    props, _ = _proposals(cfg, veh)
    assert props == []


def test_keep_right_bias_moves_drivers_right_when_lanes_are_equal():
    cfg = _cfg(**{"lane_change.keep_right_bias": 0.3})
    # equal sparse lanes, staggered so that a landing spot is free
    veh = [(lane, 700.0 + 200.0 * k + 100.0 * (lane % 2), 10.0, False) for lane in range(3) for k in range(5)]
    props, st = _proposals(cfg, veh)
    assert props
    for i, tl in props:
        assert tl == st.lane[0, i] - 1, "with a keep-right bias, equal lanes only ever pull to the right"


def test_slow_leader_makes_a_driver_change_to_a_free_lane():
    cfg = _cfg()
    # lane 0: driver at 800 m behind a crawling leader; lane 1 empty
    veh = [(0, 800.0, 15.0, False), (0, 820.0, 2.0, False)]
    props, st = _proposals(cfg, veh)
    i_driver = [i for i in range(st.x.shape[1]) if st.active[0, i] and st.x[0, i] == 800.0][0]
    assert (i_driver, 1) in props


def _politeness_case(p_polite):
    cfg = _cfg(**{"lane_change.politeness": p_polite, "lane_change.threshold": 0.1})
    # changer in lane 0 mildly hindered; lane 1 has a fast follower close behind the landing spot
    veh = [(0, 800.0, 12.0, False), (0, 840.0, 10.0, False),
           (1, 770.0, 15.0, False), (1, 950.0, 15.0, False)]
    props, st = _proposals(cfg, veh)
    i_changer = [i for i in range(st.x.shape[1]) if st.active[0, i] and st.x[0, i] == 800.0][0]
    return (i_changer, 1) in props


def test_politeness_holds_back_a_change_that_hurts_the_new_follower():
    assert _politeness_case(0.0), "a selfish driver takes the gain"
    assert not _politeness_case(1.0), "a polite driver weighs the new follower's braking"


@given(
    xi=st_.floats(0.0, 200.0), vi=st_.floats(0.0, 30.0),
    dl=st_.floats(-10.0, 80.0), vl=st_.floats(0.0, 30.0),
    df=st_.floats(-10.0, 80.0), vf=st_.floats(0.0, 30.0),
    a_c=st_.floats(-4.5, 2.6), d_of=st_.floats(-5.0, 5.0), left=st_.booleans(),
)
def test_no_change_violates_the_safety_criterion(xi, vi, dl, vl, df, vf, a_c, d_of, left):
    cfg = _cfg()
    p = read(pack(cfg)[None], 0)
    x_nl, x_nf = xi + dl, xi - df
    free_nf = 1.3 * (1 - (vf / 30.0) ** 4)
    a_new = idm_accel(vi, vl, x_nl - 5.0 - xi, 30.0, 1.0, 1.3, 2.0, 4.0, 2.0)
    a_new = min(max(a_new, -4.5), 2.6)
    margin = mobil(p, a_c, a_new, d_of, left, True, x_nl, vl, xi, vi, True, x_nf, vf, free_nf, np.inf, np.nan)
    if margin > -np.inf:
        assert x_nl - 5.0 - xi > 0.0 and xi - 5.0 - x_nf > 0.0, "gaps must be positive"
        a_nf_new = min(max(idm_accel(vf, vi, xi - 5.0 - x_nf, 30.0, 1.0, 1.3, 2.0, 4.0, 2.0), -4.5), 2.6)
        assert a_nf_new >= -cfg.lane_change.safe_decel - 1e-12
        assert a_new >= -cfg.lane_change.safe_decel - 1e-12


def _every_candidate(p, st, wk, lanes):
    """Proposals by evaluating every human's both sides exactly (`best_change` without propose's
    filter), insertion indices by binary search: what propose must reproduce bit for bit."""
    x, order, count = st.x[0], st.order[0], st.count[0]
    out = []
    for l in range(lanes):
        for k in range(count[l]):
            i = order[l, k]
            if st.is_av[0, i]:
                continue
            j_r = insertion_index(order[l - 1], count[l - 1], x, x[i]) if l > 0 else 0
            j_l = insertion_index(order[l + 1], count[l + 1], x, x[i]) if l + 1 < lanes else 0
            tl, j, nf, a_new, raw = best_change(p, x, st.v[0], wk.free_term[0], wk.cap[0], wk.a_cmd[0], st.is_av[0],
                                                 order, count, lanes, l, k, j_r, j_l, False)
            if tl >= 0:
                out.append((int(i), int(tl), int(j), int(nf), float(a_new), float(raw)))
    return out


@given(seed=st_.integers(0, 2**31 - 1), n=st_.integers(0, 60), av_share=st_.sampled_from([0.0, 0.2]),
       polite=st_.sampled_from([0.0, 0.2, 1.0]))
def test_the_filter_drops_no_change(seed, n, av_share, polite):
    """propose lists, filters with bounds and evaluates only the hopeful: it must propose exactly what
    evaluating every human would, on dense random roads (ties in x across lanes included)."""
    lanes = 4
    cfg = _cfg(**{"road.lanes": lanes, "lane_change.politeness": polite, "lane_change.keep_right_bias": 0.2})
    g = np.random.default_rng(seed)
    xs = np.round(g.uniform(600.0, 900.0, n), 0)  # whole metres: equal positions in neighbour lanes happen
    veh = [(int(g.integers(lanes)), float(xk), float(g.uniform(0.0, 30.0)), bool(g.random() < av_share)) for xk in xs]
    seen = set()
    veh = [t for t in veh if (t[0], t[1]) not in seen and not seen.add((t[0], t[1]))]
    st, wk, P = highway_state(cfg, veh)
    p = compute_accelerations(st, wk, P, lanes)
    expected = _every_candidate(p, st, wk, lanes)
    m = propose(p, st.x[0], st.v[0], wk.free_term[0], wk.cap[0], wk.a_cmd[0], st.is_av[0], st.order[0], st.count[0],
                st.vseed[0], step_word(st.step[0], LOOK), lanes, wk.prop[0], wk.prop_tl[0], wk.prop_j[0], wk.prop_nf[0], wk.prop_a[0], wk.prop_raw[0],
                wk.lc_rows[0], wk.lc_x[0])
    got = [(int(wk.prop[0, q]), int(wk.prop_tl[0, q]), int(wk.prop_j[0, q]), int(wk.prop_nf[0, q]),
            float(wk.prop_a[0, q]), float(wk.prop_raw[0, q])) for q in range(m)]
    assert got == expected
