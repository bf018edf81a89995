"""Save and load full states (random streams included) as .npz, and a warm-up cache keyed by config.

A run continued from a snapshot is bit-identical to the uninterrupted run, because every bit
the step reads (positions, lane lists, free stack, queues, AV credits, generator state, step
counter, accumulators) is in the State.
"""
import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from microsim.errors import SnapshotError
from microsim.config import AVConfig, EnergyConfig, ObsConfig
from microsim.overrides import to_dict
from microsim.jit_cache import source_hash
from microsim.accumulators import NACC
from microsim.io import write_npz
from microsim.state import State, scenarios_of

SNAPSHOT_VERSION = 8  # bump whenever the step's semantics change, so stale cached warm-ups are not reused


def save(path, state, b=None, meta=None):
    """Write the state (or scenario b of it) atomically to path (.npz)."""
    arrays = (scenarios_of(state, b) if b is not None else state)._asdict()
    arrays["_meta"] = np.array(json.dumps({"version": SNAPSHOT_VERSION, **(meta or {})}))
    write_npz(path, **arrays)


def load(path):
    """(State, meta) from a snapshot file; raises SnapshotError on a corrupt or foreign file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["_meta"]))
            arrays = {f: z[f] for f in State._fields}
    except (OSError, KeyError, ValueError) as e:
        raise SnapshotError(f"snapshot {path} is unreadable: {e}") from None
    if meta.get("version") != SNAPSHOT_VERSION:
        raise SnapshotError(f"snapshot {path} has version {meta.get('version')}, this code reads {SNAPSHOT_VERSION}")
    if arrays["acc"].shape[-1] != NACC:
        raise SnapshotError(f"snapshot {path} has {arrays['acc'].shape[-1]} accumulators, this code has {NACC}")
    return State(**arrays), meta


def concat(states):
    """One batch state from single-scenario states of equal shape."""
    return State(*(np.concatenate([getattr(s, f) for s in states]) for f in State._fields))


def warmup_key(cfg):
    """Hash of everything that shapes the warm-up (AV, observation, energy, horizon, record and metrics
    settings do not: no metric is summed before the window)."""
    base = replace(cfg, name="", av=AVConfig(), energy=EnergyConfig(), obs=ObsConfig(),
                   sim=replace(cfg.sim, horizon=1.0, record_every=0.0, metrics="full"))
    # the source hash retires every cached warm-up whenever the simulator's code changes
    blob = json.dumps({"v": SNAPSHOT_VERSION, "code": source_hash(), "cfg": to_dict(base)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def cache_dir():
    return Path(os.environ.get("MICROSIM_CACHE", Path.home() / ".cache" / "microsim")) / "warmup"


def load_warmup(key):
    """The cached end-of-warm-up State of a warm-up key, or None (a missing, stale or broken entry:
    it is rebuilt by its caller, never used)."""
    path = cache_dir() / f"{key}.npz"
    if not path.exists():
        return None
    try:
        return load(path)[0]
    except SnapshotError:
        return None


def save_warmup(key, state, b=None):
    """Cache an end-of-warm-up State (or scenario b of a batch) under its warm-up key."""
    save(cache_dir() / f"{key}.npz", state, b, {"key": key})
