"""One control period on the MuJoCo plant: the physics steps under a held command.

The QP runs once per period (:func:`mjsim.physics.run_physics`); between two
solves the flight law maps the held velocity command to rotor thrusts at
every physics step. :class:`ControlPeriod` owns that inner loop and what is
counted in it: rotor saturation, contact onsets between the moving geoms
(vehicles, booms) and the obstacles, the hardpoints' xy at every step (for
the clearance between samples), the applied rotor commands (optional), and
the ``[disturbance]`` hooks (:mod:`mjsim.disturbance`): the measured state
is refreshed and the drag written into ``xfrc_applied`` before each step.

A period starts inside a physics step: the caller has run ``mj_step1``
(positions, velocities, collisions of the current state), solved the QP on
that state and set the flight law's reference; the first substep finishes
it with ``mj_step2``, the others are whole ``mj_step`` calls, and
:meth:`ControlPeriod.run` ends with the next period's ``mj_step1``. MuJoCo
documents that split for the Euler and implicit integrators; the trajectory
is bit for bit that of ``mj_step`` (tests/test_physics.py).

With the compiled flight law and no per-step Python hook (no ``[disturbance]``
air or sensing), the steps after the first are one ``mj_step(m, d, nstep)``
call with the law as MuJoCo's control callback, and the first one's law is
the same compiled step called once from Python before ``mj_step2``
(:class:`mjsim.step_callback.PeriodCallback`; the run must hold the callback
installed, :func:`mjsim.step_callback.installed`). It does the same work per
step in compiled code, ctrl log included, with the same results bit for bit
(tests/test_control_period.py). With the ``"fused"`` loop
(:mod:`mjsim.fused_sample`) the runner starts most periods from compiled code
instead, on the same callback context, and this class takes the periods of
the samples that go through Python.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from controllers.flight_compiled import FlightLawArguments
from mjsim.disturbance import Air, Sensors
from mjsim.step_callback import PeriodCallback, callback_unsupported

PERIOD_LOOPS = ("auto", "python", "callback", "fused")
"""How a period's steps run: "python" (a loop of mj_step calls), "callback"
(one mj_step call, the compiled law as the control callback), "fused" (the
callback, and each control sample that needs no Python taken with its
period's first step in one compiled call, :mod:`mjsim.fused_sample`) or
"auto" ("fused" where the callback can run, else "python")."""


def resolve_period_loop(name: str, flight_kernel: str, disturbed: bool) -> str:
    """``"python"``, ``"callback"`` or ``"fused"`` for a name of
    :data:`PERIOD_LOOPS`, given the resolved flight kernel
    (``"numpy"``/``"compiled"``) and whether ``[disturbance]`` air or sensing
    hooks run at every step.

    Raises:
        ValueError: for an unknown name, or ``"callback"`` or ``"fused"``
            where the callback cannot run.
    """
    if name not in PERIOD_LOOPS:
        raise ValueError(f"period_loop: must be one of {PERIOD_LOOPS}, got {name!r}")
    if name == "python":
        return "python"
    possible = flight_kernel == "compiled" and not disturbed
    if name != "auto" and not possible:
        raise ValueError(f"period_loop: {name!r} needs the compiled flight law and no "
                         "[disturbance] air or sensing (their hooks run in Python at every "
                         f"step); got flight kernel {flight_kernel!r}"
                         + (", disturbances on" if disturbed else ""))
    reason = callback_unsupported() if possible else None
    if name != "auto" and reason is not None:
        raise ValueError(f"period_loop: {name!r} cannot run here: {reason}")
    if not possible or reason is not None:
        return "python"
    return "fused" if name == "auto" else name


class ControlPeriod:
    """The physics steps of one control period.

    Args:
        model, data: the plant.
        substeps: physics steps per control period.
        flight_step: the bound flight law (writes ``data.ctrl``, returns the
            clip count); see ``FastFlightKernel.bind``.
        hardpoint_sites: index of the hardpoint rows of ``site_xpos`` (a
            slice makes the per-step read a view).
        obstacle_geoms, moving_geoms: geom ids whose contacts are counted.
        air: drag of wind and gusts, or None.
        sensors: the measured state, or None (the flight law reads MuJoCo's).
        ctrl_log: (periods x substeps, nu) array that receives ``data.ctrl``
            at every step, or None.
        compiled_law: the arguments of the compiled law behind ``flight_step``
            (``CompiledFlightKernel.law_arguments``), or None. Given, and with
            neither air nor sensors, the period runs as one mj_step call with
            the law as the control callback (module docstring).

    Attributes:
        saturated: rotor commands clipped so far (count over rotors and steps).
        contact_events: contact onsets so far.
        steps: physics steps taken.
        mean_force: drag per vehicle averaged over the last period, (N, 3) [N].
        mean_air: air velocity averaged over the last period, (2,) [m/s].
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, substeps: int,
                 flight_step: Callable[[], int], hardpoint_sites: slice | np.ndarray,
                 obstacle_geoms: set[int], moving_geoms: set[int], air: Air | None = None,
                 sensors: Sensors | None = None, ctrl_log: np.ndarray | None = None,
                 compiled_law: FlightLawArguments | None = None) -> None:
        self.model, self.data = model, data
        self.substeps = substeps
        self.flight_step = flight_step
        self.hardpoint_sites = hardpoint_sites
        self.obstacle_geoms, self.moving_geoms = obstacle_geoms, moving_geoms
        self.air, self.sensors, self.ctrl_log = air, sensors, ctrl_log
        self.touching: set[tuple[int, int]] = set()
        self._saturated = 0
        self._contact_events = 0
        self._steps = 0
        self.mean_force = np.zeros((0, 3)) if air is None else np.zeros_like(air.force)
        self.mean_air = np.zeros(2)
        self.callback: PeriodCallback | None = None
        """The period as one mj_step call, when it runs so (class docstring)."""
        if compiled_law is not None and air is None and sensors is None:
            self.callback = PeriodCallback(model, data, substeps, compiled_law, hardpoint_sites,
                                           obstacle_geoms, moving_geoms, ctrl_log)

    # The counters: the Python loop's own, or read from the callback's
    # context when asked (not once per period).
    @property
    def saturated(self) -> int:
        return self.callback.saturated if self.callback is not None else self._saturated

    @property
    def contact_events(self) -> int:
        return self.callback.contact_events if self.callback is not None else self._contact_events

    @property
    def steps(self) -> int:
        return self.callback.steps if self.callback is not None else self._steps

    def run(self, period_xy: np.ndarray) -> None:
        """Take the period's steps, writing the hardpoints' xy of the state
        each step starts from into ``period_xy`` (substeps, 4, 2) [m]."""
        callback = self.callback
        if callback is not None:
            callback.run()
            period_xy[:] = callback.period_xy
            mujoco.mj_step1(self.model, self.data)  # the next period's first half
            return
        model, data, flight_step = self.model, self.data, self.flight_step
        site_xpos, sites = data.site_xpos, self.hardpoint_sites
        air, sensors, ctrl_log = self.air, self.sensors, self.ctrl_log
        if air is not None:
            self.mean_force[:] = 0.0
            self.mean_air[:] = 0.0
        finish_step = mujoco.mj_step2
        for j in range(self.substeps):
            if j and sensors is not None:  # the period's first step was measured for the QP
                sensors.update()
            self._saturated += flight_step()  # writes the rotor thrusts into data.ctrl
            if ctrl_log is not None:
                ctrl_log[self._steps] = data.ctrl
            self._steps += 1
            if air is not None:
                air.apply()
                self.mean_force += air.force
                self.mean_air += air.air
            finish_step(model, data)  # the first substep finishes the period's mj_step1
            period_xy[j] = site_xpos[sites, :2]
            finish_step = mujoco.mj_step
            if data.ncon:  # contacts of the state the step started from, as with mj_step
                self._contact_events += self._new_contacts()
            elif self.touching:
                self.touching.clear()
        if air is not None:
            self.mean_force /= self.substeps
            self.mean_air /= self.substeps
        mujoco.mj_step1(self.model, self.data)  # the next period's first half

    def _new_contacts(self) -> int:
        """Update the set of touching (moving, obstacle) geom pairs; return how many are new."""
        obstacles, moving, touching = self.obstacle_geoms, self.moving_geoms, self.touching
        now = set()
        for contact in self.data.contact[: self.data.ncon]:
            a, b = int(contact.geom[0]), int(contact.geom[1])
            if a in obstacles and b in moving:
                now.add((b, a))
            elif b in obstacles and a in moving:
                now.add((a, b))
        new = len(now - touching)
        touching.clear()
        touching.update(now)
        return new
