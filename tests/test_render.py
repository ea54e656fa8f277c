"""Video rendering: pixels land where the camera model puts them, overlays are
drawn, the encoded video has the right frames, and a replayed run renders
the same frames as the live simulation did.

Projections here are written out from MuJoCo's documented camera model (pose
from ``data.cam_xpos`` / ``cam_xmat``, camera looks along its -z; ``fovy`` is
the vertical field of view in degrees, or the vertical extent in metres for an
orthographic camera), not taken from mjsim.render. The one thing taken from
the renderer is ``label_band_px``: the documented number of rows reserved for
the label above the camera's view.

Tests that draw need an OpenGL context; they skip, with the reason, only when
``mujoco.Renderer`` cannot be created at all.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from controllers.geometry import lambda_points
from mjsim.assembly import TOP_CAMERA_ASPECT, SceneIds, build_scene, compile_scene
from mjsim.jobs import fly_job, write_run_inputs
from mjsim.physics import PhysicsOptions
from mjsim.render import (
    Annotations,
    RenderOptions,
    Replay,
    SceneRenderer,
    add_cli_arguments,
    frame_samples,
    iter_frames,
    options_from_args,
    parse_resolution,
    render_run,
    strain_rgba,
)
from mjsim.runlog import RunLog, atomic_write_json
from mjsim.scenario import Scenario

# Test frame: 4:3 like the top camera's framing, big enough that a vehicle
# body covers ~100 pixels in the plan view.
W, H = 1280, 960
PURE = ((1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
"""Test colours of UAVs 1..4: red, yellow, blue, magenta (the scene's markers are green)."""


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def gl() -> None:
    """Skip drawing tests when no GL backend can be created at all."""
    try:
        renderer = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 64, 64)
    except Exception as err:  # noqa: BLE001 -- EGL, OSMesa and GLFW fail in different ways
        pytest.skip(f"no OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                    f"{type(err).__name__}: {err}")
    renderer.close()


@pytest.fixture(scope="module")
def scene(paper: Scenario) -> tuple[mujoco.MjModel, SceneIds]:
    return compile_scene(paper)


@pytest.fixture(scope="module")
def fly_dir(paper: Scenario, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 1 s `mjsim fly` run directory (flight quality is irrelevant here)."""
    out = tmp_path_factory.mktemp("fly")
    fly_job(paper, out, PhysicsOptions(duration=1.0), quiet=True)
    return out


def recolored(model: mujoco.MjModel, ids: SceneIds) -> mujoco.MjModel:
    """A copy with every geom of UAV k's airframe body in the pure colour PURE[k]."""
    model = copy.copy(model)
    for k, body in enumerate(ids.vehicle_bodies):
        geoms = np.flatnonzero(model.geom_bodyid == body)
        model.geom_matid[geoms] = -1
        model.geom_rgba[geoms] = (*PURE[k], 1.0)
    return model


def color_mask(image: np.ndarray, rgb: tuple[float, float, float]) -> np.ndarray:
    """Pixels whose colour is a lit version of the pure colour ``rgb``: channels
    that are 1 in ``rgb`` above 100 and at least 2.5x every channel that is 0.

    Lighting and specular highlights scale and whiten a pure colour but keep
    the lit channels well above the unlit ones; the floor (blue-grey, all
    channels within a factor 2), obstacles (salmon) and markers fail this.
    """
    img = image.astype(float)
    on = np.array(rgb) > 0.5
    lit = img[..., on].min(axis=-1)
    dark = img[..., ~on].max(axis=-1)
    return (lit > 100) & (lit > 2.5 * dark + 1)


def reddish(image: np.ndarray) -> np.ndarray:
    """Obstacle-coloured pixels (material rgba 0.75 0.3 0.25, lit): R well above G and B."""
    img = image.astype(float)
    return (img[..., 0] > img[..., 1] + 60) & (img[..., 0] > img[..., 2] + 60)


def project(model: mujoco.MjModel, data: mujoco.MjData, cam: int, w: int, h: int,
            band: int, points: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates (u right, v down; pixel (c, r) covers
    [c, c+1) x [r, r+1)) of world ``points`` (N, 3): MuJoCo's camera model,
    with the camera's view filling rows band .. h below the label band."""
    local = (np.atleast_2d(points) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    view_h = h - band
    if model.cam_projection[cam] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
        scale = view_h / model.cam_fovy[cam]  # fovy = vertical extent [m]
        x, y = local[:, 0] * scale, local[:, 1] * scale
    else:
        f = (view_h / 2) / math.tan(math.radians(model.cam_fovy[cam]) / 2)
        x, y = f * local[:, 0] / -local[:, 2], f * local[:, 1] / -local[:, 2]
    return np.stack([w / 2 + x, band + view_h / 2 - y], axis=1)


def centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def known_state(model: mujoco.MjModel, ids: SceneIds) -> mujoco.MjData:
    """qpos0 with the formation shifted by (0.9, -0.4) m and UAV 3 by a further
    (0.35, 0.25) m, so no vehicle sits where the scenario placed it."""
    data = mujoco.MjData(model)
    for k, adr in enumerate(ids.qpos_adr):
        data.qpos[adr:adr + 2] += (0.9, -0.4)
        if k == 2:
            data.qpos[adr:adr + 2] += (0.35, 0.25)
    mujoco.mj_forward(model, data)
    return data


# ---------------------------------------------------------------- options (no GL)


def test_parse_resolution_and_cli_arguments() -> None:
    assert parse_resolution("1280x720") == (1280, 720)
    assert parse_resolution(" 640X360 ") == (640, 360)
    for bad in ("1280", "12x7x3", "axb", "0x720", "1281x720", "-640x360", "99999x720"):
        with pytest.raises(ValueError) as err:
            parse_resolution(bad)
        message = str(err.value)
        assert "--resolution" in message and repr(bad) in message and "\n" not in message

    parser = argparse.ArgumentParser(exit_on_error=False)
    add_cli_arguments(parser)
    assert options_from_args(parser.parse_args([])) == RenderOptions()
    got = options_from_args(parser.parse_args(
        ["--camera", "both", "--fps", "24", "--resolution", "640x360", "--speed", "2.5"]))
    assert got == RenderOptions(camera="both", fps=24.0, resolution=(640, 360), speed=2.5)
    with pytest.raises(argparse.ArgumentError, match="--resolution"):
        parser.parse_args(["--resolution", "640x361"])
    with pytest.raises(argparse.ArgumentError, match="--speed"):
        parser.parse_args(["--speed", "0"])
    for bad in ({"camera": "side"}, {"fps": 0.0}, {"speed": -1.0}, {"resolution": (640, 361)},
                {"trail_seconds": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RenderOptions(**bad)


def test_frame_samples_are_the_nearest_logged_samples() -> None:
    t_log = np.arange(1001) * 0.01 + 1e-12 * np.sin(np.arange(1001))  # 10 s at 100 Hz
    for fps, speed in ((30.0, 1.0), (30.0, 2.0), (24.0, 0.5)):
        times, k = frame_samples(t_log, fps, speed)
        step = speed / fps
        assert len(times) == math.floor(10.0 / step + 1e-9) + 1
        np.testing.assert_allclose(times, np.arange(len(times)) * step, atol=1e-12)
        brute = np.abs(t_log[None, :] - times[:, None]).argmin(axis=1)
        assert np.all(np.abs(t_log[k] - times) <= np.abs(t_log[brute] - times) + 1e-12)
    times, k = frame_samples(t_log, 10.0, 2.0, start=3.0, end=4.0)
    np.testing.assert_allclose(times, [3.0, 3.2, 3.4, 3.6, 3.8, 4.0], atol=1e-12)
    np.testing.assert_array_equal(k, [300, 320, 340, 360, 380, 400])


def test_replay_state_and_annotations_come_from_the_log(fly_dir: Path, paper: Scenario) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rebuilt model must match the one that flew
        replay = Replay.load(fly_dir)
    log = replay.log
    data = mujoco.MjData(replay.model)
    for k in range(len(log.t)):
        replay.set_state(data, k)
        # The runner reads the hardpoints after mj_step1 of the logged state, so
        # the replayed kinematics of the logged qpos give them back exactly.
        np.testing.assert_array_equal(data.site_xpos[replay.ids.hardpoint_sites],
                                      log.extra["hardpoints"][k], err_msg=str(k))

    k = len(log.t) // 2
    ann = replay.annotations(k, trail_seconds=0.3)
    np.testing.assert_array_equal(ann.trail[:, -1], log.extra["hardpoints"][k])
    assert ann.trail_age[-1] == 0.0 and ann.trail_age[0] <= 0.3 + 1e-9
    assert np.all(np.diff(ann.trail_age) < 0)
    np.testing.assert_allclose(ann.lambda_points[:, :2], log.lambda_point[k])
    np.testing.assert_allclose(ann.lambda_points[:, 2], log.extra["hardpoints"][k, :, 2].mean())
    # Surface points lie on each obstacle's circle, on the ray towards lambda*.
    rel = ann.surface_points[:, :2] - paper.obstacle_centers
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), paper.obstacle_radii, atol=1e-12)
    h = log.h_obstacle[k]
    worst = int(h.argmin())
    assert f"min obstacle clearance {h[worst]:+.3f} m (O{worst + 1})" in ann.lines[0]
    hp = log.extra["hardpoints"][k]
    drift = max(abs(np.linalg.norm(hp[i] - hp[(i + 1) % 4]) - paper.edge_length)
                for i in range(4))
    assert f"edge drift (3-D) {drift:.1e} m" in ann.lines[1]


def test_replay_prefers_a_saved_compiled_model(fly_dir: Path, tmp_path: Path) -> None:
    for name in ("scenario.toml", "log.npz", "metrics.json", "run.json"):
        (tmp_path / name).write_bytes((fly_dir / name).read_bytes())
    rebuilt = Replay.load(tmp_path)
    assert rebuilt.model_source == "rebuilt"
    mujoco.mj_saveModel(rebuilt.model, str(tmp_path / "model.mjb"), None)
    saved = Replay.load(tmp_path)
    assert saved.model_source == "model.mjb"
    data_a, data_b = mujoco.MjData(rebuilt.model), mujoco.MjData(saved.model)
    k = len(saved.log.t) - 1
    rebuilt.set_state(data_a, k)
    saved.set_state(data_b, k)
    np.testing.assert_array_equal(data_a.geom_xpos, data_b.geom_xpos)


# ---------------------------------------------------------------- pixels


def test_top_view_puts_each_vehicle_where_the_orthographic_camera_projects_it(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds]) -> None:
    model, ids = scene
    model = recolored(model, ids)
    data = known_state(model, ids)
    options = RenderOptions(camera="top", resolution=(W, H))
    with SceneRenderer(model, ids, options) as renderer:
        image = renderer.render(data).copy()
        band = renderer.label_band_px[0]
        cam = renderer.camera_ids[0]
        # The view is wider than TOP_CAMERA_ASPECT, so the extent is the model's own.
        assert W / (H - band) >= TOP_CAMERA_ASPECT
        assert renderer.model.cam_fovy[cam] == model.cam_fovy[cam]
    centres = project(model, data, cam, W, H, band, data.xpos[ids.vehicle_bodies])
    # The airframe's geoms are symmetric about the body origin in plan (rotors
    # at 45 + 90 k deg, plate and battery centred), so the visible footprint's
    # centroid is the projected origin. Its ~250 pixels average out
    # rasterization at the rim (measured error ~0.1 px); 0.5 px still catches
    # a one-pixel shift or a half-pixel-centre mistake in either direction.
    for k, rgb in enumerate(PURE):
        mask = color_mask(image, rgb)
        assert mask.sum() > 50, f"UAV {k + 1}: colour {rgb} not found"
        np.testing.assert_allclose(centroid(mask), centres[k], atol=0.5,
                                   err_msg=f"UAV {k + 1}")
        # ... and nowhere else: every pixel of the colour lies within the
        # vehicle's projected plan radius (plus 2 px of rasterization).
        radius = _plan_radius(model, ids, k) * (H - band) / model.cam_fovy[cam] + 2
        rows, cols = np.nonzero(mask)
        dist = np.hypot(cols + 0.5 - centres[k, 0], rows + 0.5 - centres[k, 1])
        assert dist.max() <= radius, f"UAV {k + 1}: colour found {dist.max():.1f} px away"


def _plan_radius(model: mujoco.MjModel, ids: SceneIds, k: int) -> float:
    """Largest horizontal reach of UAV k's airframe geoms from the body origin [m]."""
    geoms = np.flatnonzero(model.geom_bodyid == ids.vehicle_bodies[k])
    reach = np.linalg.norm(model.geom_pos[geoms, :2], axis=1) + model.geom_rbound[geoms]
    return float(reach.max())


def test_chase_view_puts_each_vehicle_where_the_perspective_camera_projects_it(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds]) -> None:
    model, ids = scene
    model = recolored(model, ids)
    data = known_state(model, ids)
    options = RenderOptions(camera="chase", resolution=(W, H))
    with SceneRenderer(model, ids, options) as renderer:
        image = renderer.render(data).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
    centres = project(model, data, cam, W, H, band, data.xpos[ids.vehicle_bodies])
    depth = np.linalg.norm(data.xpos[ids.vehicle_bodies] - data.cam_xpos[cam], axis=1)
    f = ((H - band) / 2) / math.tan(math.radians(model.cam_fovy[cam]) / 2)
    for k, rgb in enumerate(PURE):
        mask = color_mask(image, rgb)
        assert mask.sum() > 20, f"UAV {k + 1}: colour {rgb} not found"
        # Seen obliquely from above, the visible surface (top and near side)
        # sits above the body origin (measured ~1.7 px at ~20 px plan radius):
        # allow a quarter of the vehicle's projected plan radius.
        allowed = f * _plan_radius(model, ids, k) / depth[k] / 4
        np.testing.assert_allclose(centroid(mask), centres[k], atol=allowed,
                                   err_msg=f"UAV {k + 1}")


def test_obstacles_cover_exactly_their_projected_discs(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds], paper: Scenario) -> None:
    model, ids = scene
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with SceneRenderer(model, ids, RenderOptions(camera="top", resolution=(W, H))) as renderer:
        image = renderer.render(data).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
    red = reddish(image)
    rows, cols = np.mgrid[0:H, 0:W]
    scale = (H - band) / model.cam_fovy[cam]  # [px/m]
    for m, obstacle in enumerate(paper.obstacles):
        top = np.array([*obstacle.center, obstacle.height])
        centre = project(model, data, cam, W, H, band, top)[0]
        r_px = obstacle.radius * scale
        dist = np.hypot(cols + 0.5 - centre[0], rows + 0.5 - centre[1])
        inside, ring = dist < r_px - 1.5, (dist > r_px + 1.5) & (dist < 1.5 * r_px)
        assert red[int(centre[1]), int(centre[0])], f"obstacle {m}: centre pixel not red"
        assert red[inside].mean() > 0.99, f"obstacle {m}: disc not filled"
        assert red[ring].mean() < 0.01, f"obstacle {m}: red outside its radius"
        # Area: the disc's rasterized area matches pi r^2 to within its
        # one-pixel rim (2 pi r px) -- a wrong extent by 5 % would fail.
        area = red[dist < 1.5 * r_px].sum()
        assert abs(area - math.pi * r_px ** 2) < 2 * math.pi * r_px, (m, area, r_px)


def test_overlays_are_drawn_where_they_belong(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds]) -> None:
    model, ids = scene
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    z = float(data.site_xpos[ids.hardpoint_sites, 2].mean())
    lam = np.array([[2.0, 1.0, z]])
    trail = np.tile(np.array([[4.0, 7.0, z], [5.0, 7.0, z]]), (4, 1, 1))
    trail[1:] += [0.0, -20.0, 0.0]  # UAVs 2..4 off screen; UAV 1's trail is a 1 m segment
    ann = Annotations(lambda_points=lam, surface_points=lam + [0.0, -0.5, 0.0],
                      trail=trail, trail_age=np.array([1.0, 0.0]),
                      lines=("t = 1.00 s     label line one", "label line two"))
    options = RenderOptions(camera="top", resolution=(W, H), trail_seconds=10.0)
    relabelled = Annotations(lam, ann.surface_points, trail, ann.trail_age,
                             ("t = 99.99 s", "something else"))
    with SceneRenderer(model, ids, options) as renderer:
        plain = renderer.render(data).copy()
        drawn = renderer.render(data, ann).copy()
        other = renderer.render(data, relabelled).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]

    # lambda*-point: an orange sphere (1, 0.55, 0) at its projected position
    # (lit from above it saturates towards yellow: R high, B low).
    u, v = project(model, data, cam, W, H, band, lam)[0].astype(int)
    r, g, b = drawn[v, u].astype(int)
    assert r > 200 and r >= g and b < 80, drawn[v, u]
    assert not (plain[v, u, 0] > 200 and plain[v, u, 2] < 80)
    # ... and its line to the obstacle surface, halfway along.
    u, v = project(model, data, cam, W, H, band, lam + [0.0, -0.25, 0.0])[0].astype(int)
    assert int(drawn[v, u, 0]) > int(drawn[v, u, 2]) + 100, drawn[v, u]

    # Trail: UAV 1's newest segment is 90 % opaque; its colour (0.84, 0.15,
    # 0.16) dominates the blue-grey floor underneath.
    u, v = project(model, data, cam, W, H, band, trail[0].mean(axis=0))[0].astype(int)
    got, floor = drawn[v, u].astype(int), plain[v, u].astype(int)
    assert got[0] > got[1] + 80 and got[0] > got[2] + 80 and floor[2] > floor[0], (got, floor)

    # Label: the text changes only the band's pixels, the text is drawn
    # (white, MuJoCo labels) on the dark panel, and no white exists there without it.
    assert np.array_equal(drawn[band:], other[band:])
    changed = (np.abs(drawn[:band].astype(int) - other[:band].astype(int)).sum(axis=2) > 60)
    assert changed.sum() > 100, changed.sum()
    assert (drawn[:band] > 235).all(axis=2).sum() > 200
    assert (plain[:band] > 235).all(axis=2).sum() == 0


