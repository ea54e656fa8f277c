"""What the installed package ships: the MJCF under ``mjsim.models`` and the package lists.

The model tests read the files through :mod:`importlib.resources`, as the
installed code does, so they hold for an editable install and for a wheel
alike (``.ci/run`` runs this file against a freshly installed wheel too). The
metadata tests compare ``pyproject.toml`` with the source tree by walking the
folders and applying setuptools' globs themselves.
"""

from __future__ import annotations

import glob
import tomllib
import xml.etree.ElementTree as ET
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path, PurePosixPath

import mujoco
import pytest

import mjsim
from mjsim.models import QUADROTOR, QUADROTOR_SCENE, model_file, model_files

REPO = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]

FILE_ATTRIBUTES = {"include": "file", "mesh": "file", "texture": "file", "hfield": "file",
                   "skin": "file", "model": "file"}
"""MJCF elements that name a file, and the attribute that holds it."""

ASSET_DIRS = {"mesh": "meshdir", "texture": "texturedir"}
"""<compiler> folder that prefixes an element's file; assetdir for the other assets,
none for <include> (MuJoCo's rules)."""


def walk(folder: Traversable, prefix: str = "") -> dict[str, Traversable]:
    """Every file below ``folder`` by its ``/``-separated relative name."""
    found: dict[str, Traversable] = {}
    for entry in folder.iterdir():
        if entry.name == "__pycache__":
            continue
        if entry.is_dir():
            found.update(walk(entry, f"{prefix}{entry.name}/"))
        else:
            found[prefix + entry.name] = entry
    return found


def referenced_files(name: str) -> list[str]:
    """Shipped-relative names of the files that model file ``name`` refers to."""
    root = ET.fromstring(model_file(name).read_text())
    here = PurePosixPath(name).parent
    compiler = root.find("compiler")
    dirs = {} if compiler is None else compiler.attrib
    out = []
    for element in root.iter():
        attribute = FILE_ATTRIBUTES.get(element.tag)
        if attribute is None or attribute not in element.attrib:
            continue
        prefix = ("" if element.tag == "include"
                  else dirs.get(ASSET_DIRS.get(element.tag, "assetdir"), dirs.get("assetdir", "")))
        out.append(str(here / prefix / element.attrib[attribute]))
    return out


def package_dir(package: str) -> Path:
    """Source folder of ``package`` under setuptools' ``package-dir`` mapping."""
    mapping = SETUPTOOLS.get("package-dir", {})
    parts = package.split(".")
    for cut in range(len(parts), 0, -1):
        head = ".".join(parts[:cut])
        if head in mapping:
            return REPO / mapping[head] / Path(*parts[cut:])
    return REPO / Path(*parts)


# ---------------------------------------------------------------- the shipped models


def test_shipped_models_sit_with_the_installed_code() -> None:
    # A wheel puts them inside mjsim/, an editable install of this tree maps
    # models/ beside it. Anything else mixes two trees (e.g. PYTHONPATH on one
    # checkout, the editable install of another).
    shipped = Path(str(resources.files("mjsim.models")))
    code = Path(mjsim.__file__).resolve().parent
    assert shipped.resolve() in (code / "models", code.parent / "models"), (
        f"mjsim from {code} but mjsim.models from {shipped}: reinstall this tree")


def test_model_files_lists_every_shipped_mjcf() -> None:
    shipped = walk(resources.files("mjsim.models"))
    assert model_files() == sorted(n for n in shipped if n.endswith(".xml"))
    assert {QUADROTOR, QUADROTOR_SCENE} <= set(model_files())
    assert "quadrotor/README.md" in shipped  # the parameters' sources travel with them


@pytest.mark.parametrize("name", model_files())
def test_every_shipped_model_compiles_in_place(name: str) -> None:
    # From the installed location, so relative includes must resolve there.
    with resources.as_file(model_file(name)) as path:
        model = mujoco.MjModel.from_xml_path(str(path))
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "quadrotor") >= 0
    assert model.nu == 4


@pytest.mark.parametrize("name", model_files())
def test_every_file_an_mjcf_references_is_shipped(name: str) -> None:
    shipped = walk(resources.files("mjsim.models"))
    missing = [ref for ref in referenced_files(name) if ref not in shipped]
    assert not missing, f"{name} refers to files the package does not ship: {missing}"


def test_reference_scan_sees_the_include() -> None:
    # Guards the scan above against finding nothing.
    assert referenced_files(QUADROTOR_SCENE) == [QUADROTOR]


def test_shipped_models_are_this_trees_models() -> None:
    for name in model_files():
        assert model_file(name).read_bytes() == (REPO / "models" / name).read_bytes(), name


def test_unknown_model_name_lists_the_shipped_ones() -> None:
    with pytest.raises(FileNotFoundError, match="'quadrotor/nope.xml'.*quadrotor/scene.xml"):
        model_file("quadrotor/nope.xml")


# ---------------------------------------------------------------- pyproject vs source tree


def test_package_list_is_every_package_in_the_tree() -> None:
    # A package left off the list would be missing from the wheel only.
    listed = set(SETUPTOOLS["packages"])
    found = set()
    for top in ("controllers", "mjsim", "mjsim.models"):
        for init in package_dir(top).rglob("__init__.py"):
            found.add(".".join((top, *init.parent.relative_to(package_dir(top)).parts)))
    assert found == listed


def test_package_data_globs_cover_every_non_python_file() -> None:
    # setuptools expands each package's globs with glob(recursive=True) in its folder.
    covered: set[Path] = set()
    for package, patterns in SETUPTOOLS["package-data"].items():
        base = package_dir(package)
        for pattern in patterns:
            covered |= {(base / hit).resolve() for hit in
                        glob.glob(pattern, root_dir=base, recursive=True)
                        if (base / hit).is_file()}
    for package in SETUPTOOLS["packages"]:
        for path in package_dir(package).rglob("*"):
            if path.is_dir() or "__pycache__" in path.parts or path.suffix in (".py", ".pyc"):
                continue
            assert path.resolve() in covered, f"{path.relative_to(REPO)} is not package data"
