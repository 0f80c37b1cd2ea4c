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


def njit_borrowing(func=None, **options):
    """:func:`njit` for allocation-free *entry points* called from Python, with numba's
    reference counting (NRT) switched off.

    Numba otherwise increments and decrements an atomic reference count for every array inside
    every tuple argument of every call (the model constants alone hold 17 arrays); on the
    estimator's small matrices that bookkeeping was ~45 % of a step. Without NRT all arrays
    are borrowed from the caller for the duration of the call. The flag is inherited by every
    kernel the entry point calls, so numba refuses to compile anything below it that allocates
    -- the allocation-free discipline is checked by the compiler. Outputs are preallocated by
    the Python caller.
    """
    options["_nrt"] = False
    return njit(func, **options)
