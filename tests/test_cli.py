"""The command line: outputs on good input, one line and exit status 2 on bad input."""
import json
import subprocess
import sys

import pytest

from microsim.cli.main import main

REQUIRED = ("scenario", "seed", "config", "dt", "steps", "vehicle_updates", "wall_s", "mean_speed", "speed_std",
            "accel_abs_mean", "mpg", "vehicles_final", "vehicles_waiting", "collisions", "safety_interventions",
            "lane_changes")


def test_run_ring_writes_metrics_and_timespace(tmp_path, capsys):
    assert main(["run", "ring", "--set", "sim.horizon=60", "--seed", "3", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    for k in REQUIRED:
        assert k in m, k
    assert m["seed"] == 3 and m["config"]["sim"]["seed"] == 3
    assert "outflow_vph_per_lane" not in m  # no outflow on a ring: omitted, never a placeholder
    assert (tmp_path / "timespace.png").stat().st_size > 10_000
    assert "mean_speed" in capsys.readouterr().out


def test_no_plot(tmp_path):
    assert main(["run", "ring", "--set", "sim.horizon=20", "--no-plot", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "timespace.png").exists()


@pytest.mark.parametrize("args,needle", [
    (["run", "ring", "--set", "idm.a=abc"], "idm.a='abc' is not a valid float"),
    (["run", "ring", "--set", "idm.T=-1"], "idm.T=-1.0 is out of range"),
    (["run", "ring", "--set", "idm.bogus=1"], "unknown key 'idm.bogus'"),
    (["run", "ring", "--set", "noequals"], "KEY=VALUE"),
    (["run", "i210", "--set", "road.end_speed=50"], "road.end_speed=50.0"),
    (["run", "i210", "--set", "av.fs.dx20=1"], "av.fs.dx10=4.5 breaks dx10 < dx20 < dx30"),
    (["run", "ring", "--grid"], "--grid applies to open roads"),
    (["run", "i210", "--set", "road.segments=0:5:0:30"], "road.segments='0:5:0:30' has segment 0 of LENGTH 0 m"),
    (["run", "lane-drop", "--set", "road.lanes=3"], "road.lanes=3 does not match segments"),
    (["run", "lane-drop", "--grid"], "has no slow segment"),
    (["run", "ring", "--controller", "magic"], "invalid choice"),
    (["run", "nowhere"], "invalid choice"),
    (["run", "ring", "--seed", "x"], "invalid int value"),
])
def test_bad_input_one_line_exit_2(args, needle, refused):
    refused(main, args, needle)


def test_bad_input_through_python_m(tmp_path):
    """The same contract through the real entry point, in its own process."""
    p = subprocess.run([sys.executable, "-m", "microsim", "run", "ring", "--set", "idm.T=-1", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip() == "microsim: error: idm.T=-1.0 is out of range; allowed (0, 10]"
    assert not (tmp_path / "o").exists()


def test_scenarios_lists_presets_and_keys(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("ring", "i210", "highway-1lane"):
        assert name in out
    for key in ("idm.noise", "inflow.rate", "road.end_speed", "av.penetration", "sim.warmup", "lane_change.frequency"):
        assert key in out
