"""Where numba keeps compiled kernels: a folder keyed by a hash of this project's source.

numba's own cache only checks the modification time of the file that defines a function, not
of the modules it imports, so editing a shared constant (an accumulator column, a parameter
index) would silently reuse stale machine code. Keying the cache folder by every source file
of controllers/, microsim/ and imitation/ makes any edit recompile everything once.
An explicit NUMBA_CACHE_DIR from the user is respected.
"""
import hashlib
import os
from pathlib import Path

_PACKAGES = ("controllers", "microsim", "imitation")


def source_hash():
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def configure():
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    import numba
    base = Path(os.environ.get("MICROSIM_JIT_CACHE", Path.home() / ".cache" / "microsim" / "numba"))
    numba.config.CACHE_DIR = str(base / source_hash())
