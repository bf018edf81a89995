"""DAgger (Ross et al. 2011) from the non-local expert to a local MLP policy, docs/model.md section 6.

    D <- pairs from `initial_rollouts` expert rollouts (random grid cells, cached warm-ups)
    for each epoch:
        train `steps_per_epoch` Adam minibatch steps (MSE) on D
        roll out the new policy `rollouts_per_epoch` times as one batch; the expert labels
        every state the policy visits (no beta mixing); D <- D + those pairs

Rollouts run entirely in the numba step: the policy is exported to its plain-array file and
evaluated there. After every epoch the model, optimizer, dataset (as per-epoch chunks on
disk) and every generator state are checkpointed, so `resume=True` continues exactly where a
run stopped, losing at most the epoch in flight.
"""
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from controllers.observations import input_dim
from controllers.validation import ConfigError
from imitation import config as tconfig
from imitation.dataset import Dataset, read_chunk, write_chunk
from imitation.model import export, make_model
from microsim import scenarios, snapshot
from microsim.io import write_json
from microsim.simulate import reseed, simulate, warm_states

CHECKPOINT = "checkpoint.pt"
POLICY = "policy.npz"


class CheckpointError(ValueError):
    """A checkpoint is corrupt or belongs to another configuration."""


def _threads(cfg):
    return cfg.threads if cfg.threads > 0 else os.cpu_count()


