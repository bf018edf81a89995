"""Snapshots: a run continued from a saved warm-up is bit-identical to the uninterrupted run."""
import numpy as np
import pytest

from microsim import scenarios, snapshot
from microsim.simulate import simulate, warm_states
from microsim.state import State


def _cfg(**ov):
    base = {"road.lanes": 2, "sim.warmup": 400, "sim.horizon": 200, "av.controller": "expert",
            "inflow.headways": "poisson"}
    base.update(ov)
    return scenarios.get("i210", base)


def test_save_load_round_trip(tmp_path):
    st, _, _ = warm_states([_cfg()], use_cache=False)
    snapshot.save(tmp_path / "s.npz", st)
    back, meta = snapshot.load(tmp_path / "s.npz")
    assert meta["version"] == snapshot.SNAPSHOT_VERSION
    for f in State._fields:
        a, b = getattr(st, f), getattr(back, f)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b, err_msg=f)


def test_continued_run_is_bit_identical_to_uninterrupted():
    cfg = _cfg()
    fresh = simulate(cfg, use_cache=False)
    simulate(cfg, use_cache=True)           # fills the cache
    cached = simulate(cfg, use_cache=True)  # warm-up from the snapshot file
    assert cached.warmups_cached == 1
    for f in State._fields:
        np.testing.assert_array_equal(getattr(fresh.state, f), getattr(cached.state, f), err_msg=f)
    assert fresh.metrics == cached.metrics


def test_warmup_key_ignores_av_and_horizon_but_not_demand():
    a = _cfg()
    assert snapshot.warmup_key(a) == snapshot.warmup_key(_cfg(**{"av.controller": "idm", "sim.horizon": 50}))
    assert snapshot.warmup_key(a) != snapshot.warmup_key(_cfg(**{"inflow.rate": 2000}))
    assert snapshot.warmup_key(a) != snapshot.warmup_key(_cfg(**{"sim.seed": 1}))


def test_corrupt_snapshot_is_rejected(tmp_path):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a zip file")
    with pytest.raises(snapshot.SnapshotError, match="unreadable"):
        snapshot.load(p)


def test_corrupt_cache_entry_is_rebuilt_not_used():
    cfg = _cfg(**{"sim.seed": 7})
    path = snapshot.cache_dir() / f"{snapshot.warmup_key(cfg)}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"garbage")
    res = simulate(cfg, use_cache=True)
    assert res.warmups_cached == 0
    assert snapshot.load(path)[0].x.shape[0] == 1  # rewritten with a good snapshot


def test_importing_the_package_deletes_no_cache_folder(tmp_path):
    """Importing changes nothing: no environment variable, not numba's cache setting, and no old
    compile-cache folder is deleted (the command-line tools prune them)."""
    import subprocess
    import sys
    base = tmp_path / "jit"
    for k in range(6):
        (base / f"old{k}").mkdir(parents=True)
        __import__("os").utime(base / f"old{k}", (1e9 + k, 1e9 + k))  # old5 the most recently used
    env = {**__import__("os").environ, "MICROSIM_JIT_CACHE": str(base)}
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("OMP_WAIT_POLICY", None)
    quiet = ("import os, numba; before = numba.config.CACHE_DIR\n"
             "import controllers, microsim, imitation, microsim.simulate, imitation.dagger\n"
             "assert 'OMP_WAIT_POLICY' not in os.environ, 'an import set OMP_WAIT_POLICY'\n"
             "assert numba.config.CACHE_DIR == before, 'an import moved numba cache folder'")
    subprocess.run([sys.executable, "-c", quiet], check=True, env=env, timeout=120)
    assert {f"old{k}" for k in range(6)} <= {p.name for p in base.iterdir()}  # numba adds the current one
    subprocess.run([sys.executable, "-c", "from microsim import jit_cache; jit_cache.prune_old(n_keep=4)"],
                   check=True, env=env, timeout=120)
    left = {p.name for p in base.iterdir()}
    assert len(left) == 4 and {"old3", "old4", "old5"} < left  # the current folder and the 3 newest others
