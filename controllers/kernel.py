"""The one decorator of the project's compiled kernels: `@kernel` is numba's njit with these options.

- cache: compiled machine code is kept on disk (in a folder keyed by the source, jit_cache.py).
- error_model "numpy": a float division by zero gives inf or nan, as in numpy, instead of
  raising. numba's default ("python") tests the divisor of every division and branches to an
  exception; without those tests the noisy ring steps about 3 % faster. No kernel divides by a
  value that can be zero (configs are validated, gaps are floored).
"""
import numba as nb

KERNEL_OPTIONS = {"cache": True, "error_model": "numpy"}

kernel = nb.njit(**KERNEL_OPTIONS)
