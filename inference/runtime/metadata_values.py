"""The values of a model's metadata checked before use: types, shapes and ranges.

`inference.runtime.contract` says which keys a model has; this module says what each may hold,
so that a model whose camera, motion or classes are wrong is refused at load, with the key, the
field and the value, instead of failing later in the middle of a run. Checked per kind:

- every model: ``profile`` a non-empty string; ``training.run_id`` a non-empty string,
  ``training.epoch`` and ``training.step`` integers >= 0, ``training.data`` a list of
  ``{"name": str, "sha256": 64 hex digits}`` (the sessions trained on);
- depth, ``camera``: ``K`` a 3×3 of finite numbers with ``fx, fy > 0``, the principal point
  inside the 256×256 image and a last row ``[0, 0, 1]``; ``focal_px`` > 0 and equal to ``fx``;
  ``baseline_mm`` > 0; ``metric`` a boolean; ``disparity_range_px`` ``[d_min, d_max]`` with
  0 < d_min < d_max; ``depth_range_mm`` ``[near, far]`` equal to ``f·B / d_max, f·B / d_min``
  (what the graph's depth output spans, which the runtime's validity mask relies on);
  ``eyes``, where present, 1 or 2;
- pose, ``motion``: ``convention`` a string; ``stride_frames`` an integer >= 1 (the frames
  between the images of the training pairs, `FrameNets.pose_stride_frames`); ``input_scale``
  in (0, 1];
- seg, ``classes``: the project's class table (`hw.classes`) in id order, same ids and names
  (the classes fusion accumulates), each ``colour_bgr`` three integers 0–255; ``flip_average``
  and ``flip_vertical``, where present, booleans (``flip_vertical`` only with ``flip_average``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from hw.classes import CLASS_NAMES
from inference.runtime.contract import SIZE, MetadataError, ModelInfo

# Relative agreement asked of values the exporter derives from one another (float32 rounding).
DERIVED_TOLERANCE = 1e-5
_SHA256 = re.compile(r"[0-9a-f]{64}")


def check_values(info: ModelInfo) -> None:
    """Raise `MetadataError` naming the key, field and value when `info` breaks a rule of the
    module docstring."""
    _text(info["profile"], "profile")
    _check_training(info["training"])
    {"depth": _check_camera, "pose": _check_motion, "seg": _check_seg}[info.net](info)


def _check_training(training: Any) -> None:
    _mapping(training, "training")
    _text(_field(training, "run_id", "training"), "training.run_id")
    for name in ("epoch", "step"):
        _integer(_field(training, name, "training"), f"training.{name}", least=0)
    data = _field(training, "data", "training")
    if not isinstance(data, list):
        _refuse("training.data", "a list of sessions", data)
    for i, session in enumerate(data):
        where = f"training.data[{i}]"
        _mapping(session, where)
        _text(_field(session, "name", where), f"{where}.name")
        digest = _field(session, "sha256", where)
        if not (isinstance(digest, str) and _SHA256.fullmatch(digest)):
            _refuse(f"{where}.sha256", "64 lower-case hex digits", digest)


def _check_camera(info: ModelInfo) -> None:
    camera = info["camera"]
    _mapping(camera, "camera")
    K = _field(camera, "K", "camera")
    if not (isinstance(K, list) and len(K) == 3
            and all(isinstance(r, list) and len(r) == 3 for r in K)):  # fmt: skip
        _refuse("camera.K", "a 3×3 list of numbers", K)
    for r, row in enumerate(K):
        for c, value in enumerate(row):
            _number(value, f"camera.K[{r}][{c}]")
    fx, fy, cx, cy = K[0][0], K[1][1], K[0][2], K[1][2]
    if fx <= 0 or fy <= 0:
        _refuse("camera.K", "fx and fy > 0", K)
    if not (0 < cx < SIZE and 0 < cy < SIZE):
        _refuse("camera.K", f"a principal point inside the {SIZE}×{SIZE} image", K)
    if K[2] != [0, 0, 1]:
        _refuse("camera.K", "a last row [0, 0, 1]", K)
    focal_px = _number(_field(camera, "focal_px", "camera"), "camera.focal_px", positive=True)
    if not math.isclose(focal_px, fx, rel_tol=DERIVED_TOLERANCE):
        _refuse("camera.focal_px", f"K's fx {fx}", focal_px)
    baseline_mm = _number(_field(camera, "baseline_mm", "camera"), "camera.baseline_mm",
                          positive=True)  # fmt: skip
    if not isinstance(_field(camera, "metric", "camera"), bool):
        _refuse("camera.metric", "true or false", camera["metric"])
    d_min, d_max = _increasing(_field(camera, "disparity_range_px", "camera"),
                               "camera.disparity_range_px")  # fmt: skip
    near, far = _increasing(_field(camera, "depth_range_mm", "camera"), "camera.depth_range_mm")
    fb = focal_px * baseline_mm
    if not (math.isclose(near, fb / d_max, rel_tol=DERIVED_TOLERANCE)
            and math.isclose(far, fb / d_min, rel_tol=DERIVED_TOLERANCE)):  # fmt: skip
        _refuse("camera.depth_range_mm",
                f"focal_px · baseline_mm / disparity_range_px = [{fb / d_max:.6g}, "
                f"{fb / d_min:.6g}]", [near, far])  # fmt: skip
    eyes = camera.get("eyes", 1)
    if isinstance(eyes, bool) or eyes not in (1, 2):
        _refuse("camera.eyes", "1 (the left image in) or 2 (left and right)", eyes)


def _check_motion(info: ModelInfo) -> None:
    motion = info["motion"]
    _mapping(motion, "motion")
    _text(_field(motion, "convention", "motion"), "motion.convention")
    _integer(_field(motion, "stride_frames", "motion"), "motion.stride_frames", least=1)
    scale = _number(_field(motion, "input_scale", "motion"), "motion.input_scale", positive=True)
    if scale > 1:
        _refuse("motion.input_scale", "a number in (0, 1]", scale)


def _check_classes(info: ModelInfo) -> None:
    classes = info["classes"]
    if not isinstance(classes, list) or len(classes) != len(CLASS_NAMES):
        _refuse("classes", f"a list of the {len(CLASS_NAMES)} classes {list(CLASS_NAMES)}",
                classes)  # fmt: skip
    for i, entry in enumerate(classes):
        where = f"classes[{i}]"
        _mapping(entry, where)
        got = (_field(entry, "id", where), _field(entry, "name", where))
        if got != (i, CLASS_NAMES[i]):
            _refuse(where, f"id {i} named {CLASS_NAMES[i]!r} (the classes fusion uses)", entry)
        colour = _field(entry, "colour_bgr", where)
        if not (isinstance(colour, list) and len(colour) == 3
                and all(_is_int(v) and 0 <= v <= 255 for v in colour)):  # fmt: skip
            _refuse(f"{where}.colour_bgr", "three integers 0-255", colour)


def _check_seg(info: ModelInfo) -> None:
    _check_classes(info)
    flips = {k: info.values.get(k, False) for k in ("flip_average", "flip_vertical")}
    for key, value in flips.items():
        if not isinstance(value, bool):
            _refuse(key, "true or false", value)
    if flips["flip_vertical"] and not flips["flip_average"]:
        _refuse("flip_vertical", "false where flip_average is false", True)


# -- field checks -----------------------------------------------------------------------------
def _refuse(where: str, wanted: str, got: Any) -> None:
    raise MetadataError(f"metadata {where}: expected {wanted}, got {_shown(got)}")


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def _field(mapping: Mapping[str, Any], name: str, where: str) -> Any:
    if name not in mapping:
        raise MetadataError(f"metadata {where}: no field {name!r} (has {sorted(mapping)})")
    return mapping[name]


def _mapping(value: Any, where: str) -> None:
    if not isinstance(value, dict):
        _refuse(where, "an object", value)


def _text(value: Any, where: str) -> str:
    if not (isinstance(value, str) and value.strip()):
        _refuse(where, "a non-empty string", value)
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _integer(value: Any, where: str, *, least: int) -> int:
    if not (_is_int(value) and value >= least):
        _refuse(where, f"an integer >= {least}", value)
    return value


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and value <= 0):
        _refuse(where, "a finite number > 0" if positive else "a finite number", value)
    return float(value)


def _increasing(value: Any, where: str) -> tuple[float, float]:
    if not (isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2):
        _refuse(where, "[low, high]", value)
    low, high = (_number(v, where, positive=True) for v in value)
    if not low < high:
        _refuse(where, "[low, high] with 0 < low < high", value)
    return low, high
