"""The core's kernels: written once in plain Python, run compiled by numba or as they are.

:func:`njit` (the decorator of every core kernel) wraps a function in a :class:`Kernel` and imports
nothing: calling the kernel runs numba's compiled function, numba being imported and the kernel
compiled (or loaded from the on-disk cache) at the first such call; :attr:`Kernel.plain` runs the same
source as plain Python, on the same arrays, its callee kernels plain too.  Its callers hand it the arrays
as memoryviews (the 2-D ones that a kernel takes row by row as lists of rows, :func:`plain_rows`): an item
is then read as a Python float and written in place, in a fraction of the time of a numpy scalar, and
Python's float arithmetic is the same IEEE double arithmetic.  The two perform the same
IEEE operations in the same order (numba compiles without fast-math, so without FMA contraction or
reassociation; the kernels take square roots with ``math.sqrt`` and round with ``np.rint``, which
round as numba's ``llvm.sqrt`` and ``llvm.rint`` do), so they give the same bits.  A path that calls the
kernels a few thousand times (the ideal-AC reference run) takes the plain ones and never loads numba;
the servo-rate paths (the fused reference loop, the rig's nodes) take the compiled ones.

Numba's on-disk cache, invalidated by any change to any core module: numba keys a cached function on
its own source file only, but a compiled kernel carries the code of every kernel it calls (the fused
servo loop inlines the building's, the actuators', the instruments' and the AC's kernels).  Edited
there, such a callee would leave a stale kernel in the cache -- and a reference run that no longer
equals the rig.  The locator installed with numba stamps every cached core function with a digest of
all of ``pdtm_ros/core/*.py`` instead; so is every cached function of the compiled servo path
(``pdtm_ros/ros/compiled``), whose loops call the core's kernels, stamped with that folder as well.  (It
subclasses a class of ``numba.core.caching``, an internal module: numba is pinned in requirements.txt.)
"""
from __future__ import annotations

import functools
import sys
import threading
import types
from pathlib import Path

CORE = Path(__file__).resolve().parent
STAMPED = (CORE, CORE.parent / "ros" / "compiled")  # folders whose cached kernels carry the core's code
_numba = None  # the numba module, once a kernel has run compiled in this process
_loading = threading.Lock()  # (a node's threads may call their first compiled kernels at once)


def _core_digest() -> bytes:
    import hashlib  # (numba's path only)

    h = hashlib.sha256()
    for folder in STAMPED:
        for path in sorted(folder.glob("*.py")):
            h.update(f"{folder.name}/{path.name}".encode())
            h.update(path.read_bytes())
    return h.digest()


def _without(names: tuple[str, ...]):
    """Of ``names``, those not imported yet, made unimportable (``sys.modules[name] = None``) until
    :func:`_restore`."""
    absent = tuple(name for name in names if name not in sys.modules)
    for name in absent:
        sys.modules[name] = None
    return absent


def _restore(absent: tuple[str, ...]) -> None:
    for name in absent:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


def load_numba():
    """Import numba with the core's cache locator installed (once a process) and return it.

    Two optional imports of numba's are left out when nothing in the process has made them yet: coverage
    (numba reports compiled lines to an *active* coverage run; a run that measures this process imports
    coverage before anything else) and scipy's BLAS, which numba's registries probe once, when they load,
    only to choose how ``np.convolve``/``np.correlate`` multiply (scipy.linalg, and the numpy.f2py its array
    API shim loads, are a large share of numba's start-up; no core kernel calls a BLAS routine, and np.dot
    still finds scipy's BLAS when a kernel compiled later wants it)."""
    global _numba
    with _loading:
        if _numba is None:
            _numba = _load()
    return _numba


def _load():
    absent = _without(("coverage",))
    try:
        import numba
    finally:
        _restore(absent)
    from numba.core import caching
    from numba.core.registry import cpu_target
    from numba.core.typing.typeof import typeof_impl

    absent = _without(("scipy.linalg.cython_blas",))
    try:
        cpu_target.target_context.refresh()  # what a first compile or cache load would do, here
    finally:
        _restore(absent)

    class CoreCacheLocator(caching.InTreeCacheLocator):
        """In-tree cache (``__pycache__``) for functions defined in the STAMPED folders, stamped with all
        of them."""

        _digest: bytes | None = None

        def get_source_stamp(self):
            if CoreCacheLocator._digest is None:
                CoreCacheLocator._digest = _core_digest()
            return CoreCacheLocator._digest

        @classmethod
        def from_function(cls, py_func, py_file):
            if Path(py_file).resolve().parent not in STAMPED:
                return None
            return super().from_function(py_func, py_file)

    caching.CacheImpl._locator_classes.insert(0, CoreCacheLocator)
    # a kernel named in a compiled kernel is typed as its compiled function (the inlined ones are
    # found by numba's inliner through ``py_func`` and ``targetoptions``)
    typeof_impl.register(Kernel)(lambda val, c: typeof_impl(val.compiled, c))
    _numba = numba
    return _numba


class Kernel:
    """A core kernel: ``kernel(...)`` runs it compiled (numba's dispatcher, :attr:`compiled`),
    ``kernel.plain(...)`` as plain Python; same arguments, same results to the bit."""

    def __init__(self, py_func, options: dict):
        functools.update_wrapper(self, py_func)
        self.py_func = py_func
        self.targetoptions = dict(options)  # numba's inliner reads inline= here, as on a dispatcher
        self._compiled = None
        self._plain = None

    def __call__(self, *args):
        return self.compiled(*args)

    @property
    def compiled(self):
        """Numba's dispatcher of the kernel (numba is imported at the first use)."""
        if self._compiled is None:
            self._compiled = load_numba().njit(**self.targetoptions)(self.py_func)
            # from now on a call goes straight to the dispatcher: a class of its own whose __call__ it is
            # (a Python-level __call__ would add a frame to every servo tick's kernel calls in the nodes)
            self.__class__ = type("CompiledKernel", (Kernel,), {"__call__": staticmethod(self._compiled)})
        return self._compiled

    @property
    def plain(self):
        """The kernel as a plain Python function that calls its callee kernels' plain functions."""
        if self._plain is None:
            f = self.py_func
            scope = dict(f.__globals__)
            self._plain = types.FunctionType(f.__code__, scope, f.__name__, f.__defaults__, f.__closure__)
            for name, value in scope.items():
                if isinstance(value, Kernel):
                    scope[name] = value.plain
        return self._plain


def plain_rows(a) -> list:
    """The rows of the 2-D array ``a`` as memoryviews, for a plain kernel that takes ``a[i]`` (a 2-D
    memoryview indexes items, ``a[i, q]``, but has no row views); each reads and writes ``a`` in place."""
    return [memoryview(row) for row in a]


def njit(**options):
    """``@njit(cache=True, ...)``: numba's decorator, deferred (see the module doc); the options are numba's."""
    return lambda py_func: Kernel(py_func, options)


__all__ = ["njit", "Kernel", "load_numba", "plain_rows"]
