"""Compiled kernels that cannot go stale.

numba caches a compiled function on disk keyed by its *own* source file's timestamp. The
stage kernel (:mod:`cdl_el.learner.kernels`) inlines and calls functions of
:mod:`~cdl_el.learner.controller`, :mod:`~cdl_el.learner.estimator` and
:mod:`~cdl_el.learner.rbf`, so an edit there would silently leave the old law in the
kernel's cache. Here the cache is tied to a fingerprint of every source file of the
learner: when any of them changes, the learner's cached kernels are dropped before they
are loaded, and the next run compiles the code as it is.
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path
from types import ModuleType

#: The stamp file, next to numba's cache files, holding the fingerprint they belong to.
STAMP = "cdl_el_learner.stamp"


def fingerprint() -> str:
    """SHA-256 of the learner's source files (names and contents)."""
    folder = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def cache_folders(modules: list[ModuleType]) -> set[Path]:
    """The folders numba caches the modules' compiled functions in."""
    folders = set()
    for module in modules:
        for value in vars(module).values():
            cache = getattr(value, "_cache", None)
            path = getattr(cache, "_cache_path", None)
            if path is not None and getattr(value, "py_func", None) is not None and \
                    value.py_func.__module__ == module.__name__:
                folders.add(Path(path))
    return folders


def ensure_fresh(modules: list[ModuleType]) -> bool:
    """Drop the modules' cached kernels unless they were compiled from the learner's current
    sources; True if anything was dropped. Call before the first kernel runs."""
    stamp_value = fingerprint()
    names = {m.__name__.rsplit(".", 1)[-1] for m in modules}
    dropped = False
    for folder in cache_folders(modules):
        stamp = folder / STAMP
        with contextlib.suppress(OSError):
            if stamp.read_text() == stamp_value:
                continue
        for path in list(folder.glob("*.nbi")) + list(folder.glob("*.nbc")):
            if path.name.split(".", 1)[0] in names:
                with contextlib.suppress(OSError):
                    path.unlink()
                    dropped = True
        with contextlib.suppress(OSError):  # a read-only cache location is numba's problem
            folder.mkdir(parents=True, exist_ok=True)
            stamp.write_text(stamp_value)
    return dropped
