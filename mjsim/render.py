"""Video of a physics run, replayed from its saved state (no second simulation).

A run directory (see :func:`mjsim.jobs.fly_job`) holds ``scenario.toml`` and
``log.npz`` with the full MuJoCo ``qpos`` at the control rate. The scene is
rebuilt with :func:`mjsim.assembly.compile_scene`, each video frame sets
``qpos`` from the log, calls ``mj_forward`` and renders with
:class:`mujoco.Renderer` (headless EGL through Mesa here; see
``mjsim/__init__.py``). Frames go to ffmpeg through mediapy as they are made,
so memory use does not grow with the length of the run.

Frame i shows simulated time t_i = start + i * speed / fps and the logged
sample nearest to it. Positions are not interpolated: every frame is a state
the simulation actually reached, and the numbers in its label (clearance,
edge drift, strain) belong to exactly that state. At the 100 Hz log the
nearest sample is at most 5 ms away, < 5 mm of travel at the 1 m/s speed bound.

Overlays are geoms added to MuJoCo's scene after ``update_scene``, so they are
lit, depth-tested and projected by the same camera as the plant:

* the target and standoff circle: the model's own marker geoms (geom group 2,
  visible by default); drawn here only if a model lacks them;
* each obstacle's lambda*-point (log ``lambda_point``) as a sphere at the
  hardpoints' altitude, with a line to the nearest point of the obstacle's
  surface: its length is the barrier h_m = |p_lambda*_m - p_o_m| - R_m (log
  ``h_obstacle``); for box and polygon obstacles, which the log does not
  carry, the closest pair of the logged payload polygon and the obstacle
  (:func:`mjsim.closest.polygon_closest_points`), discs first;
* a fading trail of each vehicle's hardpoint over the last ``trail_seconds``;
* the 2-4 diagonal tendon, coloured by its strain (L - L_rest) / L_rest:
  blue compressed, white at rest, red stretched, full colour at the end stops;
* a two-line text label (t, minimum obstacle clearance over all obstacles,
  3-D edge drift from ``extra["hardpoints"]``, diagonal strain).
  ``mujoco.Renderer`` has no 2-D overlay call, so each line is an
  ``mjGEOM_LABEL`` geom placed just in front of the camera, over a translucent
  dark panel (a thin box in the camera frame). MuJoCo draws labels after all
  geoms with the depth test off. The label sits in a band at the top of the
  first view that is added to the camera frustum (a lens shift), so it never
  covers the scene the camera frames.

In the chase view the obstacles are drawn translucent: from behind the start
they stand between the camera and the formation for most of the squeeze.

Render settings: no multisampling (on this machine's Mesa llvmpipe, 4x MSAA
costs 4-5x the frame time and label text is not drawn at all with it), no
floor reflection (about 2x); shadows only in the chase view, where they are the
depth cue (the plan view's floor renders darker without them).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import math
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import mujoco
import numpy as np

from controllers.geometry import EDGES
from mjsim.assembly import DIAGONAL, TOP_CAMERA_ASPECT, SceneIds, compile_scene
from mjsim.closest import polygon_closest_points
from mjsim.figures import UAV_COLORS
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, load_scenario

CAMERAS = ("top", "chase", "both")
"""Valid ``RenderOptions.camera`` values; "both" puts top (left) and chase
(right) side by side, each half the frame width."""

VIDEO_NAME = "video.mp4"
MODEL_NAME = "model.mjb"
"""Compiled model of the run, if the run directory has one; used instead of a rebuild."""
PREVIEW_RESOLUTION = (640, 360)

CODEC = "h264"
CRF = 20
"""x264 constant rate factor (lower is better; 18 is near visually lossless).
The scene is flat-shaded and mostly static: the first 20 s of the paper
flight (the busiest part) at 1280x720, 30 fps take 0.55 MB at CRF 23 and
0.34 MB at CRF 28, so CRF 20 keeps the full 100 s run at a few MB, far
below the 20 MB budget, with the thin booms and trails free of blocking."""
FFMPEG_ARGS = ("-preset", "medium", "-movflags", "+faststart")

TRAIL_RATE = 10.0
"""Trail vertices per second of simulated time [Hz]."""
TRAIL_ALPHA = 0.9
"""Opacity of the newest trail segment; it fades linearly to 0 at the oldest."""
TRAIL_WIDTH_PER_720 = 3.0
"""Trail line width [px] for a 720 px tall view; scaled with the view height."""
UAV_RGB = tuple(tuple(int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)) for c in UAV_COLORS)
"""Trail colours of UAVs 1..4, as in the paper figures (``mjsim.figures.UAV_COLORS``)."""

LAMBDA_RGBA = (1.0, 0.55, 0.0, 1.0)
LAMBDA_RADIUS = 0.05
"""Radius of the lambda*-point spheres [m]."""
GOAL_RGBA = (0.85, 0.2, 0.9, 0.9)
"""The escape layer's moving CLF target, and its line to the centroid."""

