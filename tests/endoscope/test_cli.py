"""`arthromap camera ...` through the real dispatcher."""

from __future__ import annotations

import cv2
import numpy as np

from arthromap.cli import main


def test_preview_of_the_simulator_writes_a_side_by_side_png(tmp_path, capsys):
    out = tmp_path / "preview.png"
    assert main(["camera", "preview", "--sim", "--look", "printed", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (384 + 44, 768, 3)
    band = image[384:]
    assert band.max() == 255 and np.count_nonzero(band) > 500  # the text is drawn
    assert not np.array_equal(image[:384, :384], image[:384, 384:])  # two different eyes
    printed = capsys.readouterr().out
    assert "sequence 0" in printed and "t_device_ns" in printed


def test_preview_of_a_missing_device_fails_naming_it(tmp_path, capsys):
    out = tmp_path / "p.png"
    code = main(["camera", "preview", "--device", str(tmp_path / "video7"), "--out", str(out)])
    assert code == 1 and not out.exists()
    assert f"{tmp_path / 'video7'}: cannot open" in capsys.readouterr().err


def test_list_says_clearly_when_there_are_no_devices(tmp_path, capsys):
    assert main(["camera", "list", "--pattern", str(tmp_path / "video*")]) == 0
    assert "no V4L2 devices found" in capsys.readouterr().out


def test_camera_without_a_subcommand_prints_help(capsys):
    assert main(["camera"]) == 2
    assert "preview" in capsys.readouterr().err
