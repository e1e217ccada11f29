"""Model metadata values checked at load (`inference.runtime.metadata_values`): a model whose
camera, motion, classes or training record is malformed is refused with a `ModelError` naming
the file, the field and the value; a depth model without metric scale never feeds fusion; the
rig check covers the principal point as well as the focal lengths and the baseline."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import onnx
import pytest

from inference.runtime.errors import CalibrationMismatchError, ModelError
from inference.runtime.frame_nets import FrameNets
from inference.runtime.models import check_rig, load_net
from tests.export.conftest import BASELINE_MM, K


def with_value(source: Path, target: Path, key: str, edit: Callable[[Any], Any]) -> Path:
    """A copy of the model `source` whose metadata `key` is ``edit(decoded value)``."""
    model = onnx.load(str(source))
    for prop in model.metadata_props:
        if prop.key == key:
            prop.value = json.dumps(edit(json.loads(prop.value)))
    onnx.save(model, str(target))
    return target


def setting(field: str, value: Any) -> Callable[[dict], dict]:
    return lambda d: {**d, field: value}


def dropping(field: str) -> Callable[[dict], dict]:
    return lambda d: {k: v for k, v in d.items() if k != field}


def swapped_names(classes: list[dict]) -> list[dict]:
    out = [dict(c) for c in classes]
    out[1]["name"], out[2]["name"] = out[2]["name"], out[1]["name"]
    return out


# fmt: off
CASES = {
    # the case: reached FrameNets and ended `arthromap live` with a KeyError
    "camera metric only": ("depth", "camera", lambda d: {"metric": False}, r"camera: no field 'K'"),
    "K not 3x3": ("depth", "camera", setting("K", [[1.0, 0.0], [0.0, 1.0]]), r"camera\.K: .*3×3"),
    "K text": ("depth", "camera", lambda d: {**d, "K": [["f", 0, 1], [0, 1, 1], [0, 0, 1]]},
               r"camera\.K\[0\]\[0\]: expected a finite number, got 'f'"),
    "principal point outside": (
        "depth", "camera", lambda d: {**d, "K": [[*d["K"][0][:2], 300.0], d["K"][1], d["K"][2]]},
        r"camera\.K: expected a principal point inside",
    ),
    "focal not fx": ("depth", "camera", setting("focal_px", 100.0), r"camera\.focal_px: .*fx"),
    "negative baseline": ("depth", "camera", setting("baseline_mm", -1.52),
                          r"camera\.baseline_mm: expected a finite number > 0, got -1\.52"),
    "metric text": ("depth", "camera", setting("metric", "yes"), r"camera\.metric: .*'yes'"),
    "no metric": ("depth", "camera", dropping("metric"), r"camera: no field 'metric'"),
    "disparity range reversed": ("depth", "camera", setting("disparity_range_px", [80, 1]),
                                 r"camera\.disparity_range_px: .*0 < low < high"),
    "depth range off": ("depth", "camera", lambda d: {**d, "depth_range_mm": [1.0, 400.0]},
                        r"camera\.depth_range_mm: expected focal_px · baseline_mm"),
    "eyes three": ("depth", "camera", setting("eyes", 3),
                   r"camera\.eyes: expected 1 \(the left image in\) or 2 .*, got 3"),
    "eyes bool": ("depth", "camera", setting("eyes", True), r"camera\.eyes: .*got True"),
    "stride zero": ("pose", "motion", setting("stride_frames", 0),
                    r"motion\.stride_frames: expected an integer >= 1, got 0"),
    "stride text": ("pose", "motion", setting("stride_frames", "3"),
                    r"motion\.stride_frames: expected an integer >= 1, got '3'"),
    "stride bool": ("pose", "motion", setting("stride_frames", True),
                    r"motion\.stride_frames: expected an integer >= 1, got True"),
    "input scale": ("pose", "motion", setting("input_scale", 2.0), r"motion\.input_scale"),
    "classes swapped": ("seg", "classes", swapped_names,
                        r"classes\[1\]: expected id 1 named 'cartilage' \(the classes fusion"),
    "classes short": ("seg", "classes", lambda c: c[:4], r"classes: expected a list of the 5"),
    "colour": ("seg", "classes", lambda c: [*c[:4], {**c[4], "colour_bgr": [0, 0, 256]}],
               r"classes\[4\]\.colour_bgr: expected three integers 0-255"),
    "flip average text": ("seg", "flip_average", lambda v: "yes",
                          r"flip_average: expected true or false, got 'yes'"),
    "flip vertical alone": ("seg", "flip_vertical", lambda v: True,
                            r"flip_vertical: expected false where flip_average is false"),
    "run id": ("depth", "training", setting("run_id", ""), r"training\.run_id: .*non-empty"),
    "digest": ("seg", "training", setting("data", [{"name": "c1", "sha256": "abc"}]),
               r"training\.data\[0\]\.sha256: expected 64 lower-case hex digits, got 'abc'"),
    "epoch": ("pose", "training", setting("epoch", -1), r"training\.epoch: .*>= 0, got -1"),
    "profile": ("seg", "profile", lambda p: 5, r"profile: expected a non-empty string, got 5"),
}
# fmt: on


@pytest.mark.parametrize(("kind", "key", "edit", "message"), CASES.values(), ids=CASES.keys())
def test_refuses_malformed_metadata_values_naming_file_and_field(
    exported, tmp_path, kind, key, edit, message
) -> None:
    bad = with_value(getattr(exported, kind), tmp_path / f"bad_{kind}.onnx", key, edit)
    with pytest.raises(ModelError, match=message) as caught:
        load_net(bad, kind, threads=1)
    assert str(caught.value).startswith(f"{bad}: metadata ")


def test_a_depth_model_without_metric_scale_does_not_feed_fusion(exported, tmp_path) -> None:
    scaleless = with_value(exported.depth, tmp_path / "mono.onnx", "camera",
                           setting("metric", False))  # fmt: skip
    assert load_net(scaleless, "depth", threads=1).info["camera"]["metric"] is False
    with pytest.raises(ModelError, match=r"camera\.metric is false") as caught:
        FrameNets.load(scaleless, exported.seg, exported.pose, threads=1)
    assert str(caught.value).startswith(f"{scaleless}: ")


@pytest.mark.parametrize(
    ("axis", "shift_px", "what"),
    [(0, 2.0, "principal point cx"), (1, -2.0, "principal point cy")],
)
def test_refuses_a_depth_model_whose_principal_point_is_not_the_rigs(
    exported, axis, shift_px, what
) -> None:
    """The tolerance is 1 % of f = 1.22 px here: 2 px is refused, 1 px is not."""
    net = load_net(exported.depth, "depth", threads=1)
    K_rig = K.copy()
    K_rig[axis, 2] += shift_px
    with pytest.raises(CalibrationMismatchError, match=what) as caught:
        check_rig(net, K_rig, BASELINE_MM)
    assert str(caught.value).startswith(f"{exported.depth}: ")
    K_rig[axis, 2] -= shift_px / 2
    check_rig(net, K_rig, BASELINE_MM)


def test_refuses_a_depth_model_whose_fy_is_not_the_rigs(exported) -> None:
    net = load_net(exported.depth, "depth", threads=1)
    K_rig = K.copy()
    K_rig[1, 1] *= 1.02
    with pytest.raises(CalibrationMismatchError, match="focal length fy"):
        check_rig(net, K_rig, BASELINE_MM)