TENDON_RENDER_RADIUS = 0.02
"""Drawn radius of the diagonal tendon [m] (the model's 6 mm is ~1 px in plan view)."""
STRAIN_RGB = {"compressed": (0.15, 0.35, 1.0), "rest": (0.95, 0.95, 0.95),
              "stretched": (1.0, 0.12, 0.08)}

CHASE_OBSTACLE_ALPHA = 0.55
"""Obstacle opacity in the chase view: the cylinders stand between the
camera and the formation for most of the squeeze."""
CHASE_SHADOW_SIZE = 1024
"""Shadow map size of the chase view [px]; MuJoCo's default 4096 about
doubles the frame time on llvmpipe."""

MARKER_RGBA = (0.1, 0.8, 0.2, 0.8)
"""Target and standoff circle, when drawn here (models without marker geoms)."""
_MARKER_SEGMENTS = 48

LABEL_LINES = 2
LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)  # MuJoCo draws label text white regardless
PANEL_RGBA = (0.0, 0.0, 0.0, 0.55)
_LABEL_DEPTH = 0.3  # [m] in front of the camera; beyond znear, before the scene
_CHAR_HEIGHT_PER_SCALE = 0.19  # [px per font-scale unit]: mjrContext.charHeight / scale
_MAX_RESOLUTION = 4096


# ---------------------------------------------------------------- options


