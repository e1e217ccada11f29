"""Stereo calibration: each eye on its own, then the pair with the intrinsics held fixed.

The one-shot joint solve lands in different minima across OpenCV versions (an RMS of 0.63,
1.75 and 0.60 px on the same corners with 4.6, 4.14 and 5.1: `docs/measurements.md`), so
`calibrate_stereo` runs `calibrateCamera` per eye, drops views whose error stands out, and then
`stereoCalibrate` with `CALIB_FIX_INTRINSIC` and the *same* distortion flags as the mono step
(without `CALIB_RATIONAL_MODEL` there the 8-coefficient vector is truncated to 5). Models:
``pinhole`` (k1 k2 p1 p2 k3), ``rational`` (8 coefficients) and ``fisheye`` (`cv2.fisheye`,
k1..k4). OpenCV's (R, T) map left-camera points into the right camera: `T_right_left`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from capture.calibration.detect import Detection
from capture.calibration.inputs import StereoView
from capture.calibration.targets import BoardConfig
from capture.errors import CalibrationError

MODELS = ("pinhole", "rational", "fisheye")
MONO_FLAGS = {"pinhole": 0, "rational": cv2.CALIB_RATIONAL_MODEL}
FISHEYE_FLAGS = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
MIN_VIEWS = 6


@dataclass(frozen=True)
class StereoCalibration:
    """`K1`, `D1`, `K2`, `D2`: intrinsics of the left and right eye; `R`, `T` (3,3), (3,):
    `T_right_left` as OpenCV gives it; `E`, `F`; `rms_px` the stereo reprojection RMS;
    `mono_rms_px` (left, right); `views` the names used; `view_errors_px` (n, 2) their RMS per
    eye; `dropped` {name: reason} of the views left out."""

    model: str
    image_size: tuple[int, int]
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    E: np.ndarray
    F: np.ndarray
    rms_px: float
    mono_rms_px: tuple[float, float]
    views: tuple[str, ...] = ()
    view_errors_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    dropped: dict[str, str] = field(default_factory=dict)

    @classmethod
    def known(
        cls, model: str, image_size: tuple[int, int], K1: np.ndarray, D1: np.ndarray,
        K2: np.ndarray, D2: np.ndarray, R: np.ndarray, T: np.ndarray,
    ) -> StereoCalibration:  # fmt: skip
        """A calibration known rather than measured (the simulated rig's truth, a file without
        the derived matrices): ``E = [T]ₓ R`` and ``F = K2⁻ᵀ E K1⁻¹`` from the given intrinsics
        and extrinsics (mm), no reprojection error (NaN) and no views."""
        if model not in MODELS:
            raise CalibrationError(f"model {model!r}: must be one of {', '.join(MODELS)}")
        R = np.asarray(R, np.float64).reshape(3, 3)
        T = np.asarray(T, np.float64).reshape(3)
        K1 = np.asarray(K1, np.float64).reshape(3, 3)
        K2 = np.asarray(K2, np.float64).reshape(3, 3)
        tx, ty, tz = T
        E = np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]]) @ R
        F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
        nan = float("nan")
        return cls(model=model, image_size=(int(image_size[0]), int(image_size[1])), K1=K1,
                   D1=np.asarray(D1, np.float64).ravel(), K2=K2,
                   D2=np.asarray(D2, np.float64).ravel(), R=R, T=T, E=E, F=F, rms_px=nan,
                   mono_rms_px=(nan, nan))  # fmt: skip

    @property
    def T_right_left(self) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self.R, self.T.ravel()
        return pose

    @property
    def T_left_right(self) -> np.ndarray:
        return np.linalg.inv(self.T_right_left)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True)
class _Eye:
    K: np.ndarray
    D: np.ndarray
    rms: float


def _points(board: BoardConfig, detection: Detection) -> tuple[np.ndarray, np.ndarray]:
    return (
        board.object_points()[detection.ids].astype(np.float32),
        detection.corners_px.astype(np.float32),
    )


def _mono(
    model: str, objects: list[np.ndarray], images: list[np.ndarray], size: tuple[int, int]
) -> tuple[_Eye, np.ndarray]:
    """Calibrate one eye; returns it and the per-view RMS errors."""
    if model == "fisheye":
        obj = [o.reshape(-1, 1, 3).astype(np.float64) for o in objects]
        img = [i.reshape(-1, 1, 2).astype(np.float64) for i in images]
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            obj, img, size, None, None, flags=FISHEYE_FLAGS, criteria=CRITERIA
        )
        errors = []
        for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
            projected, _ = cv2.fisheye.projectPoints(o, r, t, K, D)
            errors.append(np.sqrt(np.mean(np.sum((projected - i) ** 2, axis=-1))))
        return _Eye(K, D.ravel(), float(rms)), np.asarray(errors)
    rms, K, D, _, _, _, _, errors = cv2.calibrateCameraExtended(
        objects, images, size, None, None, flags=MONO_FLAGS[model], criteria=CRITERIA
    )
    return _Eye(K, D.ravel(), float(rms)), errors.ravel()


def _stereo(
    model: str,
    objects: list[np.ndarray],
    lefts: list[np.ndarray],
    rights: list[np.ndarray],
    left: _Eye,
    right: _Eye,
    size: tuple[int, int],
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(rms, R, T, per-view errors (n, 2)) with both eyes' intrinsics fixed."""
    if model == "fisheye":
        obj = [o.reshape(-1, 1, 3).astype(np.float64) for o in objects]
        il = [i.reshape(-1, 1, 2).astype(np.float64) for i in lefts]
        ir = [i.reshape(-1, 1, 2).astype(np.float64) for i in rights]
        flags = cv2.fisheye.CALIB_FIX_INTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        # OpenCV 5.x returns 9 values (rvecs and tvecs of the left eye at the end)
        rms, _, _, _, _, R, T, rvecs, tvecs = cv2.fisheye.stereoCalibrate(
            obj, il, ir, left.K, left.D, right.K, right.D, size, flags=flags, criteria=CRITERIA
        )
        errors = []
        for o, a, b, r, t in zip(obj, il, ir, rvecs, tvecs, strict=True):
            pa, _ = cv2.fisheye.projectPoints(o, r, t, left.K, left.D)
            R_right = R @ cv2.Rodrigues(r)[0]
            t_right = R @ np.asarray(t).reshape(3) + T.reshape(3)
            pb, _ = cv2.fisheye.projectPoints(
                o, cv2.Rodrigues(R_right)[0], t_right, right.K, right.D
            )
            errors.append(
                [np.sqrt(np.mean(np.sum((p - q) ** 2, axis=-1))) for p, q in ((pa, a), (pb, b))]
            )
        return float(rms), R, T.reshape(3), np.asarray(errors)
    flags = cv2.CALIB_FIX_INTRINSIC | MONO_FLAGS[model]
    rms, _, _, _, _, R, T, _, _, _, _, errors = cv2.stereoCalibrateExtended(
        objects,
        lefts,
        rights,
        left.K,
        left.D,
        right.K,
        right.D,
        size,
        None,
        None,
        flags=flags,
        criteria=CRITERIA,
    )
    return float(rms), R, T.reshape(3), errors.reshape(-1, 2)


