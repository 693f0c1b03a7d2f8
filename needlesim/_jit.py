"""numba, loaded only when a compiled function is first called from Python.

Importing numba costs ~0.17 s and loading its cache for the first call another ~0.4 s.
A run on the ahead-of-time kernel (:mod:`needlesim.loop.aot`) calls no JIT-compiled
function, so it should pay neither. Modules therefore declare their compiled functions
with :func:`jit` instead of ``numba.njit``: at import it records the function; the
first call of any of them imports numba, makes the real dispatchers of *all* recorded
functions, and puts them in place of the placeholders in every needlesim module's
globals. From then on numba sees only real dispatchers when it types one function
calling another (``core.law`` inside the kernel), and Python callers that kept a
placeholder are forwarded to the dispatcher.
"""

from __future__ import annotations

import sys
import threading

_pending: list[Lazy] = []
_lock = threading.Lock()
_numba = None  # the numba module, once loaded


class _Prange:
    """Stands for ``numba.prange`` in a module's globals until numba is loaded."""

    def __repr__(self) -> str:
        return "needlesim._jit.prange (numba.prange once numba is loaded)"


prange = _PRANGE = _Prange()


class Lazy:
    """A function to be compiled with ``numba.njit(**options)`` at the first call."""

    def __init__(self, fn, options: dict):
        self.py_func = fn
        self.options = options
        self.dispatcher = None
        self.__name__ = fn.__name__
        self.__qualname__ = fn.__qualname__
        self.__doc__ = fn.__doc__
        self.__module__ = fn.__module__
        self.__wrapped__ = fn

    def __call__(self, *args, **kwargs):
        return compiled(self)(*args, **kwargs)

    def __getattr__(self, name):  # a dispatcher's public attributes: signatures, ...
        if name.startswith("_"):  # not for probes such as IPython's _repr_html_
            raise AttributeError(name)
        return getattr(compiled(self), name)

    def __reduce__(self):  # pickled by name, as numba pickles its dispatchers
        return _lookup, (self.__module__, self.__qualname__)

    def __repr__(self) -> str:
        state = "compiled" if self.dispatcher is not None else "numba not loaded"
        return f"<needlesim._jit.Lazy {self.__qualname__} ({state})>"


def _lookup(module: str, qualname: str):
    """A module's object by its qualified name (what a pickled placeholder holds)."""
    import importlib

    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def jit(fn=None, **options):
    """``numba.njit(**options)`` deferred to the first call (see the module's docstring);
    once numba is loaded, the real dispatcher at once."""

    def wrap(f):
        with _lock:  # (load() holds the lock while it swaps)
            if _numba is not None:
                return _numba.njit(**options)(f)
            lazy = Lazy(f, options)
            _pending.append(lazy)
        return lazy

    return wrap if fn is None else wrap(fn)


def compiled(f):
    """The numba dispatcher of ``f`` (a :class:`Lazy` or already a dispatcher); loads
    numba and swaps every placeholder for its dispatcher on the first use."""
    if not isinstance(f, Lazy):
        return f
    if f.dispatcher is None:
        load()
    return f.dispatcher


def load():
    """Import numba, compile-on-demand dispatchers for every recorded function, and put
    them (and numba.prange) in place of the placeholders in needlesim's modules."""
    global _numba
    with _lock:
        if _numba is None:
            import numba

            for lazy in _pending:
                lazy.dispatcher = numba.njit(**lazy.options)(lazy.py_func)
            _swap(numba)
            _pending.clear()
            _numba = numba
            # a module imported from now on gets the real prange from here
            globals()["prange"] = numba.prange
    return _numba


def _swap(numba) -> None:
    for name, mod in list(sys.modules.items()):
        if (
            mod is None
            or name == __name__
            or not (name == "needlesim" or name.startswith("needlesim."))
        ):
            continue
        g = vars(mod)
        for key, value in list(g.items()):
            if isinstance(value, Lazy) and value.dispatcher is not None:
                g[key] = value.dispatcher
            elif value is _PRANGE:
                g[key] = numba.prange


def loaded() -> bool:
    """Whether numba has been imported by needlesim (for the tests and benchmarks)."""
    return _numba is not None