class Trainer:
    """One DAgger run in folder `out`."""

    def __init__(self, cfg, out, progress=True):
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.cells = scenarios.grid(cfg.scenario) if cfg.dagger.cells == "grid" else [cfg.scenario]
        self.dim = input_dim(cfg.history)
        self.data = Dataset(self.dim)
        self.rng = np.random.default_rng(cfg.seed)
        self.model = make_model(cfg.history, cfg.model.widths, cfg.model.dropout, cfg.seed)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.dagger.lr)
        self.torch_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.epoch = 0          # epochs completed
        self.chunks = []        # (file name, pairs) on disk, in order
        self.log = []
        self._warm = None
        torch.set_num_threads(_threads(cfg))

    # ---- rollouts ---------------------------------------------------------------------------

    def warm(self):
        """End-of-warm-up states of the rollout cells, from the snapshot cache (warmed once)."""
        if self._warm is None:
            st, wall, cached = warm_states(self.cells, use_cache=True, threads=_threads(self.cfg),
                                           progress=self.progress)
            self._warm = [snapshot.State(*(getattr(st, f)[b:b + 1] for f in snapshot.State._fields))
                          for b in range(len(self.cells))]
        return self._warm

    def rollouts(self, n, controller, policy_path=""):
        """n rollouts as one batch from random cells; returns (pairs obs, pairs act, steps, metrics)."""
        warm = self.warm()
        idx = self.rng.integers(0, len(self.cells), n)
        seeds = self.rng.integers(0, 2**62, n)
        cfgs = [replace(self.cells[k], av=replace(self.cells[k].av, controller=controller, policy=policy_path),
                        sim=replace(self.cells[k].sim, seed=int(s), record_every=0.0))
                for k, s in zip(idx, seeds)]
        state = snapshot.concat([snapshot.State(*(a.copy() for a in warm[k])) for k in idx])
        reseed(state, [int(s) for s in seeds])
        c0 = cfgs[0]
        # AV-steps in the control range cannot exceed (slots x share, with margin) x steps
        expect = c0.capacity() * max(c0.av.penetration, 1e-3) * 2.0 * c0.sim.horizon_steps
        capacity = int(math.ceil(expect * self.cfg.dagger.keep * 1.5 + 100))
        res = simulate(cfgs, state=state, threads=_threads(self.cfg), collect=self.cfg.dagger.keep,
                       data_capacity=capacity, salts=[int(s) for s in seeds])
        d = res.data
        if (d.n > capacity).any():
            raise RuntimeError(f"rollout data overflowed its buffer ({int(d.n.max())} > {capacity} pairs)")
        obs = np.concatenate([d.obs[b, :d.n[b]] for b in range(n)])
        act = np.concatenate([d.act[b, :d.n[b]] for b in range(n)])
        return obs, act, n * c0.sim.horizon_steps, res.metrics, res.wall_s

    # ---- training ---------------------------------------------------------------------------

    def train_epoch(self):
        """steps_per_epoch Adam steps on minibatches of the aggregate; returns the mean loss.

        Minibatch indices come from the run's numpy generator and dropout masks from torch's
        global generator, whose state is swapped in and out here, so both are checkpointed."""
        dg = self.cfg.dagger
        obs, act = torch.from_numpy(self.data.obs), torch.from_numpy(self.data.act)
        idx = torch.from_numpy(self.rng.integers(0, self.data.n, (dg.steps_per_epoch, dg.batch_size)))
        outer = torch.random.get_rng_state()
        torch.random.set_rng_state(self.torch_gen.get_state())
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # a 32-wide MLP on 128 rows: threading costs more than it gives
        self.model.train()
        total = torch.zeros((), dtype=torch.float64)
        try:
            for k in range(dg.steps_per_epoch):
                x, y = obs[idx[k]], act[idx[k]]
                loss = torch.mean((self.model(x) - y) ** 2)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                total += loss.detach()
        finally:
            self.model.eval()
            torch.set_num_threads(threads)
            self.torch_gen.set_state(torch.random.get_rng_state())
            torch.random.set_rng_state(outer)
        return float(total) / dg.steps_per_epoch if dg.steps_per_epoch else float("nan")

    def predict(self, obs):
        self.model.eval()
        with torch.no_grad():
            return self.model(torch.from_numpy(np.asarray(obs, np.float32))).numpy()

    # ---- persistence ------------------------------------------------------------------------

    def _add_chunk(self, obs, act, steps):
        name = f"chunk_{len(self.chunks):04d}.npz"
        write_chunk(self.out / "data" / name, obs, act, steps)
        self.chunks.append((name, int(len(act))))
        self.data.add(obs, act, steps)

    def save(self):
        ckpt = {
            "format": "microsim-dagger", "version": 1, "config": tconfig.as_dict(self.cfg), "epoch": self.epoch,
            "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
            "numpy_rng": self.rng.bit_generator.state, "torch_gen": self.torch_gen.get_state(),
            "chunks": self.chunks, "log": self.log,
        }
        tmp = self.out / f"{CHECKPOINT}.tmp{os.getpid()}"
        torch.save(ckpt, tmp)
        os.replace(tmp, self.out / CHECKPOINT)

    def load(self):
        path = self.out / CHECKPOINT
        if not path.exists():
            raise CheckpointError(f"--resume: no checkpoint at {path}")
        try:
            ckpt = torch.load(path, weights_only=False)
            fmt = ckpt["format"]
        except Exception as e:  # torch raises many types for a damaged file
            raise CheckpointError(f"checkpoint {path} is corrupt: {type(e).__name__}: {e}") from None
        if fmt != "microsim-dagger" or ckpt.get("version") != 1:
            raise CheckpointError(f"checkpoint {path} is not a DAgger checkpoint of this version")
        mine = tconfig.as_dict(self.cfg)
        theirs = dict(ckpt["config"])
        theirs.pop("threads", None)  # results do not depend on the thread count
        mine.pop("threads", None)
        if theirs != mine:
            diff = sorted(_diff(theirs, mine))
            raise CheckpointError(f"checkpoint {path} was made with another configuration: "
                                  f"{', '.join(diff[:6])}{' ...' if len(diff) > 6 else ''}")
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.rng.bit_generator.state = ckpt["numpy_rng"]
        self.torch_gen.set_state(ckpt["torch_gen"])
        self.epoch, self.log = ckpt["epoch"], ckpt["log"]
        self.chunks = []
        for name, n in ckpt["chunks"]:
            obs, act, steps = read_chunk(self.out / "data" / name, self.dim, n)
            self.chunks.append((name, n))
            self.data.add(obs, act, steps)

    def export(self):
        return export(self.model, self.out / POLICY, self.cfg.history, self.cfg.scenario.obs.every,
                      {"train_config": np.array(json.dumps(tconfig.as_dict(self.cfg)))})

    # ---- the loop ---------------------------------------------------------------------------

    def run(self, stop_after=None):
        """Train to cfg.dagger.epochs (or stop after `stop_after` epochs this call, as an interruption would)."""
        dg = self.cfg.dagger
        self.out.mkdir(parents=True, exist_ok=True)
        write_json(self.out / "config.json", tconfig.as_dict(self.cfg))
        t_roll = t_train = 0.0
        if not self.chunks:
            t0 = time.perf_counter()
            obs, act, steps, metrics, _ = self.rollouts(dg.initial_rollouts, "expert")
            t_roll += time.perf_counter() - t0
            self._add_chunk(obs, act, steps)
            self.log.append({"epoch": 0, "kind": "expert", "pairs": self.data.n, "steps": self.data.steps,
                             "expert_mpg": float(np.mean([m["mpg"] for m in metrics]))})
            self.export()
            self.save()
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=dg.epochs, initial=self.epoch, desc="DAgger", unit="epoch", dynamic_ncols=True)
        done_now = 0
        while self.epoch < dg.epochs and (stop_after is None or done_now < stop_after):
            t0 = time.perf_counter()
            loss = self.train_epoch()
            t1 = time.perf_counter()
            self.export()
            obs, act, steps, metrics, _ = self.rollouts(dg.rollouts_per_epoch, "policy", str(self.out / POLICY))
            t2 = time.perf_counter()
            err = float(np.mean((self.predict(obs) - act) ** 2)) if len(act) else float("nan")
            self._add_chunk(obs, act, steps)
            self.epoch += 1
            done_now += 1
            entry = {"epoch": self.epoch, "kind": "policy", "loss": loss, "imitation_mse": err,
                     "val_mpg": float(np.mean([m["mpg"] for m in metrics])),
                     "val_accel_abs_mean": float(np.mean([m["accel_abs_mean"] for m in metrics])),
                     "pairs": self.data.n, "steps": self.data.steps, "train_s": t1 - t0, "rollout_s": t2 - t1}
            self.log.append(entry)
            t_train += t1 - t0
            t_roll += t2 - t1
            self.save()
            write_json(self.out / "progress.json", {"epoch": self.epoch, "epochs": dg.epochs})
            if bar is not None:
                bar.set_postfix(loss=f"{loss:.4f}", mse=f"{err:.4f}", pairs=self.data.n, steps=self.data.steps,
                                val_mpg=f"{entry['val_mpg']:.1f}")
                bar.update(1)
        if bar is not None:
            bar.close()
        write_json(self.out / "train_log.json", {"log": self.log, "rollout_s": t_roll, "train_s": t_train})
        return {"epoch": self.epoch, "pairs": self.data.n, "steps": self.data.steps, "rollout_s": t_roll,
                "train_s": t_train, "policy": str(self.out / POLICY), "log": self.log}


def _diff(a, b, prefix=""):
    keys = set(a) | set(b)
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            yield from _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            yield f"{prefix}{k}: {va!r} -> {vb!r}"


def train(cfg=None, out="out/train", resume=False, progress=True, stop_after=None):
    """Run (or resume) DAgger; returns a summary dict. Refuses to overwrite an existing run."""
    cfg = cfg or tconfig.TrainConfig()
    trainer = Trainer(cfg, out, progress)
    if resume:
        trainer.load()
    elif (Path(out) / CHECKPOINT).exists():
        raise ConfigError(f"--out {out} already holds a training run; pass --resume to continue it or choose "
                          "another --out")
    return trainer.run(stop_after=stop_after)
