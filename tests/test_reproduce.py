"""The study: its plan is dotted overrides that change just what they name; `imitation reproduce
--quick`, a tiny version of every step, end to end, and resumable."""
import json

import pytest

from imitation.plan import (DIAGNOSTICS, METHODS, STUDY_CELL, SWEEPS, VARIANTS, Plan, diagnostic_overrides,
                            sweep_cells)
from imitation.reproduce import reproduce
from imitation.study import Study
from microsim import scenarios
from microsim.io import write_json
from microsim.overrides import apply_overrides, flatten, to_dict


def test_the_plan_changes_only_what_it_names():
    base = scenarios.get("i210", dict(Plan().eval_overrides))
    changes = [STUDY_CELL.overrides(), *VARIANTS.values(), *(ov for n in SWEEPS for _, _, ov in sweep_cells(n)),
               *(diagnostic_overrides(n, base.sim.horizon) for n in DIAGNOSTICS)]
    before = flatten(to_dict(base))
    for ov in changes:
        after = flatten(to_dict(apply_overrides(base, ov)))
        assert {k for k in after if after[k] != before[k]} <= set(ov), ov
        assert all(after[k] == v for k, v in ov.items()), ov
    assert [(x, u) for x, u, _ in sweep_cells("human_a")] == [(a, STUDY_CELL.end_speed) for a in SWEEPS["human_a"][1]]
    # the rollouts' window, and at most half the evaluations' (a quick plan's)
    assert diagnostic_overrides("window_600", base.sim.horizon) == {"sim.horizon": 600.0}
    assert diagnostic_overrides("window_600", 120.0) == {"sim.horizon": 60.0}


@pytest.mark.slow  # make test-fast skips this one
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
    # where the time went: every part's wall time, and the training workers' split
    t = json.loads((out / "timings.json").read_text())
    assert all(t[k] > 0 for k in ("warmups", "train", "grid", "ablation", "robustness", "diagnostics", "figures"))
    assert t["total"] == pytest.approx(sum(t[k] for k in ("warmups", "train", "grid", "ablation", "robustness",
                                                          "diagnostics", "figures")))
    assert t["train_worker_s"]["rollouts"] > 0 and t["train_worker_s"]["minibatch_steps"] > 0
    # the diagnostics ran on the training processes as they finished, with the numbers they give here
    assert t["diagnostics_worker_s"] > 0
    study = Study(tmp_path / "diagnostics_here", Plan.quick(), progress=False)
    try:
        here = study.diagnostics()  # on processes of its own (the local study's PoolEngine)
    finally:
        study.close()
    write_json(tmp_path / "here.json", here)  # as the study writes them (a NaN becomes null)
    assert (out / "diagnostics" / "diagnostics.json").read_text() == (tmp_path / "here.json").read_text()
    # a second run finds every part done and only redraws the report: no part's file is rewritten,
    # and timings.json, which a part adds its wall time to only when it runs, is unchanged
    parts = [out / n / f"{n}.json" for n in ("grid", "ablation", "robustness", "diagnostics")]
    parts += sorted((out / "train").glob("*/policy.npz")) + sorted((out / "train").glob("*/data/chunk_*.npz"))
    assert len(parts) > 4 + 2 * 3
    before = {p: p.stat().st_mtime_ns for p in parts}
    timings = (out / "timings.json").read_text()
    again = reproduce(out, quick=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in parts} == before
    assert (out / "timings.json").read_text() == timings
    assert again["methods"] == s["methods"]
