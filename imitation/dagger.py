"""DAgger (Ross et al. 2011) from the non-local expert to a local MLP policy, docs/model.md section 6.

    D <- pairs from `initial_rollouts` expert rollouts (random grid cells, cached warm-ups)
    for each epoch:
        train `steps_per_epoch` Adam minibatch steps (MSE) on D
        roll out the new policy `rollouts_per_epoch` times as one batch; the expert labels
        every state the policy visits (no beta mixing); D <- D + those pairs

Rollouts run entirely in the numba step: the policy is exported to its plain-array file and
evaluated there. After every epoch the parameters, Adam's moments, the dataset (as per-epoch
chunks on disk) and every generator state are checkpointed, so `resume=True` continues exactly where a
run stopped, losing at most the epoch in flight.

Several runs of one observation width train as one group (`train_group`): each epoch's rollouts
of every run in one simulator batch, each scenario with its run's policy. The minibatch steps run
in one compiled call per run and epoch (imitation/train_kernel.py), torch only initialises the
weights and evaluates the model. A single `train` is a group
of one.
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
from microsim.errors import CheckpointError, ConfigError
from imitation import config as tconfig
from imitation.dataset import Dataset, read_chunk, write_chunk
from imitation.model import MLP, export, make_model
from imitation.run_folder import CHECKPOINT, POLICY, TRAIN_LOG, write_progress
from imitation.train_kernel import adam_epoch, mask_key, pack, unpack
from microsim import scenarios, snapshot
from microsim.batch import tasks
from microsim.overrides import to_dict
from microsim.io import atomic, write_json
from microsim.batch.engine import LocalEngine
from microsim.simulate import reseed, warm_states
from microsim.state import copy_state, scenarios_of

CHECKPOINT_VERSION = 3  # 3: parameters and Adam moments as imitation.train_kernel arrays


def _threads(cfg):
    return cfg.threads if cfg.threads > 0 else os.cpu_count()


def member_model(theta, sizes):
    """One member's parameters (imitation.train_kernel layout) as an imitation.model.MLP, no dropout."""
    m = MLP(sizes[0], tuple(sizes[1:-1]), 0.0)
    with torch.no_grad():
        for lin, (w, b) in zip(m.linears(), unpack(theta, sizes)):
            lin.weight.copy_(torch.from_numpy(w.T.copy()))
            lin.bias.copy_(torch.from_numpy(b.copy()))
    return m.eval()


class Member:
    """One DAgger run of a group: its config, folder, dataset, generators and log."""

    def __init__(self, cfg, out):
        self.cfg, self.out = cfg, Path(out)
        self.cells = scenarios.grid(cfg.scenario) if cfg.dagger.cells == "grid" else [cfg.scenario]
        self.data = Dataset(input_dim(cfg.history))
        self.rng = np.random.default_rng(cfg.seed)            # cells, rollout seeds, minibatches
        self.mask_key = mask_key(cfg.seed)                        # dropout masks
        self.chunks = []        # (file name, pairs) on disk, in order
        self.log = []

    def draw_rollouts(self, n, controller, policy_path=""):
        """n rollout configs from random cells, with their seeds (the member's generator)."""
        idx = self.rng.integers(0, len(self.cells), n)
        seeds = self.rng.integers(0, 2**62, n)
        cfgs = [replace(self.cells[k].with_controller(controller, policy_path),
                        sim=replace(self.cells[k].sim, seed=int(s), record_every=0.0))
                for k, s in zip(idx, seeds)]
        return cfgs, [int(k) for k in idx], [int(s) for s in seeds]

    def add_chunk(self, obs, act, steps):
        name = f"chunk_{len(self.chunks):04d}.npz"
        write_chunk(self.out / "data" / name, obs, act, steps)
        self.chunks.append((name, int(len(act))))
        self.data.add(obs, act, steps)

    def state(self):
        return {"config": to_dict(self.cfg), "numpy_rng": self.rng.bit_generator.state,
                "chunks": self.chunks, "log": self.log}