@dataclass(frozen=True)
class RenderOptions:
    """How a run is turned into video.

    Attributes:
        camera: "top" (orthographic plan), "chase" (follows the formation) or
            "both" (top left, chase right, each half the frame width).
        fps: Frames per second of the video [1/s].
        resolution: Frame size (width, height) [px]; both even (yuv420p).
        speed: Simulated seconds per second of video (1 = real time).
        trail_seconds: Length of each vehicle's fading trail [s] (0: none).
    """

    camera: str = "top"
    fps: float = 30.0
    resolution: tuple[int, int] = (1280, 720)
    speed: float = 1.0
    trail_seconds: float = 10.0

    def __post_init__(self) -> None:
        if self.camera not in CAMERAS:
            raise ValueError(f"camera: must be one of {', '.join(CAMERAS)} (got {self.camera!r})")
        for name in ("fps", "speed"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value < math.inf):
                raise ValueError(f"{name}: must be a positive finite number (got {value!r})")
        if not (isinstance(self.trail_seconds, (int, float)) and 0 <= self.trail_seconds < math.inf):
            raise ValueError(f"trail_seconds: must be finite and >= 0 (got {self.trail_seconds!r})")
        problem = _resolution_problem(self.resolution)
        if problem:
            raise ValueError(f"resolution: {problem} (got {self.resolution!r})")

    @property
    def view_sizes(self) -> tuple[tuple[int, int], ...]:
        """(width, height) [px] of each view, left to right."""
        w, h = self.resolution
        return ((w // 2, h), (w - w // 2, h)) if self.camera == "both" else ((w, h),)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Model camera name of each view, left to right."""
        return ("top", "chase") if self.camera == "both" else (self.camera,)


def _resolution_problem(resolution: object) -> str | None:
    if (not isinstance(resolution, tuple) or len(resolution) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in resolution)):
        return "expected (width, height) as two integers"
    w, h = resolution
    if not (16 <= w <= _MAX_RESOLUTION and 16 <= h <= _MAX_RESOLUTION):
        return f"width and height must be between 16 and {_MAX_RESOLUTION} px"
    if w % 2 or h % 2:
        return "width and height must be even (H.264 yuv420p)"
    return None


def _parse_resolution_text(text: str) -> tuple[tuple[int, int] | None, str]:
    parts = text.strip().lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        return None, "expected WIDTHxHEIGHT, e.g. 1280x720"
    value = (int(parts[0]), int(parts[1]))
    problem = _resolution_problem(value)
    return (None, problem) if problem else (value, "")


def parse_resolution(text: str) -> tuple[int, int]:
    """``"1280x720"`` -> (1280, 720).

    Raises:
        ValueError: One line naming ``--resolution`` and the value.
    """
    value, problem = _parse_resolution_text(text)
    if value is None:
        raise ValueError(f"--resolution: {problem} (got {text!r})")
    return value


def _resolution_arg(text: str) -> tuple[int, int]:
    value, problem = _parse_resolution_text(text)
    if value is None:  # argparse prefixes "argument --resolution: "
        raise argparse.ArgumentTypeError(f"{problem} (got {text!r})")
    return value


def _positive_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number (got {text!r})") from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"must be a positive finite number (got {text!r})")
    return value


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--camera``, ``--fps``, ``--resolution`` and ``--speed``."""
    d = RenderOptions()
    parser.add_argument("--camera", choices=CAMERAS, default=d.camera,
                        help=f"view: plan, chase or both side by side (default {d.camera})")
    parser.add_argument("--fps", type=_positive_arg, default=d.fps,
                        help=f"video frames per second (default {d.fps:g})")
    parser.add_argument("--resolution", type=_resolution_arg, default=d.resolution,
                        metavar="WxH", help="frame size in pixels, even numbers "
                        f"(default {d.resolution[0]}x{d.resolution[1]})")
    parser.add_argument("--speed", type=_positive_arg, default=d.speed,
                        help="simulated seconds per video second (default 1 = real time)")


def options_from_args(args: argparse.Namespace) -> RenderOptions:
    """The :class:`RenderOptions` for arguments added by :func:`add_cli_arguments`."""
    d = RenderOptions()
    return RenderOptions(camera=getattr(args, "camera", d.camera),
                         fps=float(getattr(args, "fps", d.fps)),
                         resolution=tuple(getattr(args, "resolution", d.resolution)),
                         speed=float(getattr(args, "speed", d.speed)))


# ---------------------------------------------------------------- what is drawn


@dataclass(frozen=True)
class Annotations:
    """Overlay content for one logged sample (M obstacles, 4 UAVs, n trail vertices).

    Attributes:
        lambda_points: lambda*-points at hardpoint altitude, (M, 3) [m].
        surface_points: Nearest obstacle-surface point to each, (M, 3) [m].
        trail: Hardpoint path, oldest first, (4, n, 3) [m].
        trail_age: Age of each trail vertex, (n,) [s].
        lines: Label text, one entry per line.
        goal: The CLF target of the escape layer (``log.extra["clf_target"]``)
            and the formation's centroid, both at hardpoint altitude, (2, 3)
            [m], while it differs from the scenario's target; else None.
    """

    lambda_points: np.ndarray
    surface_points: np.ndarray
    trail: np.ndarray
    trail_age: np.ndarray
    lines: tuple[str, ...]
    goal: np.ndarray | None = None


class RenderError(RuntimeError):
    """A run that cannot be rendered: missing state, a model that no longer
    fits the log, or no OpenGL context. The message is one line."""


@dataclass(frozen=True)
class Replay:
    """A saved physics run, loaded once, with its rebuilt model.

    Attributes:
        run_dir: The run directory.
        scenario: From ``scenario.toml``.
        log: From ``log.npz``; must hold ``extra["qpos"]``.
        model, ids: The run's ``model.mjb`` if present, else
            ``compile_scene(scenario, payload_mass)``.
        payload_mass: Simulated (effective) ring mass [kg].
        model_source: ``"model.mjb"`` or ``"rebuilt"``.
    """

    run_dir: Path
    scenario: Scenario
    log: RunLog
    model: mujoco.MjModel
    ids: SceneIds
    payload_mass: float
    model_source: str

    @classmethod
    def load(cls, run_dir: Path) -> Replay:
        """Read ``run_dir`` and load (``model.mjb``) or rebuild the plant.

        A rebuild uses the current vehicle model; if that puts the hardpoints
        elsewhere than the log at t = 0 (the vehicle changed since the run),
        a ``RuntimeWarning`` says so and the video shows the current vehicle.

        Raises:
            RenderError: No ``log.npz`` / ``scenario.toml``, no logged qpos,
                or a qpos size the rebuilt model does not have.
        """
        run_dir = Path(run_dir)
        for name in ("scenario.toml", "log.npz"):
            if not (run_dir / name).is_file():
                raise RenderError(f"{run_dir}: no {name}; expected a directory written by "
                                  "`mjsim fly`")
        scenario = load_scenario(run_dir / "scenario.toml")
        log = RunLog.load(run_dir / "log.npz")
        if "qpos" not in log.extra or log.extra["qpos"].shape[0] != log.t.shape[0]:
            raise RenderError(f"{run_dir}/log.npz: no qpos at the control rate "
                              f"(mode {log.mode!r}); only physics runs with record_state "
                              "can be rendered")
        mass = _payload_mass(run_dir, log, scenario)
        if (run_dir / MODEL_NAME).is_file():
            model = mujoco.MjModel.from_binary_path(str(run_dir / MODEL_NAME))
            ids, source = SceneIds.from_model(model), MODEL_NAME
        else:
            (model, ids), source = compile_scene(scenario, mass), "rebuilt"
        if log.extra["qpos"].shape[1] != model.nq:
            raise RenderError(f"{run_dir}/log.npz: qpos has {log.extra['qpos'].shape[1]} "
                              f"entries, the rebuilt model has nq = {model.nq}; the model "
                              "changed since the run")
        replay = cls(run_dir, scenario, log, model, ids, mass, source)
        replay._check_rebuild()
        frame_flight(model, log.extra["hardpoints"][:, :, :2])
        return replay

    def _check_rebuild(self, tol: float = 1e-9) -> None:
        if "hardpoints" not in self.log.extra:
            return
        data = mujoco.MjData(self.model)
        self.set_state(data, 0)
        error = float(np.abs(data.site_xpos[self.ids.hardpoint_sites]
                             - self.log.extra["hardpoints"][0]).max())
        if error > tol:
            warnings.warn(f"{self.run_dir}: the {self.model_source} model places the "
                          f"hardpoints {error:.3g} m from the logged ones at t = 0; the "
                          "vehicle model has changed since the run, the video shows the "
                          "current one", RuntimeWarning, stacklevel=3)

    def set_state(self, data: mujoco.MjData, k: int) -> None:
        """Set ``data`` to logged sample k: qpos, time, then ``mj_forward``."""
        data.qpos[:] = self.log.extra["qpos"][k]
        data.qvel[:] = 0.0
        data.time = float(self.log.t[k])
        mujoco.mj_forward(self.model, data)

    def frame_samples(self, options: RenderOptions, start: float = 0.0,
                      end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frame times t_i = start + i speed / fps in [start, end] and, for each,
        the index of the nearest logged sample: ((N,) [s], (N,) int)."""
        return frame_samples(self.log.t, options.fps, options.speed, start, end)

    def annotations(self, k: int, trail_seconds: float) -> Annotations:
        """Overlay content at logged sample k."""
        log, scenario = self.log, self.scenario
        hard = log.extra.get("hardpoints")
        if hard is None:  # xy only; draw at the formation altitude
            hard = np.concatenate([log.p, np.full(log.p.shape[:2] + (1,),
                                                  scenario.formation.altitude)], axis=2)
        z = float(hard[k, :, 2].mean())
        m_disc = log.lambda_point.shape[1]
        lam = np.concatenate([log.lambda_point[k], np.full((m_disc, 1), z)], axis=1)
        surface = lam.copy()
        h = log.h_obstacle[k]
        if m_disc:
            centers, radii = scenario.obstacle_centers, scenario.obstacle_radii
            away = lam[:, :2] - centers
            dist = np.linalg.norm(away, axis=1, keepdims=True)
            surface[:, :2] = centers + radii[:, None] * away / np.maximum(dist, 1e-12)
        if scenario.polygon_obstacles:  # not in the log: from the logged positions
            lam_poly, surface_poly, h_poly = polygon_closest_points(log.p[k], scenario)
            height = np.full((lam_poly.shape[0], 1), z)
            lam = np.concatenate([lam, np.c_[lam_poly, height]])
            surface = np.concatenate([surface, np.c_[surface_poly, height]])
            h = np.concatenate([h, h_poly])
        m = lam.shape[0]

        rate = 1.0 / max(float(np.median(np.diff(log.t))), 1e-9) if log.t.size > 1 else 1.0
        stride = max(1, round(rate / TRAIL_RATE))
        first = max(0, int(np.searchsorted(log.t, log.t[k] - trail_seconds - 1e-9)))
        grid = np.arange(-(-first // stride) * stride, k, stride)  # fixed grid: no flicker
        index = np.append(grid, k) if trail_seconds > 0 else np.array([k])
        trail = np.transpose(hard[index], (1, 0, 2))

        d = scenario.edge_length
        edges = np.linalg.norm(hard[k, EDGES[:, 0]] - hard[k, EDGES[:, 1]], axis=1)
        drift = float(np.abs(edges - d).max())
        if m:
            worst = int(h.argmin())
            clearance = f"{float(h[worst]):+.3f} m (O{worst + 1})"
        else:
            clearance = "none"
        rest = float(self.model.tendon_lengthspring[self.ids.diagonal_tendon, 0])
        diag = float(np.linalg.norm(hard[k, DIAGONAL[0]] - hard[k, DIAGONAL[1]]))
        lines = (f"t = {log.t[k]:6.2f} s     min obstacle clearance {clearance}",
                 (f"edge drift (3-D) {drift:.1e} m     diagonal 2-4 strain "
                  f"{100 * (diag - rest) / rest:+.1f} %"))
        goal = None
        clf_target = log.extra.get("clf_target")
        if clf_target is not None and k < len(clf_target) and np.linalg.norm(
                clf_target[k] - np.asarray(scenario.target.position)) > 1e-9:
            centroid = hard[k].mean(axis=0)
            goal = np.array([[*clf_target[k], z], centroid])
        return Annotations(lam, surface, trail, log.t[k] - log.t[index], lines, goal)


FLIGHT_PADDING_M = 1.0
"""Space kept around the flown hardpoints by :func:`frame_flight` [m]."""


def frame_flight(model: mujoco.MjModel, xy: np.ndarray) -> None:
    """Widen the ``top`` camera of ``model`` (in place) so that its plan also
    covers the flown hardpoints ``xy`` (..., 2) [m], padded by
    FLIGHT_PADDING_M: an escape route can leave the scenario's own extent.
    A window that already covers them is left as it is."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
    if cam < 0 or xy.size == 0:
        return
    centre, extent = model.cam_pos[cam, :2].copy(), float(model.cam_fovy[cam])
    half = np.array([extent * TOP_CAMERA_ASPECT / 2, extent / 2])
    points = xy.reshape(-1, 2)
    low = np.minimum(centre - half, points.min(axis=0) - FLIGHT_PADDING_M)
    high = np.maximum(centre + half, points.max(axis=0) + FLIGHT_PADDING_M)
    if np.all(low >= centre - half) and np.all(high <= centre + half):
        return
    model.cam_pos[cam, :2] = (low + high) / 2
    model.cam_fovy[cam] = max(high[1] - low[1], (high[0] - low[0]) / TOP_CAMERA_ASPECT)


def frame_samples(t_log: np.ndarray, fps: float, speed: float, start: float = 0.0,
                  end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame times and nearest-sample indices for a log sampled at ``t_log`` [s].

    Frames run at t_i = start + i speed / fps for every t_i <= end (default:
    the last sample); each takes the logged sample nearest in time.
    """
    end = float(t_log[-1]) if end is None else min(float(end), float(t_log[-1]))
    start = max(float(start), float(t_log[0]))
    if end < start:
        raise ValueError(f"empty time window: start {start:g} s > end {end:g} s")
    step = speed / fps
    count = math.floor((end - start) / step + 1e-9) + 1
    times = start + step * np.arange(count)
    right = np.clip(np.searchsorted(t_log, times), 1, len(t_log) - 1)
    left = right - 1
    nearest = np.where(times - t_log[left] <= t_log[right] - times, left, right)
    return times, (nearest if len(t_log) > 1 else np.zeros(count, dtype=int))


def _payload_mass(run_dir: Path, log: RunLog, scenario: Scenario) -> float:
    if "payload_mass_kg" in log.extra:
        return float(log.extra["payload_mass_kg"])
    for name, key in (("metrics.json", "payload_mass_kg"), ("run.json", "payload_mass")):
        path = run_dir / name
        if path.is_file():
            value = json.loads(path.read_text()).get(key)
            if value is not None:
                return float(value)
    return scenario.payload.mass


# ---------------------------------------------------------------- drawing


def strain_rgba(strain: float, full_scale: float) -> np.ndarray:
    """Tendon colour for ``strain`` = (L - L_rest) / L_rest: white at 0, blended
    linearly to blue (compressed) or red (stretched) at |strain| >= full_scale."""
    s = float(np.clip(strain / max(full_scale, 1e-12), -1.0, 1.0))
    end = np.array(STRAIN_RGB["stretched" if s > 0 else "compressed"])
    rgb = np.array(STRAIN_RGB["rest"]) * (1 - abs(s)) + end * abs(s)
    return np.append(rgb, 1.0).astype(np.float32)


def label_layout(width: int, height: int, lines: int = LABEL_LINES
                 ) -> tuple[mujoco.mjtFontScale, float, int]:
    """Font scale, line pitch [px] and label band height [px] for a view.

    The font follows the view size (150 % at 1280x720), between 100 % and 300 %.
    """
    scale = int(np.clip(50 * round(3 * min(width / 1280, height / 720)), 100, 300))
    line_px = 1.25 * _CHAR_HEIGHT_PER_SCALE * scale
    return mujoco.mjtFontScale(scale), line_px, math.ceil(lines * line_px + 0.6 * line_px)


class SceneRenderer:
    """Renders one or two camera views of a scene, with the overlays.

    View 0 carries the label. Its top ``label_band_px[0]`` rows are reserved
    for it: the camera frustum is extended upward by that many pixels (a lens
    shift, square pixels kept), so the camera's own view fills the rows below
    unchanged in content and the label never covers the scene. This holds
    with and without overlays, so the view geometry does not depend on them.

    Works on a private copy of ``model`` (render-only settings are changed:
    tendon width, multisampling, shadow map, top-camera extent for views
    narrower than ``TOP_CAMERA_ASPECT``).

    Args:
        model: The compiled scene. ids: Its resolved names.
        options: Camera layout and frame size.
        scenario: Needed only to draw the target and standoff circle for a
            model that lacks the marker geoms.
    """

    def __init__(self, model: mujoco.MjModel, ids: SceneIds, options: RenderOptions,
                 scenario: Scenario | None = None) -> None:
        self.model = copy.copy(model)
        self.ids = ids
        self.options = options
        self.scenario = scenario
        m = self.model
        m.vis.quality.offsamples = 0
        m.vis.quality.shadowsize = CHASE_SHADOW_SIZE
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, options.resolution[0])
        m.vis.global_.offheight = max(m.vis.global_.offheight, options.resolution[1])
        tendon = ids.diagonal_tendon
        m.tendon_width[tendon] = max(float(m.tendon_width[tendon]), TENDON_RENDER_RADIUS)
        self._rest = float(m.tendon_lengthspring[tendon, 0])
        low, high = m.tendon_range[tendon]
        self._strain_scale = (max(abs(low - self._rest), abs(high - self._rest)) / self._rest
                              if m.tendon_limited[tendon] else 0.25)
        self._obstacles = {int(g) for g in ids.obstacle_geoms}
        self._has_markers = all(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) >= 0
                                for n in ("target", "standoff0"))
        cams, bands, renderers = [], [], []
        for view, (name, (w, h)) in enumerate(zip(options.cameras, options.view_sizes)):
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cam < 0:
                raise RenderError(f"model has no camera {name!r}")
            font, _, band = label_layout(w, h)
            band = band if view == 0 else 0
            if m.cam_projection[cam] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
                # Sized for TOP_CAMERA_ASPECT; widen the extent for narrower views.
                m.cam_fovy[cam] *= max(1.0, TOP_CAMERA_ASPECT / (w / (h - band)))
            cams.append(int(cam))
            bands.append(band)
            try:
                renderers.append(mujoco.Renderer(m, h, w, font_scale=font))
            except Exception as err:  # EGL, OSMesa and GLFW fail in different ways
                for r in renderers:
                    r.close()
                raise RenderError(f"cannot create an OpenGL context (MUJOCO_GL="
                                  f"{os.environ.get('MUJOCO_GL')!r}): {err}") from err
        self.camera_ids: tuple[int, ...] = tuple(cams)
        self.label_band_px: tuple[int, ...] = tuple(bands)
        self._renderers = renderers
        self._frame = np.empty((options.resolution[1], options.resolution[0], 3), np.uint8)
        self._eye = np.eye(3).ravel()

    def close(self) -> None:
        for r in self._renderers:
            r.close()
        self._renderers = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def gl_camera(self, view: int = 0) -> mujoco.MjvGLCamera:
        """The camera view ``view`` was last rendered with (mono: the average of
        the scene's two eye cameras, as ``mjr_render`` uses it)."""
        scene = self._renderers[view].scene
        return mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])

    def render(self, data: mujoco.MjData, annotations: Annotations | None = None) -> np.ndarray:
        """One frame, (height, width, 3) uint8, of ``data`` (after ``mj_forward``).

        ``annotations=None`` draws the plant only (no overlays). The returned
        array is reused by the next call; copy it to keep it.
        """
        x = 0
        for view, (renderer, cam, band, (w, h)) in enumerate(zip(
                self._renderers, self.camera_ids, self.label_band_px, self.options.view_sizes)):
            renderer.update_scene(data, cam)
            scene = renderer.scene
            for eye in range(2):
                c = scene.camera[eye]
                c.frustum_top += (c.frustum_top - c.frustum_bottom) * band / (h - band)
            chase = self.model.cam_projection[cam] != mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = chase
            if chase:
                self._fade_obstacles(scene)
            if annotations is not None:
                self._color_tendon(scene, data)
                if not self._has_markers:
                    self._draw_markers(scene)
                self._draw_lambda(scene, annotations)
                if annotations.goal is not None:
                    goal, centroid = annotations.goal
                    self._add(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (2 * LAMBDA_RADIUS, 0, 0),
                              goal, GOAL_RGBA)
                    self._connector(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.3 * LAMBDA_RADIUS,
                                    centroid, goal, GOAL_RGBA)
                self._draw_trails(scene, annotations, h)
                if band:
                    self._draw_label(scene, _GlView(self.gl_camera(view), w, h), band,
                                     annotations.lines)
            renderer.render(out=self._frame[:, x:x + w])
            x += w
        return self._frame

    # -- overlays -----------------------------------------------------------

    def _add(self, scene: mujoco.MjvScene, kind: mujoco.mjtGeom, size: Sequence[float],
             pos: np.ndarray, rgba: Sequence[float],
             mat: np.ndarray | None = None) -> mujoco.MjvGeom | None:
        if scene.ngeom >= scene.maxgeom:
            return None
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float),
                            self._eye if mat is None else np.asarray(mat, float).ravel(),
                            np.asarray(rgba, np.float32))
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        geom.transparent = rgba[3] < 1.0
        scene.ngeom += 1
        return geom

    def _connector(self, scene: mujoco.MjvScene, kind: mujoco.mjtGeom, width: float,
                   a: np.ndarray, b: np.ndarray, rgba: Sequence[float]) -> None:
        geom = self._add(scene, kind, (0.0, 0.0, 0.0), a, rgba)
        if geom is not None:
            mujoco.mjv_connector(geom, kind, width, np.asarray(a, float), np.asarray(b, float))

    def _fade_obstacles(self, scene: mujoco.MjvScene) -> None:
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid in self._obstacles:
                g.rgba[3] = CHASE_OBSTACLE_ALPHA
                g.transparent = 1

    def _color_tendon(self, scene: mujoco.MjvScene, data: mujoco.MjData) -> None:
        tendon = self.ids.diagonal_tendon
        rgba = strain_rgba((float(data.ten_length[tendon]) - self._rest) / self._rest,
                           self._strain_scale)
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_TENDON and g.objid == tendon:
                g.rgba[:] = rgba
                g.transparent = 0

    def _draw_markers(self, scene: mujoco.MjvScene) -> None:
        """Target disc and standoff circle for models built without them."""
        if self.scenario is None:
            return
        tx, ty = self.scenario.target.position
        radius = self.scenario.target.standoff_radius
        self._add(scene, mujoco.mjtGeom.mjGEOM_CYLINDER, (0.08, 0.08, 0.01),
                  np.array([tx, ty, 0.01]), MARKER_RGBA)
        angles = np.linspace(0.0, 2 * np.pi, _MARKER_SEGMENTS + 1)
        ring = np.stack([tx + radius * np.cos(angles), ty + radius * np.sin(angles),
                         np.full_like(angles, 0.01)], axis=1)
        for a, b in itertools.pairwise(ring):
            self._connector(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.015, a, b, MARKER_RGBA)

    def _draw_lambda(self, scene: mujoco.MjvScene, ann: Annotations) -> None:
        line = (*LAMBDA_RGBA[:3], 0.8)
        for lam, surface in zip(ann.lambda_points, ann.surface_points):
            self._add(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (LAMBDA_RADIUS, 0, 0), lam,
                      LAMBDA_RGBA)
            if np.linalg.norm(surface - lam) > 1e-6:
                self._connector(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.3 * LAMBDA_RADIUS,
                                lam, surface, line)

    def _draw_trails(self, scene: mujoco.MjvScene, ann: Annotations, view_height: int) -> None:
        span = self.options.trail_seconds
        if span <= 0 or ann.trail.shape[1] < 2:
            return
        width = max(1.0, TRAIL_WIDTH_PER_720 * view_height / 720)
        alpha = TRAIL_ALPHA * np.clip(1.0 - ann.trail_age[1:] / span, 0.0, 1.0)
        for k in range(ann.trail.shape[0]):
            path, rgb = ann.trail[k], UAV_RGB[k % len(UAV_RGB)]
            for s in range(path.shape[0] - 1):
                if alpha[s] > 0.01 and np.any(path[s] != path[s + 1]):
                    self._connector(scene, mujoco.mjtGeom.mjGEOM_LINE, width, path[s],
                                    path[s + 1], (*rgb, float(alpha[s])))

    def _draw_label(self, scene: mujoco.MjvScene, view: _GlView, band: int,
                    lines: Sequence[str]) -> None:
        _, line_px, _ = label_layout(view.w, view.h)
        depth = _LABEL_DEPTH
        half = 0.5 * view.pixel_size(depth) * np.array([view.w, band, 1e-3])
        panel = self._add(scene, mujoco.mjtGeom.mjGEOM_BOX, half,
                          view.point(view.w / 2, band / 2, depth), PANEL_RGBA, view.rotation)
        if panel is not None:
            panel.specular = 0.0
            panel.shininess = 0.0
        for i, text in enumerate(lines[:LABEL_LINES]):
            baseline = (i + 1.05) * line_px  # mjr_text anchors at the text's baseline-left
            geom = self._add(scene, mujoco.mjtGeom.mjGEOM_LABEL, (0, 0, 0),
                             view.point(0.6 * line_px, baseline, 0.9 * depth), LABEL_RGBA)
            if geom is not None:
                geom.label = text[:99]


