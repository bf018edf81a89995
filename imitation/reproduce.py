"""One command for the whole study: every figure and table of the paper, and REPRODUCTION.md.

Parts, each kept on disk and skipped when done, so a killed run continues where it stopped
(DAgger runs resume from their own checkpoints):

    train/       DAgger for imitated_history, imitated_current, imitated_no_gap_recovery x seeds
    grid/        27-cell metrics of baseline, expert and every trained policy      (paper Figure 4)
    ablation/    time-space diagrams and AV gap statistics at the study cell        (Figure 5)
    robustness/  penetration x end speed, humans' a, lane-change frequency         (Figure 6)
    figures/     Figures 1, 3, 4 and 6 as PNG
    summary.json, REPRODUCTION.md

What runs is `imitation.plan` (the study cell, methods, sweeps and diagnostics as data), its
batches and tables `imitation.evaluations`, where and when it runs `imitation.study`, the paper's
claims with their tolerances `imitation.claims`, and the report and figures `imitation.report`.
"""
from imitation.plan import Plan
from imitation.study import Study


def reproduce(out="results", quick=False, progress=True, engine=None):
    """Run (or continue) the whole study in `out`; returns the summary (summary.json). `engine`
    (microsim.batch.engine; default: this process and its training processes) runs the batches."""
    plan = Plan.quick() if quick else Plan()
    return Study(out, plan, progress, engine).run()
