"""The class table has one owner, `hw.classes`, below every layer that labels or colours."""

from __future__ import annotations

import re

import numpy as np
import pytest

from hw.classes import CLASS_COLOURS_BGR, CLASS_NAMES, N_CLASSES, class_records
from tests.source_scan import PACKAGES, modules_matching


def test_the_table_is_the_papers_and_cannot_be_changed_in_place() -> None:
    assert CLASS_NAMES == ("background", "cartilage", "meniscus", "ACL", "other")
    assert CLASS_COLOURS_BGR.shape == (N_CLASSES, 3) and CLASS_COLOURS_BGR.dtype == np.uint8
    with pytest.raises(ValueError, match="read-only"):
        CLASS_COLOURS_BGR[1, 1] = 0
    records = class_records()
    assert [r["id"] for r in records] == list(range(N_CLASSES))
    assert records[2] == {"id": 2, "name": "meniscus", "colour_bgr": [0, 0, 220]}


def test_no_other_module_defines_class_names_or_colours() -> None:
    definition = re.compile(r"^\s*(CLASS_NAMES|CLASS_COLOU?RS\w*)\s*=", re.MULTILINE)
    assert modules_matching(definition, (*PACKAGES, "bench", "examples")) == ["hw/classes.py"]


def test_no_other_module_defines_the_class_count() -> None:
    definition = re.compile(r"^\s*N_CLASSES\s*(?::[^=\n]*)?=", re.MULTILINE)
    assert modules_matching(definition, (*PACKAGES, "bench", "examples")) == ["hw/classes.py"]
