"""Golden scenario numbers: any change to the step's results shows up here.

Regenerate deliberately with `pytest tests/test_golden.py --regen-golden`, never silently.
"""
import json
from pathlib import Path

import pytest

from microsim import scenarios
from microsim.simulate import simulate

GOLDEN = Path(__file__).parent / "golden"
KEYS = ("mean_speed", "speed_std", "accel_abs_mean", "accel_abs_mean_realized", "accel_abs_mean_paper", "mpg",
        "mpg_paper_code", "mpg_segments", "mpg_segments_paper_code", "approach_speed",
        "outflow_vph_per_lane", "vehicles_final", "vehicles_waiting", "lane_changes", "safety_interventions",
        "vehicle_updates", "vehicles_entered", "vehicles_exited")

CASES = {
    "ring": ("ring", {}),
    "ring_fs": ("ring", {"av.controller": "fs", "av.penetration": 0.0455, "av.u": 4.0, "av.fs.c": 0.0}),
    "highway_3lane": ("i210", {"road.lanes": 3, "sim.warmup": 600, "sim.horizon": 300, "av.controller": "expert"}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden(name, regen_golden):
    preset, ov = CASES[name]
    m = simulate(scenarios.get(preset, ov), use_cache=False).metrics[0]
    got = {k: m[k] for k in KEYS if k in m}
    path = GOLDEN / f"{name}.json"
    if regen_golden:
        path.write_text(json.dumps(got, indent=2) + "\n")
        pytest.skip("golden file regenerated")
    want = json.loads(path.read_text())
    assert set(want) == set(got)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
