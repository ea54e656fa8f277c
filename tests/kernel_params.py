"""The flight kernels a test can fly here: the compiled one only where numba
(the ``[fast]`` extra) is installed. Imported by the test modules."""

from __future__ import annotations

import pytest

from controllers.flight_compiled import COMPILED_AVAILABLE

needs_numba = pytest.mark.skipif(not COMPILED_AVAILABLE,
                                 reason="numba (the [fast] extra) is not installed")

KERNELS = ["numpy", pytest.param("compiled", marks=needs_numba)]
"""For ``pytest.mark.parametrize`` over kernel names."""