def test_markers_are_drawn_for_a_model_without_them(gl: None, paper: Scenario) -> None:
    """The target and standoff circle come from the model's marker geoms; a
    model built without them gets the same markers as overlay geoms."""
    root = build_scene(paper)
    for geom in list(root.find_all("geom")):
        if geom.name and (geom.name == "target" or geom.name.startswith("standoff")):
            geom.remove()
    bare = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    ids = SceneIds.from_model(bare)
    assert mujoco.mj_name2id(bare, mujoco.mjtObj.mjOBJ_GEOM, "standoff0") < 0
    data = mujoco.MjData(bare)
    mujoco.mj_forward(bare, data)
    ann = Annotations(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((4, 1, 3)), np.zeros(1),
                      ("", ""))
    with SceneRenderer(bare, ids, RenderOptions(resolution=(W, H)), paper) as renderer:
        without = renderer.render(data).copy()
        drawn = renderer.render(data, ann).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
    target = np.array(paper.target.position)
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False) + 0.1  # off the segment joints
    ring = np.stack([target[0] + paper.target.standoff_radius * np.cos(angles),
                     target[1] + paper.target.standoff_radius * np.sin(angles),
                     np.full(16, 0.01)], axis=1)
    pixels = project(bare, data, cam, W, H, band, np.vstack([ring, [*target, 0.02]]))

    def green(image: np.ndarray, u: int, v: int) -> bool:  # any of the 3x3 pixels
        patch = image[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).astype(int)
        return bool(np.any((patch[:, 1] > patch[:, 0] + 80) & (patch[:, 1] > patch[:, 2] + 80)))

    for i, (u, v) in enumerate(pixels.astype(int)):
        assert green(drawn, u, v), (i, u, v)
        if i < len(ring):  # (the target's pole, still in the model, is green from above)
            assert not green(without, u, v), (i, u, v)


