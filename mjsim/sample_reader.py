"""What the physics runner reads from mjData once per control sample, in one call.

At each control sample :func:`mjsim.physics.run_physics` needs:

1. the position (4, 3) [m] and world linear velocity (4, 3) [m/s] of each
   hardpoint site;
2. whether the state is sound: none of the watched MuJoCo warnings raised
   (``data.warning[w].number``) and every qpos finite.

MuJoCo's ``mj_objectVelocity(m, d, mjOBJ_SITE, id, res, 0)`` gives the
velocity as the site body's spatial velocity ``cvel`` = (omega, v_c) (about
the centre of mass c of the subtree of the body's root) moved to the site:

    v = v_c - (x_site - c) x omega

(``mju_transformSpatial`` without rotation). :class:`SampleReader` does the
same arithmetic for all hardpoints, in the same operation order (the cross
product as ``mju_cross`` writes it), so the result is MuJoCo's bit for bit
(tests/test_sample_reader.py checks it against ``mj_objectVelocity`` on
random states). With numba it is one compiled call for 1 and 2, against
four bindings calls, four row copies and two numpy reductions (a call that
follows MuJoCo's physics steps finds the interpreter's caches cold, so the
count of calls matters more than their isolated cost). Without numba it
calls ``mj_objectVelocity`` itself.

The values are those of the state after ``mj_step1`` or ``mj_forward``
(positions, ``cvel`` and ``subtree_com`` of one state).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

WATCHED_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                    mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_INERTIA,
                    mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_CONTACTFULL)
"""MuJoCo warnings that make a run unstable: it stops at the first one."""


def _read(site_xpos: np.ndarray, cvel: np.ndarray, subtree_com: np.ndarray,
          index: np.ndarray, warning_counts: np.ndarray, watched: np.ndarray,
          qpos: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> bool:
    """Write position (P, 3) [m] and world velocity (P, 3) [m/s] of the sites
    ``index[0]`` (P,), on the bodies ``index[1]`` whose roots are
    ``index[2]``; return whether no warning of ``watched`` has a count and
    qpos is finite."""
    for k in range(index.shape[1]):
        s, b, r = index[0, k], index[1, k], index[2, k]
        x0, x1, x2 = site_xpos[s, 0], site_xpos[s, 1], site_xpos[s, 2]
        d0, d1, d2 = x0 - subtree_com[r, 0], x1 - subtree_com[r, 1], x2 - subtree_com[r, 2]
        w0, w1, w2 = cvel[b, 0], cvel[b, 1], cvel[b, 2]
        position[k, 0], position[k, 1], position[k, 2] = x0, x1, x2
        velocity[k, 0] = cvel[b, 3] - (d1 * w2 - d2 * w1)
        velocity[k, 1] = cvel[b, 4] - (d2 * w0 - d0 * w2)
        velocity[k, 2] = cvel[b, 5] - (d0 * w1 - d1 * w0)
    for w in watched:
        if warning_counts[w] > 0:
            return False
    for q in qpos:
        if not math.isfinite(q):
            return False
    return True


_read_compiled = jit(_read) if COMPILED_AVAILABLE else None


def site_velocities(model: mujoco.MjModel, data: mujoco.MjData, sites: list[int],
                    out: np.ndarray, buffer: np.ndarray) -> np.ndarray:
    """World linear velocity of each site of ``sites`` into ``out`` (P, 3)
    [m/s] by MuJoCo's own ``mj_objectVelocity`` (``buffer``: (6,) scratch);
    returns ``out``. The reference the compiled read is held to."""
    for k, site in enumerate(sites):
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, site, buffer, 0)
        out[k] = buffer[3:]
    return out


class SampleReader:
    """The hardpoints' state and the plant's soundness, for one mjData.

    Args:
        model, data: the plant.
        sites: hardpoint site ids (P,).
        compiled: use the numba kernel when it is available (False: MuJoCo's
            ``mj_objectVelocity``, one call per site, and numpy).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, sites: np.ndarray,
                 compiled: bool = True) -> None:
        self.model, self.data = model, data
        self.sites = np.asarray(sites, dtype=np.int64).copy()
        self.bodies = model.site_bodyid[self.sites].astype(np.int64)
        self.roots = model.body_rootid[self.bodies].astype(np.int64)
        self._index = np.stack([self.sites, self.bodies, self.roots])  # (3, P) for the kernel
        self.compiled = compiled and _read_compiled is not None
        """The numba kernel reads (False: ``mj_objectVelocity`` per site)."""
        self._site_list = [int(site) for site in self.sites]
        self._buffer = np.zeros(6)
        self._warning_counts = data.warning.number  # a live view of MuJoCo's counters
        self._watched = np.array([int(w) for w in WATCHED_WARNINGS], dtype=np.int64)
        # Views of mjData's arrays, made once: MuJoCo allocates them with the
        # data and never moves them, and each attribute read makes a new view.
        self._arrays = (data.site_xpos, data.cvel, data.subtree_com, self._index,
                        self._warning_counts, self._watched, data.qpos)

    @property
    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """The compiled read's arrays on mjData, as it takes them: site_xpos,
        cvel, subtree_com, the (3, P) index, the warning counts, the watched
        warnings and qpos (:mod:`mjsim.fused_sample` reads them by address)."""
        return self._arrays

    def read(self, position: np.ndarray, velocity: np.ndarray) -> bool:
        """Write the sites' positions (P, 3) [m] and world linear velocities
        (P, 3) [m/s], C-contiguous float64 rows, as mj_objectVelocity gives
        them; return True when the state is sound (no watched warning, qpos
        finite)."""
        if self.compiled:
            return _read_compiled(*self._arrays, position, velocity)
        data = self.data
        site_velocities(self.model, data, self._site_list, velocity, self._buffer)
        position[:] = data.site_xpos[self.sites]
        return not self.warnings() and bool(np.isfinite(data.qpos).all())

    def warnings(self) -> list[str]:
        """Names of the watched MuJoCo warnings raised so far, with their counts."""
        counts = self._warning_counts
        if not counts[self._watched].any():
            return []
        return [f"MuJoCo warning {w.name} ({counts[int(w)]}x)" for w in WATCHED_WARNINGS
                if counts[int(w)] > 0]
