"""Optional numba compilation.

The physics is written in the numba-compatible subset of Python so the offline
build and the plant emulator can be compiled when the ``tools`` extra is
installed. Without numba (or with ``QEMPC_NO_JIT=1``) the same functions run as
plain Python, which is what a vehicle-side install without compilers gets.
"""
from __future__ import annotations

import os

try:  # pragma: no cover - depends on the installed extras
    if os.environ.get("QEMPC_NO_JIT") == "1":
        raise ImportError("disabled by QEMPC_NO_JIT")
    from numba import njit as _njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _njit = None
    HAVE_NUMBA = False


def njit(*args, **kwargs):
    """``numba.njit(cache=True)`` when numba is available, else the identity."""
    if _njit is None:
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda f: f
    kwargs.setdefault("cache", True)
    return _njit(*args, **kwargs)
