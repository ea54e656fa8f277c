"""The MJCF models, shipped as the package ``mjsim.models``.

This folder stays at the top of the repository (one folder per model, in the
Menagerie style); ``pyproject.toml`` maps it to ``mjsim.models`` and ships
every ``*.xml`` and ``README.md`` in it as package data, so an editable
install and a wheel find the same files through :mod:`importlib.resources`.
Nothing else should build paths to these files.

A wheel is always unpacked on disk, so ``importlib.resources.as_file`` hands
out the file in place and relative references (``<include file=...>``)
resolve next to it:

    with resources.as_file(model_file(QUADROTOR)) as path:
        model = mujoco.MjModel.from_xml_path(str(path))
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable

QUADROTOR = "quadrotor/quadrotor.xml"
"""One vehicle with its free joint, rotor motors and payload hardpoint."""

QUADROTOR_SCENE = "quadrotor/scene.xml"
"""``quadrotor.xml`` with floor, light and sky."""

MODEL_SUFFIX = ".xml"


def model_file(name: str) -> Traversable:
    """A shipped model file by its name relative to this folder, e.g. ``QUADROTOR``.

    Raises:
        FileNotFoundError: No such file; the message lists the shipped models.
    """
    entry = resources.files(__name__).joinpath(*name.split("/"))
    if not entry.is_file():
        raise FileNotFoundError(f"model file {name!r} is not in the mjsim.models package; "
                                f"shipped models: {', '.join(model_files())}")
    return entry


def model_files() -> list[str]:
    """Names (relative to this folder, ``/``-separated, sorted) of every shipped MJCF file.

    These are the files whose bytes define the plant; a code fingerprint hashes
    ``model_file(name).read_bytes()`` for each.
    """
    names: list[str] = []

    def walk(folder: Traversable, prefix: str) -> None:
        for entry in folder.iterdir():
            if entry.is_dir():
                walk(entry, f"{prefix}{entry.name}/")
            elif entry.name.endswith(MODEL_SUFFIX):
                names.append(prefix + entry.name)

    walk(resources.files(__name__), "")
    return sorted(names)
