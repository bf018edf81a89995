"""Where numba keeps compiled kernels: a folder keyed by a hash of this project's source.

numba's own cache only checks the modification time of the file that defines a function, not
of the modules it imports, so editing a shared constant (an accumulator column, a parameter
index) would silently reuse stale machine code. Keying the cache folder by every source file
of controllers/, microsim/ and imitation/ makes any edit recompile everything once.
An explicit NUMBA_CACHE_DIR from the user is respected.
"""
import functools
import hashlib
import os
from pathlib import Path

_PACKAGES = ("controllers", "microsim", "imitation")


@functools.lru_cache(maxsize=1)
def source_hash():
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def configure():
    # idle OpenMP workers otherwise spin, which starves other processes on a 2-core machine
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    import numba
    base = Path(os.environ.get("MICROSIM_JIT_CACHE", Path.home() / ".cache" / "microsim" / "numba"))
    here = base / source_hash()
    numba.config.CACHE_DIR = str(here)


def prune_old(n_keep=4):
    """Remove all but the n_keep most recently used cache folders (older source versions). The
    command-line tools call it; importing the package deletes nothing."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    base = Path(os.environ.get("MICROSIM_JIT_CACHE", Path.home() / ".cache" / "microsim" / "numba"))
    _prune(base, base / source_hash(), n_keep)


def _prune(base, keep, n_keep=4):
    """Remove all but the n_keep most recently used cache folders (older source versions)."""
    import shutil
    try:
        dirs = sorted((d for d in base.iterdir() if d.is_dir() and d != keep), key=lambda d: d.stat().st_mtime)
    except OSError:
        return
    for d in dirs[:max(0, len(dirs) - (n_keep - 1))]:
        shutil.rmtree(d, ignore_errors=True)
