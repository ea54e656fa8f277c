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

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

try:
    import numba
except ImportError:  # the optional [fast] extra is not installed
    numba = None

COMPILED_AVAILABLE = numba is not None and not numba.config.DISABLE_JIT
"""True when numba is importable and compiles."""

F = TypeVar("F", bound=Callable)

COMPILED_SOURCES = ("controllers/*.py", "mjsim/step_callback.py", "mjsim/sample_reader.py",
                    "mjsim/fused_sample.py")
"""The package's sources that compiled code is built from (globs under the
folder that holds ``controllers/`` and ``mjsim/``): every module with a
compiled function, and every module whose functions or constants one
calls or reads (tests/test_compiled.py checks that none is missing)."""


def sources_key(root: Path | None = None) -> str:
    """A SHA-256 over the :data:`COMPILED_SOURCES` files under ``root`` (by
    default this package's parent folder), their paths and their bytes."""
    root = Path(__file__).resolve().parent.parent if root is None else root
    digest = hashlib.sha256()
    for pattern in COMPILED_SOURCES:
        for path in sorted(root.glob(pattern)):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


SOURCES_KEY = sources_key()
"""The sources the compiled functions of this process are built from."""


def _keyed_cache() -> type | None:
    """numba's function cache with :data:`SOURCES_KEY` in each entry's source
    stamp, or None where numba's caching classes are not the ones this
    knows (then :func:`jit` compiles without a cache)."""
    try:
        from numba.core import caching
        locators = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator,
                    caching.UserWideCacheLocator)
        base_impl, base_cache = caching.CompileResultCacheImpl, caching.FunctionCache
    except (ImportError, AttributeError):
        return None

    def keyed(locator: type) -> type:
        def get_source_stamp(self):  # numba's stamp of the function's file, and the key
            return (locator.get_source_stamp(self), SOURCES_KEY)
        return type("Keyed" + locator.__name__, (locator,), {"get_source_stamp": get_source_stamp})

    impl = type("KeyedCacheImpl", (base_impl,), {"_locator_classes": [keyed(c) for c in locators]})
    return type("KeyedFunctionCache", (base_cache,), {"_impl_class": impl})


_KEYED_CACHE = _keyed_cache() if COMPILED_AVAILABLE else None


def jit(function: F) -> F:
    """``function`` compiled by numba, its machine code cached on disk
    (under __pycache__) and keyed on :data:`SOURCES_KEY`.

    numba keys a cached function on its own file only: a compiled function
    that calls one from another module would load its old machine code
    after that module changed (and read a changed context layout at its old
    offsets). With the key in every entry's stamp, an edit of any compiled
    source recompiles them all on first use.
    """
    dispatcher = numba.njit(error_model="numpy")(function)
    if _KEYED_CACHE is not None:
        dispatcher._cache = _KEYED_CACHE(function)  # what Dispatcher.enable_caching sets
    return dispatcher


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
