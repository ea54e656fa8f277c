"""controllers/compiled.py's cache key: a compiled function's cached machine
code is reused only while every compiled source is byte for byte the one it
was built from (numba alone keys it on the function's own file)."""

from __future__ import annotations

import importlib.util
import re
import shutil
import sys
from pathlib import Path

import pytest
from kernel_params import needs_numba

from controllers import compiled

ROOT = Path(compiled.__file__).resolve().parent.parent


def compiled_files(root: Path) -> list[Path]:
    return sorted({path for pattern in compiled.COMPILED_SOURCES for path in root.glob(pattern)})


def test_the_key_covers_every_module_with_compiled_code() -> None:
    """Every module of mjsim/ whose source holds compiled code (it imports
    numba or calls ``jit``) is one of the keyed sources; controllers/ is
    keyed whole. (Python that only calls compiled functions is not cached.)"""
    keyed = set(compiled_files(ROOT))
    users = [path for path in sorted((ROOT / "mjsim").glob("*.py"))
             if re.search(r"^\s*(import numba|from numba\b)|\bjit\(|numba\.(njit|cfunc)",
                          path.read_text(), re.MULTILINE)]
    assert (ROOT / "mjsim" / "fused_sample.py") in users  # the search finds what it must
    assert [path for path in users if path not in keyed] == []
    assert len(list((ROOT / "controllers").glob("*.py"))) == len(
        [path for path in keyed if path.parent.name == "controllers"])


def test_the_key_changes_with_any_keyed_byte_and_only_then(tmp_path: Path) -> None:
    for path in compiled_files(ROOT):
        target = tmp_path / path.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)
    assert compiled.sources_key(tmp_path) == compiled.SOURCES_KEY
    (tmp_path / "mjsim" / "cli.py").write_text("# not a compiled source\n")
    assert compiled.sources_key(tmp_path) == compiled.SOURCES_KEY
    for relative in ("controllers/flight_compiled.py", "mjsim/step_callback.py"):
        path = tmp_path / relative
        original = path.read_bytes()
        path.write_bytes(original + b"\n")
        assert compiled.sources_key(tmp_path) != compiled.SOURCES_KEY, relative
        path.write_bytes(original)
    assert compiled.sources_key(tmp_path) == compiled.SOURCES_KEY


@needs_numba
def test_a_cached_function_is_reused_under_its_key_and_rebuilt_under_another(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A function of a fresh module file, compiled by ``jit``: a second
    dispatcher loads it from the disk cache under the same key, and compiles
    it again (a cache miss) once the key has changed."""
    source = tmp_path / "keyed_module.py"
    source.write_text("def twice(x):\n    return 2.0 * x\n")
    spec = importlib.util.spec_from_file_location("keyed_module", source)
    module = importlib.util.module_from_spec(spec)
    sys.modules["keyed_module"] = module
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    try:
        spec.loader.exec_module(module)

        def stats(key: str) -> tuple[int, int]:
            monkeypatch.setattr(compiled, "SOURCES_KEY", key)
            dispatcher = compiled.jit(module.twice)
            assert dispatcher(1.5) == 3.0
            return sum(dispatcher.stats.cache_hits.values()), sum(
                dispatcher.stats.cache_misses.values())

        assert stats("a" * 64) == (0, 1)  # compiled, and saved
        assert stats("a" * 64) == (1, 0)  # loaded
        assert stats("b" * 64) == (0, 1)  # another key: compiled again
        assert stats("b" * 64) == (1, 0)
    finally:
        sys.modules.pop("keyed_module", None)