def _outliers(errors: np.ndarray, limit_px: float | None) -> np.ndarray:
    """Indices of views whose error is above `limit_px` (default: 3 × median, at least 0.5 px)."""
    worst = errors.reshape(len(errors), -1).max(axis=1)
    limit = limit_px if limit_px is not None else max(3.0 * float(np.median(worst)), 0.5)
    return np.flatnonzero(worst > limit)


def calibrate_stereo(
    views: list[StereoView],
    board: BoardConfig,
    image_size: tuple[int, int],
    model: str = "pinhole",
    max_view_error_px: float | None = None,
    min_views: int = MIN_VIEWS,
) -> StereoCalibration:
    """Calibrate from the usable `views`; views whose error exceeds `max_view_error_px`
    (default 3 × the median) are dropped, as are those where the eyes share too few corners."""
    if model not in MODELS:
        raise CalibrationError(f"unknown camera model {model!r}: use one of {MODELS}")
    dropped: dict[str, str] = {v.name: v.reason or "" for v in views if not v.usable}
    names: list[str] = []
    objects, lefts, rights = [], [], []
    for view in views:
        if not view.usable:
            continue
        assert isinstance(view.left, Detection) and isinstance(view.right, Detection)
        shared, a, b = np.intersect1d(view.left.ids, view.right.ids, return_indices=True)
        if len(shared) < 6:
            dropped[view.name] = f"the eyes share only {len(shared)} corners"
            continue
        objects.append(board.object_points()[shared].astype(np.float32))
        lefts.append(view.left.corners_px[a].astype(np.float32))
        rights.append(view.right.corners_px[b].astype(np.float32))
        names.append(view.name)

    def check_enough(stage: str) -> None:
        if len(names) < min_views:
            reasons = sorted({r for r in dropped.values()})[:3]
            raise CalibrationError(
                f"{stage}: only {len(names)} usable stereo views of the board, need at least "
                f"{min_views} ({len(views)} pairs given; rejections include: {reasons}); "
                "capture more views with the whole board in both eyes"
            )

    check_enough("stereo calibration")
    for _ in range(3):  # mono per eye, dropping outlier views, until none stands out
        left, left_errors = _mono(model, objects, lefts, image_size)
        right, right_errors = _mono(model, objects, rights, image_size)
        bad = _outliers(np.stack([left_errors, right_errors], axis=1), max_view_error_px)
        if len(bad) == 0:
            break
        for i in sorted(bad, reverse=True):
            dropped[names[i]] = (
                f"outlier: {max(left_errors[i], right_errors[i]):.2f} px in the mono calibration"
            )
            for items in (names, objects, lefts, rights):
                del items[i]
        check_enough("after dropping outlier views")
    for _ in range(3):
        rms, R, T, errors = _stereo(model, objects, lefts, rights, left, right, image_size)
        bad = _outliers(errors, max_view_error_px)
        if len(bad) == 0:
            break
        for i in sorted(bad, reverse=True):
            dropped[names[i]] = f"outlier: {errors[i].max():.2f} px in the stereo calibration"
            for items in (names, objects, lefts, rights):
                del items[i]
            errors = np.delete(errors, i, axis=0)
        check_enough("after dropping outlier stereo views")
    E, F = _essential(left.K, right.K, R, T)
    return StereoCalibration(
        model=model,
        image_size=tuple(image_size),
        K1=left.K,
        D1=left.D,
        K2=right.K,
        D2=right.D,
        R=R,
        T=T,
        E=E,
        F=F,
        rms_px=rms,
        mono_rms_px=(left.rms, right.rms),
        views=tuple(names),
        view_errors_px=np.asarray(errors),
        dropped=dropped,
    )


