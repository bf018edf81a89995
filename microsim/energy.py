"""Fuel-rate polynomial fits (Autonomie, as used by Flow/CIRCLES), docs/model.md section 7.

    f = C0 + C1 v + C2 v^2 + C3 v^3 + p0 a + p1 a v + p2 a v^2 + q0 a+^2 + q1 a+^2 v   [g/s]

followed by a model-specific floor. Road grade is 0 on every road of this project, so the
grade terms of the v2 fit (z0, z1) vanish and are listed for completeness only.
"""
import numpy as np

from microsim.jit_cache import kernel

MODELS = ("rav4_2019_v1", "rav4_2019_v2", "midsize_sedan_v1")
RAV4_V1, RAV4_V2, MIDSIZE_SEDAN_V1 = 0, 1, 2

# columns: C0 C1 C2 C3 p0 p1 p2 q0 q1 beta0 floor_speed  (floor applies when v <= floor_speed [m/s])
COEFFS = np.array([
    [0.2451048741649357, 0.0038917402957447927, 0.0, 3.300502213720286e-05,
     0.014702037699569862, 0.05120281741913924, 0.0018737840688257043, 0.0, 0.018538661491841867,
     0.19446296304000468, np.inf],
    [0.14631964767035743, 0.012179045946260292, 0.0, 2.7432588728174234e-05,
     0.04553801347643801, 0.047436831067050676, 0.0018022443124799303, 0.0, 0.02609037187916979,
     0.013111753095302022, 5.98],
    [0.26765108208781063, 0.012474568173697364, 0.0, 2.863176152397707e-05,
     0.024237042640865628, 0.06237034371868556, 0.0019643226534758955, 0.0, 0.01889090942571041,
     0.0, np.inf],
])
RAV4_V2_GRADE = (1.4940081773441736, 1.2718495543500672)  # z0 [g/s per grade], z1 [g/s per grade per m/s]; grade = 0 here

GASOLINE_GAL_PER_H_PER_G_S = 1.268  # gallons per hour for 1 g/s of fuel, gasoline (CIRCLES pipeline)
DIESEL_GAL_PER_H_PER_G_S = 1.119    # the factor of the authors' v1 code
METERS_PER_MILE = 1609.344

# Fleet set-ups: (human model, AV model, gallons-per-hour factor)
SETUPS = {
    "rav4": (RAV4_V2, RAV4_V2, GASOLINE_GAL_PER_H_PER_G_S),
    "paper-code": (MIDSIZE_SEDAN_V1, RAV4_V1, DIESEL_GAL_PER_H_PER_G_S),
}
SETUP_NAMES = tuple(SETUPS)


def setup_arrays():
    """(models (S, 2) int64 [human, AV], gallons-per-gram factors (S,) [gal/g]) in SETUP_NAMES order."""
    models = np.array([SETUPS[n][:2] for n in SETUP_NAMES], np.int64)
    gal_per_g = np.array([SETUPS[n][2] / 3600.0 for n in SETUP_NAMES])
    return models, gal_per_g


@kernel
def fuel_rate_kernel(c, v, a):
    """Fuel rate [g/s] of one coefficient row c (array or coeff_tuple) at speed v [m/s] and acceleration a [m/s^2]."""
    ap = max(a, 0.0)
    f = (c[0] + v * (c[1] + v * (c[2] + v * c[3]))
         + a * (c[4] + v * (c[5] + v * c[6]))
         + ap * ap * (c[7] + c[8] * v))
    floor = c[9] if v <= c[10] else 0.0
    return max(f, floor)


@kernel
def coeff_tuple(coeffs, model):
    """One model's coefficient row as a tuple of scalars: a loop then keeps them in registers,
    where loads from an array would be repeated for every vehicle."""
    r = coeffs[model]
    return (r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10])


@kernel
def fuel_rates(c1_human, c1_av, c2_human, c2_av, v, a, is_av, n, out1, out2):
    """out1[k], out2[k] = fuel rates [g/s] of the first n vehicle-steps of (v, a) under the two
    fuel set-ups: humans under c1_human and c2_human, AVs (is_av[k]) under c1_av and c2_av
    (coeff_tuples). The humans' loop has no reduction and no choice of coefficients in it, so
    LLVM vectorises it; the AVs are then redone, found one by one (`next_av`): a loop over all
    n with `if is_av[k]` in it is vectorised too, both set-ups' polynomials worked out for every
    vehicle under a mask, so that every vehicle paid for the AVs even on a road with none (the
    figures: docs/performance-log.md; the pass now: benchmarks/RESULTS.md, `benchmarks.lane_passes`)."""
    for k in range(n):
        out1[k] = fuel_rate_kernel(c1_human, v[k], a[k])
        out2[k] = fuel_rate_kernel(c2_human, v[k], a[k])
    left = 0
    for k in range(n):
        left += is_av[k] != 0  # vectorised: a run with no AV skips the search
    k = 0
    while left > 0:
        k = next_av(is_av, k, n)
        out1[k] = fuel_rate_kernel(c1_av, v[k], a[k])
        out2[k] = fuel_rate_kernel(c2_av, v[k], a[k])
        k += 1
        left -= 1


@kernel
def next_av(is_av, k, n):
    """The first k' >= k with is_av[k'], or n: an early-exit loop, which LLVM leaves scalar."""
    while k < n and not is_av[k]:
        k += 1
    return k


@kernel
def _fuel_rate_array(c, v, a, out):
    for i in range(v.size):
        out[i] = fuel_rate_kernel(c, v[i], a[i])


def fuel_rate(model, v, a):
    """Fuel rate in grams per second.

    Parameters
    ----------
    model : str   one of "rav4_2019_v1", "rav4_2019_v2", "midsize_sedan_v1"
    v : float or array  speed [m/s]
    a : float or array  acceleration [m/s^2]
    """
    if model not in MODELS:
        raise ValueError(f"model={model!r} is not known; choose one of {', '.join(MODELS)}")
    c = COEFFS[MODELS.index(model)]
    vb, ab = np.broadcast_arrays(np.asarray(v, np.float64), np.asarray(a, np.float64))
    out = np.empty(vb.shape)
    _fuel_rate_array(c, np.ascontiguousarray(vb).ravel(), np.ascontiguousarray(ab).ravel(), out.reshape(-1))
    return float(out) if out.ndim == 0 else out


def gallons(grams, setup="rav4"):
    """Gallons of fuel for `grams` burnt, with the set-up's conversion factor."""
    return grams * SETUPS[setup][2] / 3600.0


def mpg(distance_m, grams, setup="rav4"):
    """Miles per gallon for a distance [m] and fuel mass [g]."""
    gal = gallons(grams, setup)
    return (distance_m / METERS_PER_MILE) / gal if gal > 0 else float("nan")
