"""The paper's claims as data, each with its own named tolerance, and the verdict on ours.

A claim holds the paper's value, how ours is measured from the study's summary (by the paper's
metric definitions, which the verdict judges, and by our own; docs/model.md section 7), the
tolerance within which it holds, the test that applies it, and the formats of its report cells.
"""
from functools import partial
from typing import Callable, NamedTuple

from imitation.plan import PENETRATIONS
from microsim.output.table import relative_change

PAPER = {  # docs/model.md section 7, grid averages
    ("baseline", "mpg"): 29.6, ("expert", "mpg"): 34.5, ("imitated_history", "mpg"): 34.4,
    ("baseline", "accel_abs_mean"): 0.604, ("expert", "accel_abs_mean"): 0.242,
    ("imitated_history", "accel_abs_mean"): 0.240, ("imitated_current", "accel_abs_mean"): 0.278,
}
# the paper's metric definitions, which its numbers are compared against (docs/model.md section 7)
PAPER_DEFINITION = {"mpg": ("mpg_segments", "mpg_segments_paper_code"), "accel_abs_mean": ("accel_abs_mean_paper",)}

# When a claim holds: each claim's tolerance.
GRID_AVERAGE_TOL = 0.10          # [-] fraction of the paper's value a grid average may be off by
GAIN_FACTOR = 2.0                # [-] factor an mpg gain (of the paper's sign) may be off by, either way
ACCEL_CHANGE_TOL = 10.0          # [percentage points] an |accel| change vs baseline may be off the paper's by
THROUGHPUT_CHANGE = (-5.0, 0.5)  # [%] the outflow changes vs baseline that count as the paper's small loss
HISTORY_MARGIN = 1.0             # [seed std] history's |accel| below current-only's by more than this x the larger std
GAP_MEAN_FACTOR = 1.5            # [-] large gaps: the mean AV gap without gap recovery over this x with it,
GAP_SHARE_POINTS = 5.0           # [percentage points] or its share of AV gaps over 50 m higher by more than this
CELLS_LOST = 0                   # [cells] robustness: sweep cells (values) imitated may lose to the baseline


class Ours(NamedTuple):
    """Our values for a claim: by the paper's metric definitions (what the verdict judges) and by
    our own (None where the two are the same)."""
    paper_def: tuple
    own: tuple = None


class Claim(NamedTuple):
    """One claim of the paper and how it is checked."""
    name: str          # what the paper claims, the report's row label
    paper: tuple       # the paper's numbers (none where it states the claim in words)
    ours: Callable     # summary -> Ours, or None where the summary lacks the data
    tolerance: object  # one of the named tolerances above
    test: Callable     # (Ours.paper_def, paper, tolerance) -> the verdict, "holds ..." or "differs ..."
    cells: tuple       # format templates of the paper's numbers, ours by its definitions, ours by ours (None: same)


def verdict(claim, ours):
    """'holds (...)' or 'differs...': the claim's test of ours by the paper's definitions, within its tolerance."""
    return claim.test(ours.paper_def, claim.paper, claim.tolerance)


# ---- the tests -----------------------------------------------------------------------------

def _near(values, paper, tol):
    (p,) = paper
    ok = any(abs(v - p) <= tol * abs(p) for v in values)
    return f"holds (within {100 * tol:g} %)" if ok else "differs"


def _same_sign_within(values, paper, factor):
    (p,) = paper
    ok = any(v > 0 and 1 / factor < v / p < factor for v in values)
    return f"holds (same sign, within a factor {factor:g})" if ok else "differs"


def _within_points(values, paper, tol):
    (d,), (p,) = values, paper
    return f"holds (within {tol:g} points)" if abs(d - p) <= tol else "differs"


def _small_loss(values, paper, bounds):
    (d,), (lo, hi) = values, bounds
    return f"holds (a small loss, under {-lo:g} %)" if lo <= d <= hi else "differs"


def _beats_spread(values, paper, spreads):
    hist, hist_std, cur, cur_std = values
    spread = spreads * max(hist_std, cur_std)
    margin = cur - hist
    if margin > spread:
        return "holds"
    return "differs: no difference beyond the seed spread" if margin > -spread else "differs: reversed"


def _large_gaps(values, paper, tol):
    ng_mean, ng_share, fa_mean, fa_share = values
    factor, points = tol
    return ("holds" if ng_mean > factor * fa_mean or ng_share > fa_share + points
            else "differs: no large gaps form without gap recovery")


def _all_won(values, paper, lost):
    won, n = values
    return "holds" if n - won <= lost else "differs"


# ---- how ours is measured from the summary --------------------------------------------------

