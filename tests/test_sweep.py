"""`microsim sweep` on the local engine: its rows, files and heatmap; resuming an interrupted sweep
without recomputing its rows; bad input refused before anything runs. (The Ray engine: test_ray.py.)"""
import csv
import json
import subprocess
import sys

import pytest

from microsim.batch import tasks
from microsim.cli.main import main
from microsim.batch.engine import LocalEngine, get_engine
from microsim.batch.sweep import parse_vary, plan

TINY = ["highway-1lane", "--set", "sim.warmup=60", "--set", "sim.horizon=60"]
VARY = ["--vary", "av.penetration=0.05,0.1", "--vary", "road.end_speed=5,6,7", "--controller", "expert"]


def test_sweep_writes_one_row_per_run(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sweep", *TINY, *VARY, "--seeds", "2", "--batch", "4", "--plot", "road.end_speed,av.penetration,mpg",
                 "--out", str(out)]) == 0
    data = json.loads((out / "sweep.json").read_text())
    rows = data["rows"]
    assert len(rows) == 12 and data["varied"] == {"av.penetration": [0.05, 0.1], "road.end_speed": [5.0, 6.0, 7.0]}
    assert [(r["av.penetration"], r["road.end_speed"], r["seed"]) for r in rows] == [
        (p, u, s) for p in (0.05, 0.1) for u in (5.0, 6.0, 7.0) for s in (0, 1)]
    assert all(r["controller"] == "expert" and r["collisions"] == 0 and r["mpg"] > 0 for r in rows)
    with open(out / "sweep.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 12 and float(table[3]["mpg"]) == rows[3]["mpg"] and "mpg_by_setup.rav4" in table[0]
    assert len(list((out / "runs").glob("*.json"))) == 12
    assert (out / "heatmap_road.end_speed_av.penetration_mpg.png").stat().st_size > 5_000
    assert "12 runs (12 run now, 0 skipped as done)" in capsys.readouterr().out


class Interrupting(LocalEngine):
    """The local engine, interrupted (as by Ctrl-C) once `after` batch tasks have finished."""

    def __init__(self, after):
        super().__init__()
        self.after, self.scenarios = after, 0

    def map(self, fn, tasks_, done=None):
        def count(i, res):
            if done is not None:
                done(i, res)
            if fn is tasks.simulate_batch:
                self.scenarios += len(tasks_[i][0])
                if self.scenarios >= self.after:
                    raise KeyboardInterrupt
        return super().map(fn, tasks_, count)


def test_interrupted_sweep_resumes_without_recomputing(tmp_path, capsys):
    from microsim.batch.sweep import sweep
    out = tmp_path / "s"
    args = dict(preset="highway-1lane", vary=["road.end_speed=5,6,7", "idm.a=1.0,1.3"],
                sets=["sim.warmup=60", "sim.horizon=60"], out=out, batch=2, progress=False, quiet=True)
    with pytest.raises(KeyboardInterrupt):
        sweep(**args, engine=Interrupting(after=2))
    kept = {p.name: (p.read_text(), p.stat().st_mtime_ns) for p in (out / "runs").glob("*.json")}
    assert len(kept) == 2 and not (out / "sweep.json").exists()
    again = Interrupting(after=10**6)
    rows = sweep(**{**args, "quiet": False}, engine=again)
    assert again.scenarios == 4 and len(rows) == 6
    assert "skipped 2 runs already done" in capsys.readouterr().out
    assert {p.name: (p.read_text(), p.stat().st_mtime_ns) for p in (out / "runs").glob("*.json") if p.name in kept} == kept
    assert json.loads((out / "sweep.json").read_text())["skipped"] == 2
    whole = sweep(**{**args, "out": tmp_path / "whole"}, engine=LocalEngine())
    assert json.loads((out / "sweep.json").read_text())["rows"] == json.loads(
        (tmp_path / "whole" / "sweep.json").read_text())["rows"]
    assert whole  # the uninterrupted sweep has the same rows, bit for bit


def test_batches_group_what_can_share_one():
    runs = plan("highway-1lane", parse_vary(["sim.horizon=60,120", "idm.a=1,1.3,1.5"]), ["sim.warmup=60"])
    idx = tasks.group([r.config for r in runs], 2)
    assert idx == [[0, 1], [2], [3, 4], [5]]  # horizon 60: runs 0-2, horizon 120: runs 3-5


@pytest.mark.parametrize("args,needle", [
    (["--vary", "idm.bogus=1,2"], "unknown key 'idm.bogus'"),
    (["--vary", "road.end_speed=5,50"], "road.end_speed=50.0 is out of range"),
    (["--vary", "av.penetration="], "--vary av.penetration='' has an empty value"),
    (["--vary", "av.penetration=0.1,,0.2"], "has an empty value"),
    (["--vary", "av.penetration"], "must have the form KEY=V1,V2"),
    (["--vary", "idm.a=1", "--vary", "idm.a=2"], "--vary idm.a is given twice"),
    (["--vary", "idm.a=x"], "idm.a='x' is not a valid float"),
    (["--seeds", "0"], "seeds=0 is out of range"),
    (["--vary", "idm.a=1,2", "--plot", "idm.a,idm.T,mpg"], "--plot key 'idm.T' is not a column"),
    (["--vary", "idm.a=1,2", "--plot", "idm.a,controller,mpgg"], "--plot metric 'mpgg' is not a metric"),
    (["--vary", "idm.a=1,2", "--plot", "idm.a"], "must have the form KEY1,KEY2,METRIC"),
    (["--engine", "spark"], "invalid choice: 'spark'"),
    (["--address", "127.0.0.1:1"], "address='127.0.0.1:1' applies to engine=ray only"),
])
def test_bad_sweep_input_one_line_exit_2(args, needle, refused):
    refused(main, ["sweep", *TINY, *args], needle)


def test_engine_names_are_checked():
    with pytest.raises(Exception, match="engine='dask' is not allowed; choose one of local, ray"):
        get_engine("dask")


def test_microsim_imports_no_ray():
    code = ("import sys, microsim, microsim.batch.engine, microsim.batch.tasks, microsim.batch.sweep, microsim.cli.main, imitation.study; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
