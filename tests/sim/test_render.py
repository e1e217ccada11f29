"""The stereo renderer against analytic geometry, and the synthetic knee it is meant for."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hw.sim.camera import StereoRig, arthroscope_rig
from hw.sim.phantom import ACL, CARTILAGE, LOOKS, Part, Phantom, ellipsoid, knee_phantom
from hw.sim.render import StereoRenderer

PLANE_Z_MM = 20.0
PLANE_MAX_X_MM = 5.0  # the plane ends here: rays further right see nothing
BALL_CENTRE_MM = np.array([-3.0, 2.0, 12.0])
BALL_RADIUS_MM = 4.0


@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return arthroscope_rig()


@pytest.fixture(scope="module")
def simple_scene(rig: StereoRig) -> StereoRenderer:
    plane = Part(
        "plane",
        CARTILAGE,
        np.array(
            [[-200, -200, 0], [PLANE_MAX_X_MM, -200, 0], [PLANE_MAX_X_MM, 200, 0], [-200, 200, 0]]
        )
        + np.array([0.0, 0.0, PLANE_Z_MM]),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    ball = ellipsoid("ball", ACL, BALL_CENTRE_MM, [BALL_RADIUS_MM] * 3, resolution=200)
    return StereoRenderer(Phantom([plane, ball], look="cadaver"), rig, seed=1)


def _analytic(rays_world: np.ndarray, origin: np.ndarray):
    """Ray parameter t of the plane and the ball, and each ray's closest approach to the ball
    centre (mm), for unit rays (..., 3) from ``origin``."""
    t_plane = (PLANE_Z_MM - origin[2]) / rays_world[..., 2]
    x_plane = origin[0] + t_plane * rays_world[..., 0]
    t_plane = np.where(x_plane <= PLANE_MAX_X_MM, t_plane, np.inf)
    to_centre = BALL_CENTRE_MM - origin
    along = rays_world @ to_centre
    approach = np.sqrt(np.maximum(to_centre @ to_centre - along**2, 0.0))
    t_ball = along - np.sqrt(np.maximum(BALL_RADIUS_MM**2 - approach**2, 0.0))
    t_ball = np.where(approach < BALL_RADIUS_MM, t_ball, np.inf)
    return t_plane, t_ball, approach, x_plane


def test_depth_and_labels_match_analytic_geometry(
    simple_scene: StereoRenderer, rig: StereoRig
) -> None:
    frame = simple_scene.render(np.eye(4))
    for view, eye in ((frame.left, rig.left), (frame.right, rig.right)):
        rays_cam = eye.ray_directions()
        R, origin = view.T_world_eye[:3, :3], view.T_world_eye[:3, 3]
        rays_world = rays_cam @ R.T
        t_plane, t_ball, approach, x_plane = _analytic(rays_world, origin)
        t_true = np.minimum(t_plane, t_ball)
        depth_true = np.where(np.isfinite(t_true), t_true * rays_cam[..., 2], 0.0)

        # stay clear of silhouettes, where a 1e-4 mm mesh error moves grazing hits far
        on_ball = approach < BALL_RADIUS_MM - 0.2
        off_ball = approach > BALL_RADIUS_MM + 0.2
        on_plane = off_ball & (x_plane < PLANE_MAX_X_MM - 0.2)
        nothing = off_ball & (x_plane > PLANE_MAX_X_MM + 0.2)
        assert min(on_ball.sum(), on_plane.sum(), nothing.sum()) > 3000

        error = np.abs(view.depth_mm - depth_true)
        assert error[on_plane].max() < 0.01, f"plane depth error {error[on_plane].max():.4f} mm"
        assert error[on_ball].max() < 0.01, f"ball depth error {error[on_ball].max():.4f} mm"
        assert np.all(view.depth_mm[nothing] == 0)
        assert view.depth_mm.dtype == np.float32 and view.labels.dtype == np.uint8

        assert np.all(view.labels[on_ball] == ACL)
        assert np.all(view.labels[on_plane] == CARTILAGE)
        assert np.all(view.labels[nothing] == 0)
        assert view.bgr[nothing].mean() < 4  # nothing there, nothing lit: sensor noise only


def test_the_right_eye_sees_what_the_left_eye_depth_predicts(rig: StereoRig) -> None:
    phantom = knee_phantom("cadaver")
    frame = StereoRenderer(phantom, rig).render(phantom.suggested_views()[2])
    depth_left, depth_right = frame.left.depth_mm, frame.right.depth_mm

    # pixels on smooth surfaces: no depth edge nearby in either eye
    def smooth(depth: np.ndarray) -> np.ndarray:
        grown = cv2.dilate(depth, np.ones((7, 7))) - cv2.erode(depth, np.ones((7, 7)))
        return (depth > 0) & (grown < 0.05 * depth)

    v, u = np.nonzero(smooth(depth_left))
    pick = np.random.default_rng(0).choice(len(u), 2000, replace=False)
    v, u = v[pick], u[pick]
    rays = rig.left.ray_directions()[v, u]
    points_left = rays * (depth_left[v, u] / rays[:, 2])[:, None]
    T = rig.T_right_left
    points_right = points_left @ T[:3, :3].T + T[:3, 3]
    right_px = rig.right.project(points_right)
    inside = np.all((right_px > 4) & (right_px < 379), axis=1)
    ur, vr = right_px[inside].T.astype(np.float32)
    sampled = cv2.remap(depth_right, ur, vr, cv2.INTER_LINEAR).ravel()
    smooth_right = cv2.remap(smooth(depth_right).astype(np.uint8), ur, vr, cv2.INTER_NEAREST)
    usable = smooth_right.ravel() > 0
    assert usable.sum() > 1000
    error = np.abs(sampled - points_right[inside, 2])[usable]
    assert np.median(error) < 0.005 and np.percentile(error, 99) < 0.05, (
        f"right-eye depth vs left-eye prediction: median {np.median(error):.4f} mm"
    )


def test_exposure_brightens_and_saturates(simple_scene: StereoRenderer) -> None:
    means, saturated = [], []
    for exposure in (0.25, 1.0, 4.0):
        bgr = simple_scene.render(np.eye(4), exposure=exposure).left.bgr
        means.append(bgr.mean())
        saturated.append((bgr == 255).mean())
    assert means[0] < 0.7 * means[1] < 0.7 * means[2]
    assert saturated[2] > saturated[1] + 0.05


def test_tip_light_falls_off_to_dark_edges(simple_scene: StereoRenderer) -> None:
    grey = simple_scene.render(np.eye(4)).left.bgr.mean(axis=-1)
    centre = grey[150:230, 60:140].mean()  # the plane straight ahead, left of the ball
    corner = grey[:40, :40].mean()
    assert centre > 2.0 * corner


def test_noise_is_seeded(rig: StereoRig, simple_scene: StereoRenderer) -> None:
    again = StereoRenderer(simple_scene.phantom, rig, seed=1)
    other = StereoRenderer(simple_scene.phantom, rig, seed=2)
    first = simple_scene.render(np.eye(4))  # the fixture may have rendered before: compare fresh
    fresh = StereoRenderer(simple_scene.phantom, rig, seed=1).render(np.eye(4))
    np.testing.assert_array_equal(again.render(np.eye(4)).left.bgr, fresh.left.bgr)
    differs = other.render(np.eye(4)).left.bgr.astype(int) - fresh.left.bgr
    assert np.abs(differs).mean() > 0.2  # noise differs ...
    assert abs(differs.mean()) < 0.5  # ... the picture does not
    np.testing.assert_array_equal(first.left.depth_mm, fresh.left.depth_mm)


@pytest.fixture(scope="module")
def knee_frames(rig: StereoRig) -> dict[str, list]:
    frames = {}
    for look in LOOKS:
        phantom = knee_phantom(look)
        renderer = StereoRenderer(phantom, rig)
        frames[look] = [renderer.render(T) for T in phantom.suggested_views()]
    return frames


def test_knee_views_see_several_tissues_at_arthroscopic_range(knee_frames: dict) -> None:
    for frame in knee_frames["cadaver"]:
        for view in (frame.left, frame.right):
            fractions = np.bincount(view.labels.ravel(), minlength=5) / view.labels.size
            assert fractions[0] == 0  # the capsule closes the joint: every ray hits tissue
            assert (fractions[1:] > 0.01).sum() >= 3, fractions
            depth = view.depth_mm
            assert depth.min() > 2.0
            assert 5.0 < np.median(depth) < 30.0


def test_both_looks_share_the_geometry(knee_frames: dict) -> None:
    for printed, cadaver in zip(knee_frames["printed"], knee_frames["cadaver"], strict=True):
        np.testing.assert_array_equal(printed.left.depth_mm, cadaver.left.depth_mm)
        np.testing.assert_array_equal(printed.right.labels, cadaver.right.labels)


def _texture_energy(bgr: np.ndarray, labels: np.ndarray) -> float:
    """Mean squared band-pass (σ 0.7–3 px) response inside tissue regions, away from edges."""
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    band = cv2.GaussianBlur(grey, (0, 0), 0.7) - cv2.GaussianBlur(grey, (0, 0), 3.0)
    interior = np.zeros(labels.shape, bool)
    for label in np.unique(labels):
        interior |= cv2.erode((labels == label).astype(np.uint8), np.ones((9, 9))) > 0
    lit = grey > 60
    return float(np.mean(band[interior & lit] ** 2))


def test_printed_look_has_far_more_texture_than_cadaver(knee_frames: dict) -> None:
    energy = {
        look: np.mean([_texture_energy(f.left.bgr, f.left.labels) for f in knee_frames[look]])
        for look in LOOKS
    }
    assert energy["printed"] > 3.5 * energy["cadaver"], energy


@pytest.mark.slow
def test_portal_motion_stays_inside_the_joint(rig: StereoRig) -> None:
    phantom = knee_phantom("cadaver")
    renderer = StereoRenderer(phantom, rig)
    for view in range(len(phantom.suggested_views())):
        motion = phantom.portal_motion(view)
        for t_s in np.linspace(0.0, 12.0, 5):
            frame = renderer.render(motion.pose_at(t_s))
            assert frame.left.depth_mm.min() > 1.0, (view, t_s)
            assert (frame.left.labels == 0).sum() == 0


def test_render_rejects_bad_arguments(simple_scene: StereoRenderer) -> None:
    with pytest.raises(ValueError, match="4×4"):
        simple_scene.render(np.eye(3))
    with pytest.raises(ValueError, match="exposure"):
        simple_scene.render(np.eye(4), exposure=0.0)