class _GlView:
    """Pixel (u right, v down from the top-left corner) at a depth in front of a
    rendered camera -> world point, from the ``mjvGLCamera`` MuJoCo renders with
    (frustum given at the near plane; its width follows the view's aspect)."""

    def __init__(self, cam: mujoco.MjvGLCamera, w: int, h: int) -> None:
        self.position = np.array(cam.pos, float)
        forward, up = np.array(cam.forward, float), np.array(cam.up, float)
        right = np.cross(forward, up)
        self.rotation = np.stack([right, up, -forward], axis=1)  # columns: camera x, y, z
        self.orthographic = bool(cam.orthographic)
        self.near = float(cam.frustum_near)
        self.top, self.bottom = float(cam.frustum_top), float(cam.frustum_bottom)
        self.center = float(cam.frustum_center)
        self.w, self.h = w, h

    def pixel_size(self, depth: float) -> float:
        """World size of one pixel at ``depth`` [m] in front of the camera [m]."""
        span = self.top - self.bottom
        return span / self.h * (1.0 if self.orthographic else depth / self.near)

    def point(self, u: float, v: float, depth: float) -> np.ndarray:
        size = self.pixel_size(depth)
        scale = 1.0 if self.orthographic else depth / self.near
        x = self.center * scale + (u - self.w / 2) * size
        y = self.top * scale - v * size
        return self.position + self.rotation @ np.array([x, y, -depth])