def test_diagonal_tendon_colour_follows_its_strain(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds]) -> None:
    model, ids = scene
    a, b = 1, 3  # UAVs 2 and 4
    rest = float(model.tendon_lengthspring[ids.diagonal_tendon, 0])
    # Full colour at the end stop farthest from rest, as documented.
    full_scale = np.abs(model.tendon_range[ids.diagonal_tendon] - rest).max() / rest
    colours = {}
    ann = Annotations(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((4, 1, 3)), np.zeros(1),
                      ("", ""))  # overlays on (they colour the tendon), nothing else drawn
    data = mujoco.MjData(model)
    with SceneRenderer(model, ids, RenderOptions(resolution=(W, H))) as renderer:
        for name, factor in (("compressed", 0.45), ("rest", 1.0), ("stretched", 1.6)):
            mujoco.mj_resetData(model, data)
            mujoco.mj_forward(model, data)
            hp = data.site_xpos[ids.hardpoint_sites].copy()
            mid, half = (hp[a] + hp[b]) / 2, (hp[b] - hp[a]) / 2
            for k, sign in ((a, -1.0), (b, 1.0)):  # move both ends along the diagonal
                data.qpos[ids.qpos_adr[k]:ids.qpos_adr[k] + 3] += sign * (factor - 1) * half
            mujoco.mj_forward(model, data)
            strain = (data.ten_length[ids.diagonal_tendon] - rest) / rest
            assert strain == pytest.approx(factor - 1, abs=1e-9)
            image = renderer.render(data, ann)
            band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
            u, v = project(model, data, cam, W, H, band, mid)[0].astype(int)
            colours[name] = image[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).mean(axis=0)
            expected = strain_rgba(strain, full_scale)[:3]
            # Lit colour keeps the hue: its channel order matches the set colour's.
            if name != "rest":
                assert np.argmax(colours[name]) == np.argmax(expected), (name, colours[name])
    assert colours["stretched"][0] > colours["stretched"][2] + 100
    assert colours["compressed"][2] > colours["compressed"][0] + 100
    assert colours["rest"].min() > 180  # white-ish at rest


