"""The tissue classes of every label map in arthromap: ids, names and the paper's colours.

The one table of the project (`docs/conventions.md`). It sits in `hw`, the lowest layer, because the
simulator (`hw.sim.phantom`) labels its knee with it; capture, the networks, the ONNX export
and runtime, fusion and the outputs all read it from here. numpy only.

==  ==========  ==================  =========================
id  name        what                colour (paper)
==  ==========  ==================  =========================
0   background  no tissue           black
1   cartilage   femur and tibia     green
2   meniscus    both menisci        red
3   ACL         the cruciate        blue
4   other       fat, PCL, capsule   cyan
==  ==========  ==================  =========================
"""

from __future__ import annotations

from typing import Any

import numpy as np

BACKGROUND, CARTILAGE, MENISCUS, ACL, OTHER = 0, 1, 2, 3, 4
CLASS_NAMES = ("background", "cartilage", "meniscus", "ACL", "other")
N_CLASSES = len(CLASS_NAMES)
# The paper's label colours, uint8 BGR (OpenCV's order), one row per class id; read-only.
CLASS_COLOURS_BGR = np.array(
    [[0, 0, 0], [0, 200, 0], [0, 0, 220], [230, 60, 0], [230, 230, 0]], dtype=np.uint8
)
CLASS_COLOURS_BGR.setflags(write=False)


def class_records() -> list[dict[str, Any]]:
    """The table as JSON-ready records ``{"id", "name", "colour_bgr"}``, in id order (what a
    segmentation model's ``classes`` metadata holds)."""
    return [
        {"id": i, "name": name, "colour_bgr": [int(c) for c in CLASS_COLOURS_BGR[i]]}
        for i, name in enumerate(CLASS_NAMES)
    ]
