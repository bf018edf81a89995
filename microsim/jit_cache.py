"""Where numba keeps the simulator's compiled kernels: a folder keyed by a hash of the source.

numba's own cache only checks the modification time of the file that defines a function, not
of the modules it imports, so editing a shared constant (an accumulator column, a parameter
index) or a controller the step calls would silently reuse stale machine code. `@kernel` here
is controllers' decorator (controllers/kernel.py) with one difference: while numba creates the
dispatcher, its cache folder points at `folder()`, keyed by every source file of controllers/
and microsim/, so any edit there recompiles everything once. numba's setting is restored right
after, so importing the package changes neither numba's configuration nor the environment.
An explicit NUMBA_CACHE_DIR from the user is respected. The command-line tools call
`prune_old` (importing deletes nothing).
"""
import functools
import hashlib
import os
from pathlib import Path

import numba

from controllers.kernel import KERNEL_OPTIONS

_PACKAGES = ("controllers", "microsim")  # everything a kernel can depend on (imitation sits above)
# inside microsim but above every kernel: editing it recompiles nothing (its own kernels, envs/slots.py,
# depend on no other file there, so numba's check of their file keeps them current; the engines, their
# tasks and the sweep hold no kernel)
_ABOVE = ("microsim/envs", "microsim/engine.py", "microsim/tasks.py", "microsim/sweep.py")


@functools.lru_cache(maxsize=1)
def source_hash():
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            if f.relative_to(root).as_posix().startswith(_ABOVE):
                continue
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _base():
    return Path(os.environ.get("MICROSIM_JIT_CACHE", Path.home() / ".cache" / "microsim" / "numba"))


def folder():
    """This source's folder of compiled kernels."""
    return _base() / source_hash()


def kernel(fn=None, **options):
    """numba njit with the project's options (and any extra, e.g. parallel=True), cached in `folder()`."""
    if fn is None:
        return functools.partial(kernel, **options)
    if os.environ.get("NUMBA_CACHE_DIR"):
        return numba.njit(**KERNEL_OPTIONS, **options)(fn)
    before = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(folder())  # read when the dispatcher's cache is created, here
    try:
        return numba.njit(**KERNEL_OPTIONS, **options)(fn)
    finally:
        numba.config.CACHE_DIR = before


def prune_old(n_keep=4):
    """Remove all but the n_keep most recently used cache folders (older source versions)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    _prune(_base(), folder(), n_keep)


def _prune(base, keep, n_keep=4):
    import shutil
    try:
        dirs = sorted((d for d in base.iterdir() if d.is_dir() and d != keep), key=lambda d: d.stat().st_mtime)
    except OSError:
        return
    for d in dirs[:max(0, len(dirs) - (n_keep - 1))]:
        shutil.rmtree(d, ignore_errors=True)
