"""The Ray engine on a real local cluster, started once for the test run (`ray.init(num_cpus=2)`):
a sweep, a grid and a tiny DAgger give the local engine's numbers bit for bit; a worker killed
during a sweep loses no row; an unreachable --address is refused. Ray is in the `test` extra: if
it is missing these tests fail, they do not skip."""
import json
import logging
import os
import signal
import threading
import time

import numpy as np
import pytest
import ray

from imitation.cli import main as imitation_main
from microsim.cli.main import main
from microsim.batch.engine import LocalEngine, RayEngine
from microsim.batch.sweep import sweep

TINY = ["highway-1lane", "--set", "sim.warmup=60", "--set", "sim.horizon=60"]


@pytest.fixture(scope="session")
def cluster():
    """One local Ray cluster of 2 CPUs for the whole test run (workers inherit MICROSIM_CACHE)."""
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield
    ray.shutdown()


def _rows(path):
    return json.loads((path / "sweep.json").read_text())["rows"]


def test_sweep_2x3_same_rows_as_local(cluster, tmp_path):
    args = ["sweep", *TINY, "--vary", "av.penetration=0.05,0.1", "--vary", "road.end_speed=5,6,7",
            "--controller", "expert", "--batch", "2"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--engine", "ray", "--out", str(tmp_path / "ray")]) == 0
    assert len(_rows(tmp_path / "ray")) == 6 and _rows(tmp_path / "ray") == _rows(tmp_path / "local")
    assert json.loads((tmp_path / "ray" / "sweep.json").read_text())["engine"].startswith("ray engine (2 CPUs")


def test_grid_same_cells_as_local(cluster, tmp_path):
    args = ["run", *TINY, "--controller", "expert", "--grid"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--engine", "ray", "--out", str(tmp_path / "ray")]) == 0
    local, far = (json.loads((tmp_path / d / "grid.json").read_text())["methods"] for d in ("local", "ray"))
    assert set(far) == {"baseline", "expert"} and far == local


def test_tiny_dagger_same_policy_as_local(cluster, tmp_path):
    sets = ["preset=highway-1lane", "scenario.sim.warmup=60", "scenario.sim.horizon=60", "dagger.initial_rollouts=2",
            "dagger.epochs=2", "dagger.rollouts_per_epoch=2", "dagger.steps_per_epoch=20", "dagger.cells=single"]
    args = ["train", *[a for s in sets for a in ("--set", s)]]
    assert imitation_main([*args, "--out", str(tmp_path / "local")]) == 0
    assert imitation_main([*args, "--engine", "ray", "--out", str(tmp_path / "ray")]) == 0
    a, b = (np.load(tmp_path / d / "policy.npz") for d in ("local", "ray"))
    assert all(np.array_equal(a[k], b[k]) for k in ("weights", "biases", "sizes"))
    logs = [[{k: v for k, v in e.items() if not k.endswith("_s")}
             for e in json.loads((tmp_path / d / "train_log.json").read_text())["log"]] for d in ("local", "ray")]
    assert logs[0] == logs[1] and logs[0][-1]["epoch"] == 2  # every loss, pair count and validation mpg


@ray.remote(num_cpus=1)
def _pid():
    time.sleep(1.0)  # two at once, so each lands on its own worker
    return os.getpid()


def test_killed_worker_loses_no_row(cluster, tmp_path):
    args = dict(preset="i210", vary=["road.end_speed=5,6,7,8", "inflow.rate=1900,2000,2100,2200"],
                sets=["sim.warmup=300", "sim.horizon=2400"], batch=2, progress=False, quiet=True)
    local = sweep(**args, out=tmp_path / "local", engine=LocalEngine())
    pids = set(ray.get([_pid.remote(), _pid.remote()]))
    killed = []

    def killer():  # once the first batch is in, kill both workers: at least one is mid-task
        deadline = time.monotonic() + 120
        while not list((tmp_path / "ray" / "runs").glob("*.json")) and time.monotonic() < deadline:
            time.sleep(0.01)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            except ProcessLookupError:
                pass
    t = threading.Thread(target=killer)
    t.start()
    rows = sweep(**args, out=tmp_path / "ray", engine=RayEngine())
    t.join()
    assert killed, "no worker was killed"
    assert len(rows) == 16 and rows == local  # every row, and the same numbers


def test_unreachable_address_refused(cluster, refused):
    refused(main, ["sweep", *TINY, "--vary", "idm.a=1,2", "--engine", "ray", "--address", "127.0.0.1:1"],
            "address='127.0.0.1:1' is unreachable")
    refused(imitation_main, ["train", "--engine", "ray", "--address", "127.0.0.1:1"], "is unreachable")
