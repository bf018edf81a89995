"""Imitation: the exported policy in numba matches torch; DAgger learns, resumes exactly, rejects bad input."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as hst

from controllers import policy
from microsim import policy_file
from microsim.errors import ConfigError
from imitation import config as tc
from imitation.dagger import train
from microsim.errors import CheckpointError
from imitation.model import export, make_model
from imitation.run_folder import POLICY, PROGRESS, epochs_done, is_trained, read_progress, write_progress

TINY = {"preset": "highway-1lane", "scenario.sim.warmup": "300", "scenario.sim.horizon": "60",
        "scenario.av.penetration": "0.1", "dagger.initial_rollouts": "3", "dagger.epochs": "4",
        "dagger.rollouts_per_epoch": "2", "dagger.steps_per_epoch": "150", "dagger.keep": "0.5", "threads": "2"}


def tiny(**ov):
    d = dict(TINY)
    d.update(ov)
    return tc.build(d)


@pytest.mark.parametrize("history", [0, 5])
def test_numba_forward_matches_torch(tmp_path, history):
    model = make_model(history, (32, 32, 32), 0.5, seed=3).eval()
    arr = export(model, tmp_path / "p.npz", history, 2.0)
    loaded, meta = policy_file.load(tmp_path / "p.npz")
    assert meta == {"history": history, "every_s": 2.0}
    x = np.random.default_rng(0).normal(size=(200, arr.sizes[0])) * 2.0
    with torch.no_grad():
        want32 = model(torch.from_numpy(x.astype(np.float32))).numpy()
        want64 = model.double()(torch.from_numpy(x)).numpy()
    w = int(loaded.sizes.max())
    a, b = np.zeros(w), np.zeros(w)
    k = policy.for_kernel([loaded])
    got = np.array([policy.forward(k.sizes, k.weights[0], k.biases[0], row, a, b) for row in x])
    np.testing.assert_allclose(got, want64, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got, want32, rtol=1e-5, atol=1e-6)


def _masks(key, t0, steps, B, H, p):
    """numpy's splitmix64 of the train kernel's mask counters (imitation/train_kernel.py)."""
    c = ((np.uint64(t0) + np.arange(steps, dtype=np.uint64))[:, None, None] * np.uint64(B)
         + np.arange(B, dtype=np.uint64)[None, :, None]) * np.uint64(H) + np.arange(H, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = key + (c + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / 2.0 ** 53 >= p


@settings(max_examples=200, deadline=None)
@given(n=hst.integers(0, 40), terms=hst.integers(0, 21), x_pad=hst.integers(0, 5), w_stride=hst.integers(1, 4),
       seed=hst.integers(0, 2**31))
def test_mac_adds_the_terms_in_order(n, terms, x_pad, w_stride, seed):
    """train_kernel.mac, which takes the terms eight and four at a time, gives bit for bit what
    adding them one after the other does: the kernel's sums keep the order of a plain loop."""
    from imitation.train_kernel import mac
    rng = np.random.default_rng(seed)
    x_stride = n + x_pad
    x = (rng.standard_normal(3 + terms * x_stride + n) * 10.0 ** rng.integers(-3, 4)).astype(np.float32)
    w = rng.standard_normal(2 + terms * w_stride).astype(np.float32)
    out = rng.standard_normal(n + 4).astype(np.float32)
    want = out.copy()
    for e in range(n):
        d = want[1 + e]
        for t in range(terms):
            d = np.float32(d + np.float32(x[3 + t * x_stride + e] * w[2 + t * w_stride]))
        want[1 + e] = d
    mac(out, np.uint64(1), np.uint64(n), x, np.uint64(3), np.uint64(x_stride), w, np.uint64(2), np.uint64(w_stride), terms)
    assert out.tobytes() == want.tobytes()


# sha256 (first 16 hex digits) of theta, m, v and the loss after the steps, as the row-major kernel
# before the feature-major one (a0c8e0a) made them: its sums' order is the one kept since
TRAIN_GOLDEN = [(([18, 32, 32, 32, 1], 128, 0.5, 40, 1), "3642fa9ef310b802"),
                (([3, 16, 8, 1], 7, 0.2, 60, 2), "100ed929474aabaf"),
                (([6, 5, 1], 33, 0.0, 30, 3), "3c63f2b1884dc7f9")]


