"""Numba's on-disk cache for the core, invalidated by any change to any core module.

Numba keys a cached function on its own source file only, but a compiled kernel carries the code of
every ``@njit`` function it calls (the fused servo loop inlines the building's, the actuators', the
instruments' and the AC's kernels).  Edited there, such a callee would leave a stale kernel in the
cache -- and a reference run that no longer equals the rig.  This locator stamps every cached core
function with a digest of all of ``pdtm_ros/core/*.py`` instead.  (It subclasses a class of
``numba.core.caching``, an internal module: numba is pinned in requirements.txt.)

The core's modules take :data:`njit` from here: importing this module installs the locator, before any
``@njit(cache=True)`` below it builds its cache.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from numba import njit
from numba.core import caching

CORE = Path(__file__).resolve().parent


def _core_digest() -> bytes:
    h = hashlib.sha256()
    for path in sorted(CORE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.digest()


class CoreCacheLocator(caching.InTreeCacheLocator):
    """In-tree cache (``__pycache__``) for functions defined in pdtm_ros/core, stamped with the whole core."""

    _digest: bytes | None = None

    def get_source_stamp(self):
        if CoreCacheLocator._digest is None:
            CoreCacheLocator._digest = _core_digest()
        return CoreCacheLocator._digest

    @classmethod
    def from_function(cls, py_func, py_file):
        if Path(py_file).resolve().parent != CORE:
            return None
        return super().from_function(py_func, py_file)


def install() -> None:
    if CoreCacheLocator not in caching.CacheImpl._locator_classes:
        caching.CacheImpl._locator_classes.insert(0, CoreCacheLocator)


install()
__all__ = ["njit", "install"]