class Trainer:
    """G DAgger runs of one observation width trained as one group (G = 1: a single `imitation train`).

    Each member keeps its own seed, initial weights, dropout masks, dataset, minibatch draws and
    Adam, and trains in a call of its own, so member k ends exactly as it would trained alone. An
    epoch's rollouts of every member run as one simulator batch, each scenario with its member's
    policy. The group's checkpoint (parameters, Adam moments, every generator) lives in `out`, each
    member's data chunks, policy and logs in its own folder."""

    def __init__(self, cfgs, outs, out=None, progress=True, engine=None):
        if len({c.history for c in cfgs}) != 1 or len({c.model.widths for c in cfgs}) != 1:
            raise ConfigError("a training group shares scenario.obs.history and model.hidden; got "
                              f"{sorted({c.history for c in cfgs})} and {sorted({c.model.hidden for c in cfgs})}")
        self.cfgs, self.progress = list(cfgs), progress
        self.out = Path(out if out is not None else outs[0])
        self.members = [Member(c, o) for c, o in zip(cfgs, outs)]
        self.dim = input_dim(cfgs[0].history)
        models = [make_model(c.history, c.model.widths, c.model.dropout, c.seed) for c in cfgs]
        self.sizes = models[0].sizes
        # member g's parameters and Adam moments, imitation.train_kernel's layout; each trains alone
        self.theta = np.stack([pack(m.linears()) for m in models])
        self.adam_m, self.adam_v = np.zeros_like(self.theta), np.zeros_like(self.theta)
        self.adam_t = 0         # Adam steps done, as torch's optimizer counts them
        self.epoch = 0          # epochs completed by every member
        self._warm = None
        # where an epoch's rollout batch runs (microsim.batch.engine); default: here, as one batch
        self.engine = engine if engine is not None else LocalEngine(_threads(cfgs[0]))

    # ---- rollouts ---------------------------------------------------------------------------

    def warm(self):
        """End-of-warm-up states of the rollout cells, from the snapshot cache (warmed once)."""
        if self._warm is None:
            cells = self.members[0].cells
            st, _, _ = warm_states(cells, use_cache=True, threads=_threads(self.cfgs[0]), progress=self.progress)
            self._warm = [scenarios_of(st, b) for b in range(len(cells))]
        return self._warm

    def rollouts(self, n, controller):
        """n rollouts per member, all as one batch; returns per member (obs, act, steps, metrics)."""
        warm = self.warm()
        cfgs, idx, seeds = [], [], []
        for m in self.members:
            c, i, s = m.draw_rollouts(n, controller, str(m.out / POLICY) if controller == "policy" else "")
            cfgs += c
            idx += i
            seeds += s
        state = snapshot.concat([copy_state(warm[k]) for k in idx])
        reseed(state, seeds)
        c0 = cfgs[0]
        # AV-steps in the control range cannot exceed (slots x share, with margin) x steps
        expect = c0.capacity() * max(c0.av.penetration, 1e-3) * 2.0 * c0.sim.horizon_steps
        capacity = int(math.ceil(expect * self.cfgs[0].dagger.keep * 1.5 + 100))
        # one engine task; the members' policy files are read here and put once (this epoch's weights)
        opts = tasks.Options(threads=self.engine.threads, collect=self.cfgs[0].dagger.keep, data_capacity=capacity,
                             salts=tuple(seeds))
        res = self.engine.map(tasks.simulate_batch, [(cfgs, opts, state, tasks.shared_policies(self.engine, cfgs))])[0]
        tasks.check_code(res.code)
        d = res.data
        if (d.n > capacity).any():
            raise RuntimeError(f"rollout data overflowed its buffer ({int(d.n.max())} > {capacity} pairs)")
        out = []
        for g in range(len(self.members)):
            bs = range(g * n, (g + 1) * n)
            obs = np.concatenate([d.obs[b, :d.n[b]] for b in bs])
            act = np.concatenate([d.act[b, :d.n[b]] for b in bs])
            out.append((obs, act, n * c0.sim.horizon_steps, res.metrics[g * n:(g + 1) * n]))
        return out

    # ---- training ---------------------------------------------------------------------------

    def train_epoch(self):
        """steps_per_epoch Adam steps on each member's minibatches of its own aggregate, one compiled
        call per member (imitation.train_kernel); returns the members' mean losses. Minibatch rows come
        from each member's numpy generator (checkpointed), dropout masks from its key and the step."""
        dg = self.cfgs[0].dagger
        steps, B, p = dg.steps_per_epoch, dg.batch_size, self.cfgs[0].model.dropout
        if steps == 0:
            return [float("nan")] * len(self.members)
        sizes = np.array(self.sizes, np.int64)
        losses = []
        for g, m in enumerate(self.members):
            idx = m.rng.integers(0, m.data.n, (steps, B))
            losses.append(adam_epoch(self.theta[g], self.adam_m[g], self.adam_v[g], self.adam_t,
                                     m.data.obs.reshape(-1), m.data.act, idx, sizes, dg.lr, p, m.mask_key))
        self.adam_t += steps
        return losses

    def member(self, g):
        """Member g as an imitation.model.MLP (for export and prediction)."""
        return member_model(self.theta[g], self.sizes)

    def member_predict(self, g, obs):
        """Member g's prediction for observations (n, D), no dropout."""
        with torch.no_grad():
            return self.member(g)(torch.from_numpy(np.asarray(obs, np.float32))).numpy()

    # ---- persistence ------------------------------------------------------------------------

    def save(self):
        ckpt = {"format": "microsim-dagger", "version": CHECKPOINT_VERSION, "epoch": self.epoch,
                "sizes": list(self.sizes), "theta": self.theta, "adam_m": self.adam_m, "adam_v": self.adam_v,
                "adam_t": self.adam_t,
                "members": [m.state() for m in self.members]}
        with atomic(self.out / CHECKPOINT) as tmp:
            torch.save(ckpt, tmp)

    def load(self):
        path = self.out / CHECKPOINT
        if not path.exists():
            raise CheckpointError(f"--resume: no checkpoint at {path}")
        try:
            ckpt = torch.load(path, weights_only=False)
            fmt = ckpt["format"]
        except Exception as e:  # torch raises many types for a damaged file
            raise CheckpointError(f"checkpoint {path} is corrupt: {type(e).__name__}: {e}") from None
        if fmt != "microsim-dagger" or ckpt.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(f"checkpoint {path} is not a DAgger checkpoint of this version")
        if len(ckpt["members"]) != len(self.members):
            raise CheckpointError(f"checkpoint {path} holds {len(ckpt['members'])} runs, this group has "
                                  f"{len(self.members)}")
        for m, st in zip(self.members, ckpt["members"]):
            mine, theirs = to_dict(m.cfg), dict(st["config"])
            theirs.pop("threads", None)  # results do not depend on the thread count
            mine.pop("threads", None)
            if theirs != mine:
                diff = sorted(_diff(theirs, mine))
                raise CheckpointError(f"checkpoint {path} was made with another configuration: "
                                      f"{', '.join(diff[:6])}{' ...' if len(diff) > 6 else ''}")
        if list(ckpt["sizes"]) != list(self.sizes) or ckpt["theta"].shape != self.theta.shape:
            raise CheckpointError(f"checkpoint {path} holds layers {ckpt['sizes']}, this group has {self.sizes}")
        for name in ("theta", "adam_m", "adam_v"):
            getattr(self, name)[:] = ckpt[name]
        self.adam_t = int(ckpt["adam_t"])
        self.epoch = ckpt["epoch"]
        for m, st in zip(self.members, ckpt["members"]):
            m.rng.bit_generator.state = st["numpy_rng"]
            m.log = st["log"]
            m.chunks = []
            for name, n in st["chunks"]:
                obs, act, steps = read_chunk(m.out / "data" / name, self.dim, n)
                m.chunks.append((name, n))
                m.data.add(obs, act, steps)

    def export(self):
        for g, m in enumerate(self.members):
            export(self.member(g), m.out / POLICY, m.cfg.history, m.cfg.scenario.obs.every,
                   {"train_config": np.array(json.dumps(to_dict(m.cfg)))})

    # ---- the loop ---------------------------------------------------------------------------

    def run(self, stop_after=None):
        """Train to dagger.epochs (or stop after `stop_after` epochs this call, as an interruption would)."""
        dg = self.cfgs[0].dagger
        for m in self.members:
            m.out.mkdir(parents=True, exist_ok=True)
            write_json(m.out / "config.json", to_dict(m.cfg))
        t_roll = t_train = 0.0
        if not self.members[0].chunks:
            t0 = time.perf_counter()
            res = self.rollouts(dg.initial_rollouts, "expert")
            t_roll += time.perf_counter() - t0
            for m, (obs, act, steps, metrics) in zip(self.members, res):
                m.add_chunk(obs, act, steps)
                m.log.append({"epoch": 0, "kind": "expert", "pairs": m.data.n, "steps": m.data.steps,
                              "expert_mpg": float(np.mean([x["mpg"] for x in metrics]))})
            self.export()
            self.save()
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=dg.epochs, initial=self.epoch, desc=f"DAgger x{len(self.members)}", unit="epoch",
                       dynamic_ncols=True)
        done_now = 0
        while self.epoch < dg.epochs and (stop_after is None or done_now < stop_after):
            t0 = time.perf_counter()
            losses = self.train_epoch()
            t1 = time.perf_counter()
            self.export()
            res = self.rollouts(dg.rollouts_per_epoch, "policy")
            t2 = time.perf_counter()
            self.epoch += 1
            done_now += 1
            for g, (m, (obs, act, steps, metrics)) in enumerate(zip(self.members, res)):
                err = float(np.mean((self.member_predict(g, obs) - act) ** 2)) if len(act) else float("nan")
                m.add_chunk(obs, act, steps)
                m.log.append({"epoch": self.epoch, "kind": "policy", "loss": losses[g], "imitation_mse": err,
                              "val_mpg": float(np.mean([x["mpg"] for x in metrics])),
                              "val_accel_abs_mean": float(np.mean([x["accel_abs_mean"] for x in metrics])),
                              "pairs": m.data.n, "steps": m.data.steps, "group": len(self.members),
                              "train_s": t1 - t0, "rollout_s": t2 - t1})
            t_train += t1 - t0
            t_roll += t2 - t1
            self.save()
            for m in self.members:
                write_progress(m.out, self.epoch, dg.epochs)
            if bar is not None:
                e = self.members[0].log[-1]
                bar.set_postfix(loss=f"{e['loss']:.4f}", mse=f"{e['imitation_mse']:.4f}", pairs=e["pairs"],
                                val_mpg=f"{e['val_mpg']:.1f}")
                bar.update(1)
        if bar is not None:
            bar.close()
        out = []
        for m in self.members:
            write_json(m.out / TRAIN_LOG, {"log": m.log, "rollout_s": t_roll, "train_s": t_train,
                                           "group": len(self.members)})
            out.append({"epoch": self.epoch, "pairs": m.data.n, "steps": m.data.steps, "rollout_s": t_roll,
                        "train_s": t_train, "policy": str(m.out / POLICY), "log": m.log})
        return out


def _diff(a, b, prefix=""):
    keys = set(a) | set(b)
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            yield from _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            yield f"{prefix}{k}: {va!r} -> {vb!r}"


def train(cfg=None, out="out/train", resume=False, progress=True, stop_after=None, engine=None):
    """Run (or resume) one DAgger run; returns a summary dict. Refuses to overwrite an existing run.
    The rollouts run on `engine` (microsim.batch.engine; default: this process)."""
    cfg = cfg or tconfig.TrainConfig()
    return train_group([cfg], [out], out, resume, progress, stop_after, engine)[0]


def train_group(cfgs, outs, out, resume=False, progress=True, stop_after=None, engine=None):
    """Run (or resume) DAgger for several configs of one observation width as one group (checkpoint
    in `out`, each run's files in its own folder of `outs`); returns one summary per run."""
    trainer = Trainer(cfgs, outs, out, progress, engine)
    if resume:
        trainer.load()
    elif (Path(out) / CHECKPOINT).exists():
        raise ConfigError(f"--out {out} already holds a training run; pass --resume to continue it or choose "
                          "another --out")
    return trainer.run(stop_after=stop_after)
