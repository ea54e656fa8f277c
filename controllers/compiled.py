"""numba, when it is installed: the one switch of every compiled kernel here.

The compiled kernels (:mod:`controllers.flight_compiled`,
:mod:`controllers.convex_compiled`, :mod:`controllers.certificate_compiled`)
are their Python versions compiled operation for operation: no fastmath, so
IEEE arithmetic as written, and ``error_model="numpy"``, so a degenerate
state gives inf or NaN instead of raising. numba is optional (the ``[fast]``
extra); without it, or with ``NUMBA_DISABLE_JIT=1``, :data:`COMPILED_AVAILABLE`
is False and the callers keep the Python versions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

try:
    import numba
except ImportError:  # the optional [fast] extra is not installed
    numba = None

COMPILED_AVAILABLE = numba is not None and not numba.config.DISABLE_JIT
"""True when numba is importable and compiles."""

F = TypeVar("F", bound=Callable)


def jit(function: F) -> F:
    """``function`` compiled by numba (machine code cached under __pycache__)."""
    return numba.njit(cache=True, error_model="numpy")(function)
