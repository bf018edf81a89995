"""A DAgger run's folder: the names of its files, and its progress file (progress.json: the
epochs done of those planned, rewritten after every epoch), written and read only here. Torch-free,
so the study's scheduler reads it without importing the trainer."""
import json
from pathlib import Path

from microsim.io import write_json

CHECKPOINT = "checkpoint.pt"   # the group's parameters, Adam moments, generators (in the group's folder)
POLICY = "policy.npz"          # the run's latest policy, microsim.policy_file
PROGRESS = "progress.json"     # {"epoch": epochs done, "epochs": epochs planned}
TRAIN_LOG = "train_log.json"   # the run's per-epoch log and its group's rollout and training seconds, at the end


def write_progress(run_dir, epoch, epochs):
    write_json(Path(run_dir) / PROGRESS, {"epoch": epoch, "epochs": epochs})


def read_progress(run_dir):
    """The run's progress {"epoch", "epochs"}, or None where it has none it can read (not started
    yet; the checkpoint, not this file, is what a resumed run continues from)."""
    try:
        return json.loads((Path(run_dir) / PROGRESS).read_text())
    except (OSError, ValueError):
        return None


def epochs_done(run_dir):
    p = read_progress(run_dir)
    return 0 if p is None else p["epoch"]


def is_trained(run_dir, epochs):
    """Whether the run reports `epochs` DAgger epochs done and has its policy file."""
    p = read_progress(run_dir)
    return p is not None and p["epoch"] >= epochs and (Path(run_dir) / POLICY).exists()