# ---------------------------------------------------------------- video


def read_video(path: Path) -> tuple[np.ndarray, float]:
    """Decode with imageio-ffmpeg (mediapy.read_video passes ``-vsync``, which
    the ffmpeg 9 that imageio-ffmpeg ships no longer accepts): (frames, fps)."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    return np.array(frames), float(meta["fps"])


def test_video_has_the_planned_frames_and_matches_the_raw_frames(gl: None,
                                                                  fly_dir: Path) -> None:
    options = RenderOptions(camera="both", fps=10.0, resolution=(320, 240), speed=1.0)
    out = render_run(fly_dir, options, fly_dir / "test.mp4", progress=False)
    replay = Replay.load(fly_dir)
    raw = [frame.copy() for _, frame in iter_frames(replay, options)]
    video, fps = read_video(out)
    duration = float(replay.log.t[-1])
    assert len(raw) == math.floor(duration * options.fps / options.speed + 1e-9) + 1 == 11
    assert video.shape == (len(raw), 240, 320, 3)
    assert fps == pytest.approx(10.0)
    for i, (decoded, frame) in enumerate(zip(video, raw)):
        assert frame.std() > 20, f"frame {i} is blank"
        # H.264 at CRF 20 on a flat-shaded scene: > 30 dB PSNR against the frame
        # it encodes (a wrong camera or time would fall far below; see next).
        assert psnr(decoded, frame) > 30.0, (i, psnr(decoded, frame))
    # The frames change over the run (the formation moves), and the video
    # keeps their order: each decoded frame is closest to its own raw frame.
    assert psnr(raw[0], raw[-1]) < psnr(video[-1], raw[-1]) - 6
    errors = np.array([[np.mean(np.abs(d.astype(float) - r)) for r in raw] for d in video])
    assert np.all(errors.argmin(axis=1) == np.arange(len(raw)))


def test_replayed_run_renders_the_live_simulation_frames(
        gl: None, paper: Scenario, tmp_path: Path) -> None:
    """Fly a short open-loop drift, render the live MjData at each frame time,
    save the run, then render the saved run: the raw frames must be identical."""
    scenario = paper
    model, ids = compile_scene(scenario)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    for adr in model.jnt_dofadr[ids.freejoints]:
        data.qvel[adr:adr + 3] = (0.8, 0.3, 0.0)  # the whole ring drifts
    options = RenderOptions(camera="both", fps=20.0, resolution=(320, 240), speed=1.0)
    substeps = scenario.control_substeps
    samples = 51  # 0.5 s at 100 Hz
    _, frame_k = frame_samples(np.arange(samples) / 100.0, options.fps,
                               options.speed)
    qpos, hard, live = [], [], {}
    for k in range(samples):
        mujoco.mj_forward(model, data)  # derived quantities of the current state
        qpos.append(data.qpos.copy())
        hard.append(data.site_xpos[ids.hardpoint_sites].copy())
        if k in frame_k:
            live[k] = copy.copy(data)
        for _ in range(substeps):
            mujoco.mj_step(model, data)
    assert not any(w.number for w in data.warning)
    hard_a = np.array(hard)
    p = hard_a[:, :, :2]
    lam = [lambda_points(pk, scenario.obstacle_centers) for pk in p]
    log = RunLog(
        mode="physics", t=np.arange(samples) / 100.0, p=p, u=np.zeros_like(p),
        h_obstacle=np.array([x.distances for x in lam]) - scenario.obstacle_radii,
        h_shape=np.zeros(samples), lambda_point=np.array([x.points for x in lam]),
        slack=np.zeros((samples, 2)), qp_fallback=np.zeros(samples, dtype=bool),
        extra={"qpos": np.array(qpos), "hardpoints": hard_a,
               "payload_mass_kg": np.array(scenario.payload.mass)})
    write_run_inputs(tmp_path, scenario, {"mode": "physics"})
    log.save(tmp_path / "log.npz")
    atomic_write_json(tmp_path / "metrics.json", {"payload_mass_kg": scenario.payload.mass})

    replay = Replay.load(tmp_path)
    replayed = [f.copy() for _, f in iter_frames(replay, options)]
    assert len(replayed) == len(frame_k) == 11
    with SceneRenderer(model, ids, options, scenario) as renderer:
        for i, k in enumerate(frame_k):
            frame = renderer.render(live[int(k)], replay.annotations(int(k), options.trail_seconds))
            # Same state, same model, same overlays: bit-identical pixels.
            assert np.array_equal(frame, replayed[i]), (i, np.abs(
                frame.astype(int) - replayed[i]).max())
    assert psnr(replayed[0], replayed[-1]) < 40, "the drift should be visible"


# ---------------------------------------------------------------- box and polygon obstacles


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|q - segment(a, b)| for points q (..., 2)."""
    e = b - a
    t = np.clip(((q - a) @ e) / (e @ e), 0.0, 1.0)
    return np.linalg.norm(q - a - t[..., None] * e, axis=-1)


