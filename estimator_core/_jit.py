"""One switch for compiling the numerical kernels with numba.

The kernels are plain Python written in numba's subset. Setting ``NUMBA_DISABLE_JIT=1`` (numba's
own switch) runs the very same source uncompiled; every dispatcher also keeps the uncompiled
function as ``.py_func``, which the tests use to check compiled against uncompiled results.
"""

import hashlib
import os
import shutil
import time
from pathlib import Path

import numba
from numba import njit as _numba_njit

_PACKAGES = ("estimator_core", "rig_emulator")
_ROOT = Path(__file__).resolve().parents[1]


def kernel_sources() -> list[Path]:
    """Every module that may hold kernels: the .py files of estimator_core and rig_emulator and
    of all their subpackages, in a fixed order (what the cache key, the figures stamp and the
    borrowing test walk)."""
    return [p for pkg in _PACKAGES for p in sorted((_ROOT / pkg).rglob("*.py"))]


def source_hash(extra: tuple[str, ...] = ()) -> str:
    """Hash (path relative to the repository and content) of every module of
    :func:`kernel_sources` and of the ``extra`` files (paths relative to the repository root).
    The numba cache key and, with the figures module, the stamp of docs/figures.json
    (``server.studies.figures.stamp_hash``). A moved module changes it as an edited one does."""
    h = hashlib.sha256()
    for path in kernel_sources() + [_ROOT / e for e in extra]:
        h.update(path.relative_to(_ROOT).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _kernel_source_hash() -> str:
    """Hash of every module that holds kernels. Numba's cache checks only the source file of
    the function it caches, so an edited callee in another module would leave its callers'
    cached machine code stale; keying the cache directory by all kernel sources avoids that."""
    return source_hash()


_STALE_CACHE_S = 86400.0


def _unused_for(directory: Path) -> float:
    """Seconds since anything in ``directory`` (one level deep) was last written."""
    try:
        stamps = [directory.stat().st_mtime] + [p.stat().st_mtime for p in directory.iterdir()]
    except OSError:
        return 0.0
    return time.time() - max(stamps)


def _configure_cache() -> None:
    """Cache under $NUMBA_CACHE_DIR (or .numba_cache/ beside the packages)/<source hash>;
    sibling directories of other sources are removed once unused for a day (a process still
    running an older source -- a long figures run beside an edit -- keeps writing to its own
    directory; removing it at once made numba fail in that process)."""
    root = _ROOT
    base = Path(os.environ.get("NUMBA_CACHE_DIR") or root / ".numba_cache")
    target = base / _kernel_source_hash()
    try:
        target.mkdir(parents=True, exist_ok=True)
        if base == root / ".numba_cache":
            for old in base.iterdir():
                if old.is_dir() and old != target and _unused_for(old) > _STALE_CACHE_S:
                    shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return  # read-only tree: numba falls back to its own locations
    numba.config.CACHE_DIR = str(target)


_configure_cache()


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
