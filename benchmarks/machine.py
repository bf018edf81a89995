"""The machine a benchmark ran on: CPU, cores, library versions, load, thread settings, git revision."""
import os
import platform
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np

# settings that change how numba's threads behave (OMP_WAIT_POLICY=passive, for one, stops idle
# OpenMP workers spinning, which matters on a loaded machine)
ENV_KEYS = ("NUMBA_NUM_THREADS", "NUMBA_THREADING_LAYER", "OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT",
            "KMP_BLOCKTIME", "NUMBA_DISABLE_JIT")


def _cpuinfo():
    model, phys = None, set()
    try:
        cur = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines() + [""]:
            if not line.strip():
                if "physical id" in cur or "core id" in cur:
                    phys.add((cur.get("physical id"), cur.get("core id")))
                cur = {}
                continue
            k, _, v = line.partition(":")
            k, v = k.strip(), v.strip()
            cur[k] = v
            if k == "model name" and model is None:
                model = v
    except OSError:
        pass
    return model or platform.processor() or "unknown", len(phys) or None


def load_average():
    """The 1, 5 and 15 minute load averages, or None where the platform has none."""
    try:
        return list(os.getloadavg())
    except (AttributeError, OSError):
        return None


def git_revision(root=None):
    """(commit, has uncommitted changes) of the working tree at root (default this checkout), or
    (None, None) outside git."""
    root = Path(__file__).resolve().parent.parent if root is None else Path(root)
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        # outputs are not the code measured: a refresh rewrites the benchmarks' own, a study its results/
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":!benchmarks/results", ":!benchmarks/RESULTS.md", ":!results"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None, None
    if rev.returncode != 0:
        return None, None
    return rev.stdout.strip(), bool(dirty.stdout.strip())


def machine_info(threads_measured=(), load=None):
    """CPU, cores, library versions and thread settings, for the JSON header.

    load: the load averages to report (load_average() taken when the run started); default now."""
    model, physical = _cpuinfo()
    commit, dirty = git_revision()
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel region has run yet
        layer = None
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "cpu_model": model,
        "logical_cores": os.cpu_count(),
        "physical_cores": physical,
        "usable_cores": affinity,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "numba": numba.__version__,
        "numpy": np.__version__,
        "numba_num_threads_max": numba.config.NUMBA_NUM_THREADS,
        "numba_threading_layer": layer,
        "threads_measured": sorted(set(int(t) for t in threads_measured)),
        "load_average_1_5_15min": load_average() if load is None else load,
        "env": {k: os.environ[k] for k in ENV_KEYS if k in os.environ},
        "git_commit": commit,
        "git_dirty": dirty,
    }


def thread_counts(requested):
    """The requested thread counts that this machine can run, deduplicated, in order."""
    out = []
    for t in requested:
        t = max(1, min(int(t), numba.config.NUMBA_NUM_THREADS))
        if t not in out:
            out.append(t)
    return out
