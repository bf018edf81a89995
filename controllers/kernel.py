"""The options of the project's compiled kernels: `@kernel` is numba's njit with them.

- cache: compiled machine code is kept on disk. The controllers' functions are leaves (they
  call nothing compiled from another file), so numba's own cache beside the source, keyed by
  the file's modification time, is always current for them. The simulator's kernels, which
  call them, use microsim/jit_cache.py's `kernel`: the same options, in a source-keyed folder.
- error_model "numpy": a float division by zero gives inf or nan, as in numpy, instead of
  raising. numba's default ("python") tests the divisor of every division and branches to an
  exception; without those tests the noisy ring steps faster (docs/performance-log.md). No kernel divides by a
  value that can be zero (configs are validated, gaps are floored).
"""
import numba as nb

KERNEL_OPTIONS = {"cache": True, "error_model": "numpy"}

kernel = nb.njit(**KERNEL_OPTIONS)