# ---------------------------------------------------------------- runs -> video


def iter_frames(replay: Replay, options: RenderOptions, start: float = 0.0,
                end: float | None = None, progress: bool = False
                ) -> Iterator[tuple[float, np.ndarray]]:
    """(t_i [s], frame) for every frame of ``replay`` in [start, end].

    Each frame array is reused for the next; copy it to keep it.
    """
    times, samples = replay.frame_samples(options, start, end)
    data = mujoco.MjData(replay.model)
    with SceneRenderer(replay.model, replay.ids, options, replay.scenario) as renderer:
        bar = _progress(len(times), progress, f"render {replay.run_dir.name or replay.run_dir}")
        try:
            for t, k in zip(times, samples):
                replay.set_state(data, int(k))
                frame = renderer.render(data, replay.annotations(int(k), options.trail_seconds))
                yield float(t), frame
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()


def render_run(run_dir: Path, options: RenderOptions = RenderOptions(),
               out_path: Path | None = None, progress: bool = True, *,
               start: float = 0.0, end: float | None = None) -> Path:
    """Render a saved physics run to ``out_path`` (default ``run_dir/video.mp4``).

    Does not simulate: frames are replayed from the log's qpos (see the module
    docstring for sampling and overlays). ``start``/``end`` [s] restrict the
    simulated time window. The file is written next to its final name and
    renamed into place when complete.

    Returns:
        The path written.

    Raises:
        RenderError: The run cannot be replayed.
    """
    replay = Replay.load(Path(run_dir))
    out = Path(out_path) if out_path is not None else replay.run_dir / VIDEO_NAME
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial{out.suffix or '.mp4'}")
    try:
        with _video_writer(tmp, options) as writer:
            for _, frame in iter_frames(replay, options, start, end, progress):
                writer.add_image(frame)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def render_preview(run_dir: Path, out_path: Path, seconds: float = 20.0, start: float = 0.0,
                   speed: float = 2.0, resolution: tuple[int, int] = PREVIEW_RESOLUTION,
                   camera: str = "top", fps: float = 30.0, progress: bool = True) -> Path:
    """A short small clip: ``seconds`` of simulated time from ``start`` [s].

    The defaults cover the paper run's obstacle squeeze (closest approaches
    at about 4, 7 and 11 s) and the arrival at the standoff circle in 10 s of
    640x360 video at twice real time (about 0.2 MB).
    """
    options = RenderOptions(camera=camera, fps=fps, resolution=tuple(resolution), speed=speed)
    return render_run(run_dir, options, out_path, progress, start=start, end=start + seconds)


def _video_writer(path: Path, options: RenderOptions):  # -> mediapy.VideoWriter
    import imageio_ffmpeg
    import mediapy

    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    w, h = options.resolution
    return mediapy.VideoWriter(path, shape=(h, w), fps=options.fps, codec=CODEC, crf=CRF,
                               ffmpeg_args=list(FFMPEG_ARGS))


def _progress(total: int, enabled: bool, label: str):  # -> tqdm | None
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=label, dynamic_ncols=True)
