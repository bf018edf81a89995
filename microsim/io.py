"""Atomic file output: a reader never sees a half-written file, and a failed write leaves nothing."""
import json
import math
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic(path):
    """A temporary path beside `path` (same suffix, so writers that pick a format from it still do),
    renamed onto `path` when the block ends, removed if the block raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _plain(o):
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    return o


def write_text(path, text):
    """Write a text file atomically."""
    with atomic(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj):
    """Write obj as indented JSON, atomically (NaN/inf become null)."""
    write_text(path, json.dumps(_plain(obj), indent=2, allow_nan=False) + "\n")


def write_npz(path, **arrays):
    """Write arrays to an .npz file atomically (uncompressed)."""
    with atomic(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def save_figure(fig, path, dpi=110):
    """Save a matplotlib figure atomically."""
    with atomic(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