def _grid_average(method, key, s):
    M = s["methods"][method]
    own = (M["mpg"], M["mpg_paper_code"]) if key == "mpg" else (M[key],)
    return Ours(tuple(M[d] for d in PAPER_DEFINITION[key]), own)


def _vs_baseline(method, key, s):
    """Change against the baseline [%] by the paper's definitions of key, and by ours where they differ."""
    M, b = s["methods"][method], s["methods"]["baseline"]
    change = lambda k: relative_change(M[k], b[k])
    defs = PAPER_DEFINITION.get(key)
    return Ours(tuple(change(d) for d in defs), (change(key),)) if defs else Ours((change(key),))


def _history_vs_current(s):
    hist, cur = s["methods"]["imitated_history"], s["methods"]["imitated_current"]
    k = "accel_abs_mean_paper"
    return Ours((hist[k], hist[k + "_seed_std"], cur[k], cur[k + "_seed_std"]),
                (hist["accel_abs_mean"], cur["accel_abs_mean"]))


def _gaps_without_recovery(s):
    """Mean AV gap [m] and share of AV gaps over 50 m [%], without gap recovery and with (the final approach)."""
    ab = s["ablation"]
    ng, fa = ab.get("imitated_no_gap_recovery", {}), ab.get("imitated_history", {})
    if ng.get("av_gap_mean_m") is None or fa.get("av_gap_mean_m") is None:
        return None
    return Ours((ng["av_gap_mean_m"], 100 * ng["av_gap_share_over_50m"],
                 fa["av_gap_mean_m"], 100 * fa["av_gap_share_over_50m"]))


def _cells_won(sweep, s):
    """(cells won, cells) of imitated_history against the baseline in a robustness sweep."""
    tab = s["robustness"][sweep]
    pairs = list(zip(tab["imitated_history"], tab["baseline"]))
    won = lambda d: sum(r[d] > b[d] for r, b in pairs)
    return Ours((won("mpg_segments"), len(pairs)), (won("mpg"), len(pairs)))


def _joined(template, n):
    return " / ".join([template] * n)


CLAIMS = (
    *(Claim(f"{m} {k}", (paper,), partial(_grid_average, m, k), GRID_AVERAGE_TOL, _near,
            ("{:g}", _joined("{:.3f}", len(PAPER_DEFINITION[k])), _joined("{:.3f}", 2 if k == "mpg" else 1)))
      for (m, k), paper in PAPER.items()),
    *(Claim(f"{m} mpg gain vs baseline [%]", (gain,), partial(_vs_baseline, m, "mpg"), GAIN_FACTOR, _same_sign_within,
            ("{:+.1f}", _joined("{:+.1f}", 2), "{:+.1f}"))
      for m, gain in (("expert", 16.6), ("imitated_history", 16.2))),
    *(Claim(f"{m} abs accel vs baseline [%]", (drop,), partial(_vs_baseline, m, "accel_abs_mean"), ACCEL_CHANGE_TOL,
            _within_points, ("{:+.1f}", "{:+.1f}", "{:+.1f}"))
      for m, drop in (("expert", -59.9), ("imitated_history", -60.3), ("imitated_current", -54.0))),
    *(Claim(f"{m} throughput vs baseline [%]", (-2.0,), partial(_vs_baseline, m, "outflow_vph_per_lane"),
            THROUGHPUT_CHANGE, _small_loss, ("about {:g}", "{:+.1f}", None))
      for m in ("expert", "imitated_history")),
    Claim("history beats current step only (abs accel)",
          (PAPER[("imitated_history", "accel_abs_mean")], PAPER[("imitated_current", "accel_abs_mean")]),
          _history_vs_current, HISTORY_MARGIN, _beats_spread,
          ("{:.3f} < {:.3f}", "{:.3f} ± {:.3f} vs {:.3f} ± {:.3f}", "{:.3f} vs {:.3f}")),
    Claim("no gap recovery forms large gaps (mean AV gap [m], share > 50 m)", (), _gaps_without_recovery,
          (GAP_MEAN_FACTOR, GAP_SHARE_POINTS), _large_gaps,
          ("qualitative (Figure 5a)", "{:.1f} ({:.1f} %) vs {:.1f} ({:.1f} %)", None)),
    *(Claim(f"imitated beats baseline {label}", (), partial(_cells_won, sweep), CELLS_LOST, _all_won,
            ("all", "{}/{}", "{}/{}"))
      for sweep, label in (("penetration", f"at {100 * min(PENETRATIONS):g}-{100 * max(PENETRATIONS):g} % penetration "
                                           "(cells won)"),
                           ("human_a", "across the humans' a (values won)"),
                           ("lane_change_frequency", "across lane-change frequency (values won)"))),
)
