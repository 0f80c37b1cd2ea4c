"""One switch for compiling the numerical kernels with numba.

The kernels are plain Python written in numba's subset. Setting ``NUMBA_DISABLE_JIT=1`` (numba's
own switch) runs the very same source uncompiled; every dispatcher also keeps the uncompiled
function as ``.py_func``, which the tests use to check compiled against uncompiled results.
"""

from numba import njit as _numba_njit


def njit(func=None, **options):
    """``numba.njit`` with the project's defaults (on-disk cache, IEEE semantics)."""
    options.setdefault("cache", True)
    options.setdefault("fastmath", False)
    options.setdefault("error_model", "numpy")
    if func is None:
        return lambda f: _numba_njit(**options)(f)
    return _numba_njit(**options)(func)
