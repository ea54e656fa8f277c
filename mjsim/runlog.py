"""The record of one run, shared by the kinematic and physics runners.

Metrics, figures and video are all computed from a :class:`RunLog`; each
writer has one implementation for both modes.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CORE_ARRAYS = ("t", "p", "u", "h_obstacle", "h_shape", "lambda_point", "slack", "qp_fallback")


@dataclass
class RunLog:
    """Time series sampled at the control rate (T samples, M obstacles).

    Attributes:
        mode: "kinematic" or "physics".
        t: Sample times, (T,) [s].
        p: Positions the QP saw, (T, 4, 2) [m] (physics: hardpoint xy).
        u: QP output, held until the next sample, (T, 4, 2) [m/s].
        h_obstacle: Paper barrier h_lambda*_m with the true radii, (T, M) [m].
        h_shape: h_s of eq. (6), (T,) [m^2].
        lambda_point: lambda*_m points, (T, M, 2) [m].
        slack: (zeta_1, zeta_2), (T, 2).
        qp_fallback: True where the QP fell back to u = 0, (T,).
        extra: Mode-specific arrays (physics: full state, velocities, ...).
        events: Human-readable run events (QP fallbacks, warnings), in order.
        wall_time_s: Wall-clock time of the run [s].
    """

    mode: str
    t: np.ndarray
    p: np.ndarray
    u: np.ndarray
    h_obstacle: np.ndarray
    h_shape: np.ndarray
    lambda_point: np.ndarray
    slack: np.ndarray
    qp_fallback: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def qp_failures(self) -> int:
        return int(np.count_nonzero(self.qp_fallback))

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array, core and extra, by its npz name."""
        out = {name: getattr(self, name) for name in CORE_ARRAYS}
        out.update(self.extra)
        return out

    def save(self, path: Path) -> None:
        """Write ``log.npz`` atomically. Run metadata goes in as ``meta_json``."""
        buffer = io.BytesIO()
        meta = json.dumps({"mode": self.mode, "events": self.events})
        np.savez_compressed(buffer, meta_json=np.array(meta), **self.arrays())
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path) -> RunLog:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        meta = json.loads(str(arrays.pop("meta_json")))
        core = {name: arrays.pop(name) for name in CORE_ARRAYS}
        return cls(mode=meta["mode"], events=meta["events"], extra=arrays, **core)


def ensure_writable_dir(path: Path) -> Path:
    """Create ``path`` if needed and prove it is writable (a probe file);
    raises OSError otherwise."""
    path.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
        pass
    return path


def _file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, _FILE_MODE)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, payload: Any) -> None:
    atomic_write_bytes(path, (json.dumps(payload, indent=2) + "\n").encode())