@pytest.mark.parametrize("case,want", TRAIN_GOLDEN)
def test_train_kernel_bit_for_bit_as_before(case, want):
    """The training kernel's results, bit for bit, against those of the kernel it replaced."""
    import hashlib
    from imitation.train_kernel import adam_epoch, mask_key
    sizes, B, p, steps, seed = case
    sizes = np.array(sizes, np.int64)
    n_par = int(sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:])))
    rng = np.random.default_rng(seed)
    n, D = 500, int(sizes[0])
    obs = rng.standard_normal(n * D).astype(np.float32)
    act = rng.standard_normal(n).astype(np.float32)
    theta = (rng.standard_normal(n_par) * 0.3).astype(np.float32)
    idx = rng.integers(0, n, (steps, B))
    m, v = np.zeros_like(theta), np.zeros_like(theta)
    loss = adam_epoch(theta, m, v, 7, obs, act, idx, sizes, 1e-3, p, mask_key(seed))
    got = hashlib.sha256(theta.tobytes() + m.tobytes() + v.tobytes() + np.float64(loss).tobytes()).hexdigest()[:16]
    assert got == want


@pytest.mark.parametrize("hidden,dropout", [((32, 32, 32), 0.5), ((16, 8), 0.0), ((24,), 0.2)])
def test_train_kernel_matches_torch_autograd_and_adam(hidden, dropout):
    """imitation.train_kernel against the reference it replaced: torch's autograd through the same
    MLP with the same dropout masks (from a numpy copy of the kernel's hash), and torch's Adam,
    for 100 steps of minibatches of 64; and two epochs of 50 steps equal one of 100."""
    from imitation.train_kernel import adam_epoch, mask_key, pack, unpack
    steps, B, lr = 100, 64, 1e-3
    model = make_model(5, hidden, dropout, seed=4)
    sizes = model.sizes
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(500, sizes[0])).astype(np.float32)
    act = rng.normal(size=500).astype(np.float32)
    idx = rng.integers(0, 500, (steps, B))
    key = mask_key(3)
    keep = _masks(key, 0, steps, B, sum(sizes[1:-1]), dropout)
    if dropout:
        assert abs(keep.mean() - (1 - dropout)) < 0.01
    scale = 1.0 / (1.0 - dropout)
    theta = pack(model.linears())
    params = [torch.from_numpy(a.copy()).requires_grad_() for wb in unpack(theta, sizes) for a in wb]
    opt = torch.optim.Adam(params, lr=lr)
    want_losses = []
    for s in range(steps):
        h, col = torch.from_numpy(obs[idx[s]]), 0
        for l in range(len(sizes) - 1):
            h = h @ params[2 * l] + params[2 * l + 1]
            if l < len(sizes) - 2:
                mask = torch.from_numpy(keep[s, :, col:col + sizes[l + 1]])
                h, col = torch.relu(h) * mask * scale, col + sizes[l + 1]
        loss = torch.mean((h[:, 0] - torch.from_numpy(act[idx[s]])) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        want_losses.append(loss.item())
    m, v = np.zeros_like(theta), np.zeros_like(theta)
    start = (theta.copy(), m.copy(), v.copy())
    sz = np.array(sizes, np.int64)
    got_loss = adam_epoch(theta, m, v, 0, obs.reshape(-1), act, idx, sz, lr, dropout, key)
    split = [a.copy() for a in start]
    for t0 in (0, 50):
        adam_epoch(*split, t0, obs.reshape(-1), act, idx[t0:t0 + 50], sz, lr, dropout, key)
    for a, b in zip(split, (theta, m, v)):
        np.testing.assert_array_equal(a, b)
    want = np.concatenate([p.detach().numpy().ravel() for p in params])
    assert np.abs(want - pack(model.linears())).max() > 20 * lr  # the weights really moved
    np.testing.assert_allclose(theta, want, rtol=0, atol=1e-6)
    assert got_loss == pytest.approx(np.mean(want_losses), rel=1e-5)


def test_corrupt_or_mismatched_policy_files_are_rejected(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"junk")
    with pytest.raises(ConfigError, match="not a readable policy file"):
        policy_file.load(bad)
    model = make_model(5, (8,), 0.0, seed=0)
    arr = export(model, tmp_path / "p.npz", 5, 2.0)
    policy_file.save(tmp_path / "short.npz", arr.sizes, arr.weights[:-1], arr.biases, 5, 2.0)
    with pytest.raises(ConfigError, match="corrupt"):
        policy_file.load(tmp_path / "short.npz")
    policy_file.save(tmp_path / "dims.npz", arr.sizes, arr.weights, arr.biases, 2, 2.0)
    with pytest.raises(ConfigError, match="inputs"):
        policy_file.load(tmp_path / "dims.npz")


@pytest.mark.slow
def test_dagger_end_to_end_imitation_error_falls(tmp_path):
    # the error is measured on each epoch's own rollouts, so it is noisy from one epoch to the next
    s = train(tiny(**{"dagger.epochs": "8", "dagger.steps_per_epoch": "300"}), tmp_path / "run", progress=False)
    errs = [e["imitation_mse"] for e in s["log"] if e["kind"] == "policy"]
    assert len(errs) == 8
    assert errs[-1] < errs[0], errs
    assert min(errs[1:]) < 0.8 * errs[0], errs
    assert s["pairs"] > 0 and s["steps"] == (3 + 8 * 2) * 150
    assert (tmp_path / "run" / "policy.npz").exists()
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert len(log["log"]) == 9
    assert read_progress(tmp_path / "run") == {"epoch": 8, "epochs": 8}


def test_a_run_folder_reports_its_progress(tmp_path):
    """progress.json is written and read in imitation.run_folder only; a run without one it can read has none."""
    assert read_progress(tmp_path) is None and epochs_done(tmp_path) == 0
    write_progress(tmp_path, 3, 5)
    assert read_progress(tmp_path) == {"epoch": 3, "epochs": 5} and epochs_done(tmp_path) == 3
    assert not is_trained(tmp_path, 3)  # no policy file yet
    (tmp_path / POLICY).write_bytes(b"")
    assert is_trained(tmp_path, 3) and not is_trained(tmp_path, 4)
    (tmp_path / PROGRESS).write_text('{"epoch": ')  # damaged: none
    assert read_progress(tmp_path) is None and not is_trained(tmp_path, 0)


@pytest.mark.slow
def test_resume_gives_the_same_final_weights(tmp_path):
    cfg = tiny()
    whole = train(cfg, tmp_path / "a", progress=False)
    part = train(cfg, tmp_path / "b", progress=False, stop_after=2)
    assert part["epoch"] == 2
    rest = train(cfg, tmp_path / "b", progress=False, resume=True)
    assert rest["epoch"] == whole["epoch"] == 4
    wa = np.load(tmp_path / "a" / "policy.npz")
    wb = np.load(tmp_path / "b" / "policy.npz")
    np.testing.assert_array_equal(wa["weights"], wb["weights"])
    np.testing.assert_array_equal(wa["biases"], wb["biases"])
    assert [e.get("loss") for e in whole["log"]] == [e.get("loss") for e in rest["log"]]


@pytest.mark.slow
def test_resume_refuses_corrupt_or_foreign_checkpoints(tmp_path):
    cfg = tiny(**{"dagger.epochs": "1"})
    train(cfg, tmp_path / "r", progress=False)
    with pytest.raises(ConfigError, match="already holds a training run"):
        train(cfg, tmp_path / "r", progress=False)
    with pytest.raises(CheckpointError, match="another configuration"):
        train(tiny(**{"dagger.epochs": "2", "dagger.lr": "0.01"}), tmp_path / "r", progress=False, resume=True)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(cfg, tmp_path / "nothing", progress=False, resume=True)
    (tmp_path / "r" / "checkpoint.pt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="corrupt"):
        train(cfg, tmp_path / "r", progress=False, resume=True)


@pytest.mark.parametrize("args,needle", [
    (["train", "--set", "dagger.lr=-1"], "dagger.lr=-1.0 is out of range"),
    (["train", "--set", "dagger.bogus=1"], "unknown key 'dagger.bogus'"),
    (["train", "--set", "preset=ring"], "imitation trains on open roads"),
    (["train", "--set", "model.hidden=a,b"], "model.hidden"),
    # a parameter class names its own field; each config above it adds the path the user typed
    (["train", "--set", "scenario.av.fs.c=2"], "scenario.av.fs.c=2.0 is out of range"),
    (["train", "--set", "scenario.idm.T=0"], "scenario.idm.T=0.0 is out of range"),
    (["train", "--config", "/nonexistent.json"], "not a readable JSON file"),
    (["evaluate", "/nonexistent.npz"], "not a readable policy file"),
])
def test_cli_bad_input_one_line_exit_2(args, needle, refused):
    from imitation.cli import main
    refused(main, args, needle)


def test_cli_bad_input_through_python_m(tmp_path):
    """The same contract through the real entry point, in its own process."""
    p = subprocess.run([sys.executable, "-m", "imitation", "train", "--set", "dagger.lr=-1", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip() == "imitation: error: dagger.lr=-1.0 is out of range; allowed (0, 1]"


@pytest.mark.slow
def test_evaluate_one_cell_against_baseline_and_expert(tmp_path):
    from imitation.evaluate import evaluate
    from microsim import scenarios

    model = make_model(5, (16, 16), 0.0, seed=1)
    export(model, tmp_path / "p.npz", 5, 2.0)
    base = scenarios.get("highway-1lane", {"sim.warmup": 300, "sim.horizon": 60})
    res = evaluate(tmp_path / "p.npz", base, out=tmp_path / "ev", quiet=True)
    assert set(res) == {"baseline", "expert", "policy"}
    assert res["policy"]["av_share"] > 0
    assert res["baseline"]["av_share"] == 0
    assert (tmp_path / "ev" / "policy" / "metrics.json").exists()


@pytest.mark.slow
def test_a_group_member_ends_as_it_would_trained_alone(tmp_path):
    from imitation.dagger import train_group
    cfgs = [tiny(**{"seed": str(s), "dagger.epochs": "2"}) for s in (0, 1, 2)]
    group = train_group(cfgs, [tmp_path / f"g{s}" for s in range(3)], tmp_path / "group", progress=False)
    alone = train(cfgs[1], tmp_path / "alone", progress=False)
    wg, wa = np.load(tmp_path / "g1" / "policy.npz"), np.load(tmp_path / "alone" / "policy.npz")
    # each member trains in a call of its own: not just close, identical
    np.testing.assert_array_equal(wg["weights"], wa["weights"])
    np.testing.assert_array_equal(wg["biases"], wa["biases"])
    assert group[1]["pairs"] == alone["pairs"]
    # the members really differ: own seeds, own initial weights, own data
    w0 = np.load(tmp_path / "g0" / "policy.npz")["weights"]
    assert not np.allclose(w0, wg["weights"])
    assert group[0]["pairs"] != group[1]["pairs"] or group[0]["log"][-1]["loss"] != group[1]["log"][-1]["loss"]


@pytest.mark.slow
def test_a_group_killed_mid_epoch_resumes_to_the_same_weights(tmp_path, monkeypatch):
    from imitation import dagger
    cfgs = [tiny(**{"seed": str(s)}) for s in (0, 1)]
    outs = lambda tag: [tmp_path / f"{tag}{s}" for s in range(2)]
    dagger.train_group(cfgs, outs("a"), tmp_path / "a", progress=False)
    real, calls = dagger.Trainer.rollouts, []

    def dies_in_epoch_3(self, n, controller):
        calls.append(controller)
        if controller == "policy" and calls.count("policy") == 3:
            raise KeyboardInterrupt  # after that epoch's training and export, before its checkpoint
        return real(self, n, controller)

    monkeypatch.setattr(dagger.Trainer, "rollouts", dies_in_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        dagger.train_group(cfgs, outs("b"), tmp_path / "b", progress=False)
    monkeypatch.setattr(dagger.Trainer, "rollouts", real)
    rest = dagger.train_group(cfgs, outs("b"), tmp_path / "b", progress=False, resume=True)
    assert rest[0]["epoch"] == 4
    for s in range(2):
        wa, wb = np.load(tmp_path / f"a{s}" / "policy.npz"), np.load(tmp_path / f"b{s}" / "policy.npz")
        np.testing.assert_array_equal(wa["weights"], wb["weights"])
        np.testing.assert_array_equal(wa["biases"], wb["biases"])
