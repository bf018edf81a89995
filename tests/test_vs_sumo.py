"""Smoke test of benchmarks/vs_sumo.py: a --quick run writes the JSON and table it promises, with or without SUMO."""
import importlib.util
import json
import math
import shutil
import sys

import pytest

from benchmarks import sumo, vs_sumo

pytestmark = pytest.mark.slow  # make test-fast skips this file

ROW_KEYS = ("wall_s", "vups", "steps", "vehicle_updates", "vehicles_final", "vehicles_waiting")
SECTION_KEYS = ("mean_speed", "speed_std", "share_below_1ms", "share_above_8ms")


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _installed(name):
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROSIM_CACHE", str(tmp_path / "cache"))


def _run(out):
    vs_sumo.main(["--quick", "--out", str(out)])
    text = (out / "vs_sumo.txt").read_text()
    return json.loads((out / "vs_sumo.json").read_text()), text


def _check_microsim(d):
    steps = vs_sumo.QUICK["warmup"] / 0.4 + vs_sumo.QUICK["horizon"] / 0.4
    assert [r["threads"] for r in d["microsim"]] == [2, 1] or [r["threads"] for r in d["microsim"]] == [1, 1]
    for r in d["microsim"] + d["microsim_behaviour"]:
        for k in ROW_KEYS:
            assert r[k] is not None and r[k] >= 0, (k, r)
        assert _positive(r["vups"]) and r["steps"] == round(steps) and r["collisions"] == 0
    for r in d["microsim_behaviour"]:
        for k in SECTION_KEYS:
            assert r[k] is not None and r[k] >= 0, (k, r)
        # the recorded frames and the simulator's accumulators see the same vehicle-steps
        assert r["mean_speed"] == pytest.approx(r["mean_speed_accumulators"], rel=1e-5)
    assert [r["mode"] for r in d["microsim_behaviour"]] == ["microsim (idm.noise=0.3)", "microsim (idm.noise=0)"]
    m = d["machine"]
    assert m["cpu_model"] and m["logical_cores"] and m["microsim_threads"]


def test_vs_sumo_quick(tmp_path):
    d, text = _run(tmp_path / "bench")
    assert d["benchmark"] == "vs_sumo" and d["quick"] is True
    assert d["warmup_s"] == vs_sumo.QUICK["warmup"] and d["horizon_s"] == vs_sumo.QUICK["horizon"]
    _check_microsim(d)
    assert "Speed:" in text and "Behaviour:" in text
    skipped = {s["mode"]: s["reason"] for s in d["skipped"]}
    ran = {r["mode"].split(" (")[0] for r in d["sumo"]}
    assert ran | set(skipped) == set(vs_sumo.SUMO_MODES)   # every SUMO mode either ran or says why not
    have_sumo = _installed("sumo") or shutil.which("sumo")
    if have_sumo and _installed("libsumo"):
        assert not d["errors"] and not skipped, (d["errors"], skipped)
        assert d["versions"]["sumo_binary"] and d["versions"]["libsumo"]
        assert d["sumo_cli_matches_libsumo"] is True
        for r in d["sumo"]:
            for k in ROW_KEYS:
                assert r[k] is not None and r[k] >= 0, (k, r)
            assert _positive(r["vups"]) and r["vehicle_updates"] > 0
        lib = next(r for r in d["sumo"] if r["mode"].startswith("libsumo"))
        for k in SECTION_KEYS:
            assert lib[k] is not None and lib[k] >= 0, k
        assert lib["collisions"] == 0
        assert len(d["ratios"]) == len(d["sumo"]) * len(d["microsim"])
        assert all(_positive(r["vups_ratio"]) for r in d["ratios"])
    else:
        assert skipped and all(reason for reason in skipped.values())
        assert "SKIPPED" in text


def test_vs_sumo_reports_missing_sumo(tmp_path, monkeypatch, capsys):
    """With the SUMO packages hidden, both SUMO modes are skipped with a reason and microsim still runs."""
    for name in ("sumo", "libsumo"):
        monkeypatch.setitem(sys.modules, name, None)   # `import sumo` now raises ImportError
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setattr(sumo.shutil, "which", lambda *a, **k: None)   # benchmarks.sumo finds the binaries
    d, text = _run(tmp_path / "bench")
    skipped = {s["mode"]: s["reason"] for s in d["skipped"]}
    assert set(skipped) == set(vs_sumo.SUMO_MODES)
    assert all("not installed" in reason for reason in skipped.values()), skipped
    assert d["sumo"] == [] and d["ratios"] == []
    _check_microsim(d)
    printed = capsys.readouterr().out
    assert printed.count("SKIPPED") >= 2 and "SKIPPED" in text
