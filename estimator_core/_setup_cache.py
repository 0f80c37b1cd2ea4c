"""On-disk cache of per-configuration setup results (the modal basis), beside the numba cache.

Computing a configuration's modal basis (scipy ``eigh`` of the 200-element beam) takes 15 ms to
several seconds (OpenBLAS threads spinning when the cores are busy), and every process -- the
CLI, the loop process, each test worker -- would compute it again. Results are stored as
``.npz`` files (no pickle) under ``$FLEXRIG_SETUP_CACHE_DIR`` (or ``.setup_cache/`` beside the
packages) ``/<hash of the code that computes them>/<hash of the configuration>.npz``, so an
edit of that code or another numpy/scipy starts a fresh directory; sibling directories of older
code are removed (default location only). Writes go to a temporary file renamed into place, so
concurrent processes never read a partial file; a read-only tree, a missing or corrupt file is
not an error -- the result is then computed (and the cache skipped).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

ENV_VAR = "FLEXRIG_SETUP_CACHE_DIR"
_ROOT = Path(__file__).resolve().parents[1]
_PACKAGE = Path(__file__).resolve().parent
_DEFAULT_BASE = _ROOT / ".setup_cache"
_dirs: dict[tuple[str, tuple[str, ...]], Path | None] = {}


def _code_hash(sources: tuple[str, ...]) -> str:
    import scipy

    h = hashlib.sha256(f"numpy {np.__version__} scipy {scipy.__version__}".encode())
    for name in sources:
        path = _PACKAGE / name
        h.update(name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir(sources: tuple[str, ...]) -> Path | None:
    """The directory for results computed by the modules ``sources`` (paths relative to
    estimator_core/), created on first use; None when it cannot be created (read-only tree)."""
    base = Path(os.environ.get(ENV_VAR) or _DEFAULT_BASE)
    if (str(base), sources) in _dirs:
        return _dirs[str(base), sources]
    target = base / _code_hash(sources)
    try:
        target.mkdir(parents=True, exist_ok=True)
        if base == _DEFAULT_BASE:
            for old in base.iterdir():
                if old.is_dir() and old != target:
                    shutil.rmtree(old, ignore_errors=True)
    except OSError:
        target = None
    _dirs[str(base), sources] = target
    return target


def blas_environment() -> tuple:
    """What sets the number of BLAS threads. LAPACK results differ in the last bits with it
    (and the modal basis's residual-flexibility terms amplify that), so it is part of a key:
    a cached result is exactly what this process would compute."""
    env = tuple(os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS",
                                             "OMP_NUM_THREADS", "MKL_NUM_THREADS"))
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = None
    return (*env, os.cpu_count(), cpus)


def key_digest(*parts: object) -> str:
    """Hash of a configuration (``repr`` of each part: exact for floats)."""
    text = "|".join(repr(p) for p in parts)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load(sources: tuple[str, ...], digest: str) -> dict[str, np.ndarray] | None:
    """The arrays stored for ``digest``, or None (not cached, unreadable, corrupt)."""
    d = cache_dir(sources)
    if d is None:
        return None
    try:
        with np.load(d / f"{digest}.npz", allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except FileNotFoundError:
        return None
    except Exception:  # a damaged entry is recomputed (and overwritten)
        return None


def save(sources: tuple[str, ...], digest: str, arrays: dict[str, np.ndarray]) -> None:
    """Store ``arrays`` for ``digest`` (atomically; silently skipped when not writable)."""
    d = cache_dir(sources)
    if d is None:
        return
    tmp = d / f"{digest}.{uuid.uuid4().hex[:12]}.tmp.npz"
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, d / f"{digest}.npz")
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
