"""The physics run's per-sample buffers, and the :class:`~mjsim.runlog.RunLog` made of them.

:func:`mjsim.physics.run_physics` writes one row per control sample (T rows
at the control rate) while it flies, and :meth:`PhysicsSamples.run_log`
turns the first n rows (fewer when the run stopped unstable) into the log:
the barriers measured on the MuJoCo state (vectorized over the samples),
the clearance at every physics step, the counters of the control periods and
the escape layer's record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.geometry import lambda_points_batch, shape_barrier
from mjsim.metrics import obstacle_clearances
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario


@dataclass
class PhysicsSamples:
    """Buffers, one row per control sample (T samples, P = T - 1 periods).

    Attributes:
        t: sample times (T,) [s].
        hardpoints: true hardpoint positions (T, 4, 3) [m].
        velocity: their true velocities (T, 4, 3) [m/s].
        u: QP output (T, 4, 2) [m/s]; v_cmd: velocity command (T, 4, 2) [m/s].
        reference: the reference formation (T, 4, 2) [m] (reference realization).
        slack: (zeta_1, zeta_2) (T, 2); goal: CLF target (T, 2) [m].
        fallback, relaxed: (T,) bool; zoh_scale: certificate's alpha (T,).
        step_xy: hardpoints' xy at every physics step of each period
            (P, substeps, 4, 2) [m]: after each mj_step, site_xpos holds the
            state that step started from.
        qpos: full state per sample (T, nq), or (0, nq) when not recorded.
        ctrl: applied rotor commands per physics step (P substeps, nu), or None.
        measured, measured_velocity: what the controllers saw (T, 4, 3), or
            None without sensing; navigation: true and seen vehicle position
            and velocity (T, 4, 4, 3), or None.
        air: air velocity (T, 2) [m/s] and drag: force per vehicle (T, 4, 3)
            [N], per period averages, or None without air.
    """

    t: np.ndarray
    hardpoints: np.ndarray
    velocity: np.ndarray
    u: np.ndarray
    v_cmd: np.ndarray
    reference: np.ndarray
    slack: np.ndarray
    goal: np.ndarray
    fallback: np.ndarray
    zoh_scale: np.ndarray
    relaxed: np.ndarray
    step_xy: np.ndarray
    qpos: np.ndarray
    ctrl: np.ndarray | None
    measured: np.ndarray | None
    measured_velocity: np.ndarray | None
    navigation: np.ndarray | None
    air: np.ndarray | None
    drag: np.ndarray | None

    @classmethod
    def allocate(cls, samples: int, substeps: int, nq: int, nu: int, *, record_state: bool,
                 record_ctrl: bool, sensing: bool, air: bool) -> PhysicsSamples:
        """Zeroed buffers for ``samples`` samples (``zoh_scale`` ones)."""
        periods = max(samples - 1, 0)

        def optional(shape: tuple[int, ...], wanted: bool) -> np.ndarray | None:
            return np.zeros(shape) if wanted else None

        return cls(
            t=np.zeros(samples), hardpoints=np.zeros((samples, 4, 3)),
            velocity=np.zeros((samples, 4, 3)), u=np.zeros((samples, 4, 2)),
            v_cmd=np.zeros((samples, 4, 2)), reference=np.zeros((samples, 4, 2)),
            slack=np.zeros((samples, 2)), goal=np.zeros((samples, 2)),
            fallback=np.zeros(samples, dtype=bool), zoh_scale=np.ones(samples),
            relaxed=np.zeros(samples, dtype=bool), step_xy=np.zeros((periods, substeps, 4, 2)),
            qpos=np.zeros((samples if record_state else 0, nq)),
            ctrl=optional((periods * substeps, nu), record_ctrl),
            measured=optional((samples, 4, 3), sensing),
            measured_velocity=optional((samples, 4, 3), sensing),
            navigation=optional((samples, 4, 4, 3), sensing),
            air=optional((samples, 2), air), drag=optional((samples, 4, 3), air))

    def record(self, records: list[tuple]) -> None:
        """Write the per-sample entries the loop collected, one (sample index,
        QpResult, v_cmd (4, 2) [m/s], CLF target (x, y) [m]) per sample that
        the loop took in Python, into u, v_cmd, slack, zoh_scale, relaxed and
        goal (the loop appends a tuple instead of writing six rows: each
        numpy write there runs on caches MuJoCo's step has just evicted; the
        samples of :mod:`mjsim.fused_sample` are logged by the compiled call)."""
        u, v_cmd, slack = self.u, self.v_cmd, self.slack
        zoh_scale, relaxed, goal = self.zoh_scale, self.relaxed, self.goal
        for k, result, command, target in records:
            goal[k] = target
            u[k], v_cmd[k], slack[k] = result.u, command, result.slack
            zoh_scale[k], relaxed[k] = result.zoh_scale, result.relaxed

    def run_log(self, n: int, scenario: Scenario, *, use_reference: bool, extra: dict,
                events: list[str], ctrl_steps: int, wall_time_s: float) -> RunLog:
        """The log of samples 0 .. n-1.

        Args:
            extra: the run's scalar and escape entries, completed here with
                the per-sample arrays.
            ctrl_steps: physics steps whose ctrl was logged.
        """
        p = self.hardpoints[:n, :, :2].copy()
        reference = self.reference[:n]
        if not use_reference:  # the QP saw the hardpoints, as measured
            reference[:] = p if self.measured is None else self.measured[:n, :, :2]
        g = scenario.guidance
        lam = lambda_points_batch(p, scenario.obstacle_centers)  # on the measured state
        d13 = np.linalg.norm(p[:, 0] - p[:, 2], axis=1)
        extra = {
            "hardpoints": self.hardpoints[:n],
            "step_clearance": step_clearance(self.step_xy[: n - 1], self.hardpoints[n - 1, :, :2],
                                             scenario),
            "velocity": self.velocity[:n],
            "v_cmd": self.v_cmd[:n],
            "reference": reference,
            **extra,
            "zoh_scale": self.zoh_scale[:n],
            "qp_relaxed": self.relaxed[:n],
            "clf_target": self.goal[:n],
        }
        if self.qpos.shape[0]:
            extra["qpos"] = self.qpos[:n]
        if self.measured is not None:
            extra["measured_hardpoints"] = self.measured[:n]
            extra["measured_velocity"] = self.measured_velocity[:n]
            for i, name in enumerate(("vehicle_position", "vehicle_velocity",
                                      "measured_vehicle_position", "measured_vehicle_velocity")):
                extra[name] = self.navigation[:n, i]
        if self.air is not None:  # per period, averaged over its physics steps; the last row is 0
            extra["air_velocity"] = self.air[:n]
            extra["drag_force"] = self.drag[:n]
        if self.ctrl is not None:
            extra["ctrl"] = self.ctrl[:ctrl_steps]
        return RunLog(
            mode="physics", t=self.t[:n], p=p, u=self.u[:n],
            h_obstacle=lam.distances - scenario.obstacle_radii,
            h_shape=shape_barrier(d13, g.delta_min, g.delta_max), lambda_point=lam.points,
            slack=self.slack[:n], qp_fallback=self.fallback[:n], extra=extra, events=events,
            wall_time_s=wall_time_s)


def step_clearance(step_xy: np.ndarray, final_xy: np.ndarray, scenario: Scenario) -> np.ndarray:
    """Payload clearance (signed distance between the hardpoint polygon and
    the obstacle) per obstacle, discs then polygons
    (:func:`mjsim.metrics.obstacle_clearances`), minimum over each period's
    physics steps, (periods + 1, M) [m]; the last row is the final state."""
    periods, substeps = step_xy.shape[:2]
    every = obstacle_clearances(step_xy.reshape(-1, 4, 2), scenario)  # (periods substeps, M)
    per_period = every.reshape(periods, substeps, -1).min(axis=1)
    final = obstacle_clearances(final_xy[None], scenario)
    return np.concatenate([per_period, final], axis=0)
