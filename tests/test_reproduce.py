"""`imitation reproduce --quick`: a tiny version of every step, end to end, and resumable."""
import json
import time

from imitation.plan import METHODS
from imitation.reproduce import reproduce


def test_quick_reproduction_end_to_end_and_resume(tmp_path):
    out = tmp_path / "rq"
    s = reproduce(out, quick=True, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    for m in METHODS:
        for k in ("mpg", "accel_abs_mean", "outflow_vph_per_lane", "mpg_seed_std"):
            assert k in summary["methods"][m], (m, k)
    assert summary["methods"]["imitated_history"]["seeds"] == 2
    assert set(summary["robustness"]) == {"penetration", "human_a", "lane_change_frequency"}
    report = (out / "REPRODUCTION.md").read_text()
    assert "Claim by claim" in report and "QUICK" in report
    for f in ("fig1_timespace_baseline.png", "fig3_gap_recovery.png", "fig4_mpg.png", "fig6_penetration.png"):
        assert (out / "figures" / f).stat().st_size > 5_000, f
    assert s["ablation"]["imitated_no_gap_recovery"]["av_gap_mean_m"] > 0
    # a second run finds every part done and only redraws the report
    t0 = time.perf_counter()
    again = reproduce(out, quick=True, progress=False)
    assert time.perf_counter() - t0 < 0.5 * s["timings_s"]["total"] + 5
    assert again["methods"] == s["methods"]