def _essential(K1: np.ndarray, K2: np.ndarray, R: np.ndarray, T: np.ndarray):
    t = T.ravel()
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return E, F / F[2, 2] if abs(F[2, 2]) > 1e-12 else F


def undistort_normalised(
    calibration: StereoCalibration, eye: str, pixels: np.ndarray
) -> np.ndarray:
    """Normalised undistorted coordinates (N, 2) of distorted pixels of `eye` (left/right)."""
    K, D = (calibration.K1, calibration.D1) if eye == "left" else (calibration.K2, calibration.D2)
    points = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    if calibration.model == "fisheye":
        out = cv2.fisheye.undistortPoints(points, K, D, criteria=CRITERIA)
    else:
        out = cv2.undistortPoints(points, K, D, criteria=CRITERIA)
    return out.reshape(-1, 2)


def epipolar_error_px(calibration: StereoCalibration, views: list[StereoView]) -> float:
    """RMS distance (px, symmetric) of each corner to its epipolar line in the other eye, in
    undistorted coordinates: how well the two eyes agree on where a point is."""
    distances = []
    for view in views:
        if not view.usable:
            continue
        assert isinstance(view.left, Detection) and isinstance(view.right, Detection)
        _, a, b = np.intersect1d(view.left.ids, view.right.ids, return_indices=True)
        if len(a) == 0:
            continue
        x1 = undistort_normalised(calibration, "left", view.left.corners_px[a])
        x2 = undistort_normalised(calibration, "right", view.right.corners_px[b])
        h1 = np.hstack([x1, np.ones((len(x1), 1))])
        h2 = np.hstack([x2, np.ones((len(x2), 1))])
        lines2 = h1 @ calibration.E.T  # epipolar lines in the right image
        lines1 = h2 @ calibration.E  # and in the left
        algebraic = np.sum(h2 * lines2, axis=1)
        d2 = np.abs(algebraic) / np.hypot(lines2[:, 0], lines2[:, 1]) * calibration.K2[0, 0]
        d1 = np.abs(algebraic) / np.hypot(lines1[:, 0], lines1[:, 1]) * calibration.K1[0, 0]
        distances.append(np.concatenate([d1, d2]))
    if not distances:
        return float("nan")
    return float(np.sqrt(np.mean(np.concatenate(distances) ** 2)))