def _signed_distance_px(q: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Signed distance of points q (..., 2) to the convex polygon ``corners`` (K, 2),
    negative inside, either orientation."""
    nxt = np.roll(corners, -1, axis=0)
    dist = np.min([_segment_distance(q, a, b) for a, b in zip(corners, nxt)], axis=0)
    cross = [(b[0] - a[0]) * (q[..., 1] - a[1]) - (b[1] - a[1]) * (q[..., 0] - a[0])
             for a, b in zip(corners, nxt)]
    inside = np.all(np.array(cross) > 0, axis=0) | np.all(np.array(cross) < 0, axis=0)
    return np.where(inside, -dist, dist)


def warehouse() -> Scenario:
    from mjsim.scenario import load_scenario

    return load_scenario(Path(__file__).parents[1] / "mjsim" / "scenarios" / "warehouse.toml")


def test_box_and_polygon_obstacles_cover_exactly_their_projected_footprints(gl: None) -> None:
    """Plan view of the warehouse: each box and polygon obstacle is red inside its
    footprint (the typed vertices projected at its height) and not beyond it."""
    s = warehouse()
    model, ids = compile_scene(s)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with SceneRenderer(model, ids, RenderOptions(camera="top", resolution=(W, H))) as renderer:
        image = renderer.render(data).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
    red = reddish(image)
    rows, cols = np.mgrid[0:H, 0:W]
    pixels = np.stack([cols + 0.5, rows + 0.5], axis=-1)
    assert s.polygon_obstacles and not s.obstacles
    for m, polygon in enumerate(s.polygon_obstacles):
        top = np.c_[np.array(polygon.vertices), np.full(len(polygon.vertices), polygon.height)]
        corners = project(model, data, cam, W, H, band, top)
        sd = _signed_distance_px(pixels, corners)
        inside, rim = sd < -1.5, (sd > 1.5) & (sd < 12.0)
        assert inside.sum() > 100, m
        assert red[inside].mean() > 0.99, f"obstacle {m}: footprint not filled"
        assert red[rim].mean() < 0.01, f"obstacle {m}: red outside its footprint"


def test_annotations_give_the_closest_pair_of_each_polygon_obstacle() -> None:
    """The overlay's lambda*-point lies on the payload polygon, its surface point on
    the obstacle's boundary, and their distance is the brute-force signed
    distance (tests/test_polygon_runs.py); the label names the nearest obstacle."""
    from test_polygon_runs import brute_sd

    s = warehouse()
    model, ids = compile_scene(s)
    rng = np.random.default_rng(12)
    samples = 6
    p = s.formation.array[None] + rng.uniform(-0.6, 0.6, (samples, 1, 2))
    p = p + np.array([1.0, 0.0]) * np.arange(samples)[:, None, None] * 0.5
    log = RunLog(mode="physics", t=np.arange(samples) * 0.01, p=p, u=np.zeros_like(p),
                 h_obstacle=np.zeros((samples, 0)), h_shape=np.ones(samples),
                 lambda_point=np.zeros((samples, 0, 2)), slack=np.zeros((samples, 2)),
                 qp_fallback=np.zeros(samples, dtype=bool), extra={}, events=[],
                 wall_time_s=0.0)
    replay = Replay(Path("."), s, log, model, ids, 1.0, "rebuilt")
    for k in range(samples):
        ann = replay.annotations(k, 0.0)
        assert ann.lambda_points.shape == (len(s.polygon_obstacles), 3)
        np.testing.assert_allclose(ann.lambda_points[:, 2], s.formation.altitude)
        h = []
        for m, polygon in enumerate(s.polygon_obstacles):
            core = np.array(polygon.vertices)
            lam, surface = ann.lambda_points[m, :2], ann.surface_points[m, :2]
            h.append(float(brute_sd(p[k], core)[0]))
            assert np.linalg.norm(lam - surface) == pytest.approx(h[-1], abs=1e-9)
            assert abs(_signed_distance_px(lam, p[k])) < 1e-9  # on the payload's boundary
            assert abs(_signed_distance_px(surface, core)) < 1e-9  # on the obstacle's
        worst = int(np.argmin(h))
        assert f"{h[worst]:+.3f} m (O{worst + 1})" in ann.lines[0]


def test_escape_target_is_drawn_where_it_is_and_only_while_it_moves(
        gl: None, scene: tuple[mujoco.MjModel, SceneIds], fly_dir: Path) -> None:
    # From the log: the paper's first second has no detection, so no marker.
    replay = Replay.load(fly_dir)
    np.testing.assert_array_equal(replay.log.extra["clf_target"][-1],
                                  replay.scenario.target.position)
    assert replay.annotations(len(replay.log.t) - 1, 0.0).goal is None
    # Drawn: a magenta sphere (0.85, 0.2, 0.9) at the projected CLF target.
    model, ids = scene
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    z = float(data.site_xpos[ids.hardpoint_sites, 2].mean())
    goal = np.array([[4.0, 1.0, z], [2.0, 4.0, z]])
    empty = np.zeros((0, 3))
    ann = Annotations(empty, empty, np.zeros((4, 1, 3)), np.zeros(1), ("", ""), goal)
    options = RenderOptions(camera="top", resolution=(W, H), trail_seconds=0.0)
    with SceneRenderer(model, ids, options) as renderer:
        plain = renderer.render(data, Annotations(empty, empty, np.zeros((4, 1, 3)),
                                                  np.zeros(1), ("", ""))).copy()
        drawn = renderer.render(data, ann).copy()
        band, cam = renderer.label_band_px[0], renderer.camera_ids[0]
    u, v = project(model, data, cam, W, H, band, goal[:1])[0].astype(int)
    r, g, b = drawn[v, u].astype(int)
    assert r > 150 and b > 150 and g < 120, drawn[v, u]
    assert not np.array_equal(plain[v, u], drawn[v, u])


def test_top_camera_widens_to_the_flown_path_only_when_needed(paper: Scenario) -> None:
    from mjsim.assembly import TOP_CAMERA_ASPECT
    from mjsim.render import FLIGHT_PADDING_M, frame_flight

    model, _ = compile_scene(paper)  # a fresh model: the camera is changed in place
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
    pos, fovy = model.cam_pos[cam].copy(), float(model.cam_fovy[cam])

    def window() -> tuple[np.ndarray, np.ndarray]:
        c, e = model.cam_pos[cam, :2], float(model.cam_fovy[cam])
        half = np.array([e * TOP_CAMERA_ASPECT / 2, e / 2])
        return c - half, c + half

    old_low, old_high = window()
    frame_flight(model, paper.formation.array[None])  # the start is inside already
    np.testing.assert_array_equal(model.cam_pos[cam], pos)
    assert model.cam_fovy[cam] == fovy
    far = np.array([[[5.0, old_low[1] - 3.0]] * 4])  # 3 m below the window
    frame_flight(model, far)
    low, high = window()
    assert np.all(low <= old_low + 1e-12) and np.all(high >= old_high - 1e-12)
    assert low[1] == pytest.approx(old_low[1] - 3.0 - FLIGHT_PADDING_M)
    assert model.cam_pos[cam, 2] == pos[2]  # height unchanged
