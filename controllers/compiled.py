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


if COMPILED_AVAILABLE:
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    def _pointer_intrinsic(dtype):
        """An intrinsic turning an integer address into a ``dtype*`` (for
        ``numba.carray``): compiled code that takes its arrays by address,
        from an int64 context array, makes one argument of many (numba's
        dispatch costs ~0.2 us per argument)."""

        @_intrinsic
        def pointer_at(typingctx, address):
            if not isinstance(address, _types.Integer):
                return None

            def codegen(context, builder, signature, args):
                return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

            return _types.CPointer(dtype)(address), codegen

        return pointer_at

    float64_at = _pointer_intrinsic(_types.float64)
    """``float64_at(address)``: a ``double*`` in compiled code."""
    int64_at = _pointer_intrinsic(_types.int64)
    int32_at = _pointer_intrinsic(_types.int32)
else:
    float64_at = int64_at = int32_at = None
