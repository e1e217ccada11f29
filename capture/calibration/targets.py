"""Calibration boards: a small config file, the board's corner points, and a true-scale print.

A board config is a TOML (or OpenCV-YAML) file with one ``[board]`` table::

    [board]                         [board]
    kind = "checkerboard"           kind = "charuco"
    inner_cols = 9                  squares_x = 8
    inner_rows = 6                  squares_y = 6
    square_mm = 1.5                 square_mm = 2.0
                                    marker_mm = 1.5
                                    dictionary = "DICT_4X4_50"

Unknown keys are rejected. The board frame is the one `hw.sim.targets` renders in (x right, y
down the print, mm): a checkerboard's corners are row-major with the first inner corner (at the
top-left black square) at the origin; a ChArUco board's are OpenCV's
``board.getChessboardCorners()``, so detected ids index them directly. A checkerboard needs one
even and one odd square count (inner_cols + inner_rows odd), or its orientation is ambiguous
under a half turn and the two eyes could number the corners differently.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomllib

from capture.errors import CalibrationError

KINDS = ("checkerboard", "charuco")
_KEYS = {
    "checkerboard": {"kind", "inner_cols", "inner_rows", "square_mm"},
    "charuco": {"kind", "squares_x", "squares_y", "square_mm", "marker_mm", "dictionary"},
}
EXAMPLE_DIR = Path(__file__).with_name("boards")


@dataclass(frozen=True)
class BoardConfig:
    """A printed board. Checkerboard: `inner_cols` × `inner_rows` inner corners. ChArUco:
    `squares_x` × `squares_y` squares with `marker_mm` markers from `dictionary` (the name of an
    OpenCV predefined dictionary). Lengths in mm."""

    kind: str
    square_mm: float
    inner_cols: int = 0
    inner_rows: int = 0
    squares_x: int = 0
    squares_y: int = 0
    marker_mm: float = 0.0
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        def bad(field: str, wanted: str) -> CalibrationError:
            return CalibrationError(f"board {field} must be {wanted}, got {getattr(self, field)!r}")

        if self.kind not in KINDS:
            raise bad("kind", f"one of {KINDS}")
        if not self.square_mm > 0:
            raise bad("square_mm", "> 0")
        if self.kind == "checkerboard":
            for name in ("inner_cols", "inner_rows"):
                if getattr(self, name) < 2:
                    raise bad(name, ">= 2")
            if (self.inner_cols + self.inner_rows) % 2 == 0:
                raise CalibrationError(
                    f"board {self.inner_cols}×{self.inner_rows} inner corners is symmetric under "
                    "a half turn (its corner order is ambiguous): make one count even and the "
                    "other odd, e.g. 9×6"
                )
        else:
            for name in ("squares_x", "squares_y"):
                if getattr(self, name) < 3:
                    raise bad(name, ">= 3")
            if not 0 < self.marker_mm < self.square_mm:
                raise bad("marker_mm", f"in (0, square_mm = {self.square_mm})")
            if not hasattr(cv2.aruco, self.dictionary):
                raise bad("dictionary", "an OpenCV predefined dictionary such as DICT_4X4_50")

    # ------------------------------------------------------------------ geometry

    @property
    def n_corners(self) -> int:
        if self.kind == "checkerboard":
            return self.inner_cols * self.inner_rows
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Checkerboard (inner_cols, inner_rows), as `cv2.findChessboardCornersSB` takes it."""
        return self.inner_cols, self.inner_rows

    @property
    def squares(self) -> tuple[int, int]:
        """Number of squares across and down."""
        if self.kind == "checkerboard":
            return self.inner_cols + 1, self.inner_rows + 1
        return self.squares_x, self.squares_y

    def object_points(self) -> np.ndarray:
        """Every corner in the board frame, (N, 3) float64 mm, indexed by corner id."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=np.float64)
        jj, ii = np.mgrid[0 : self.inner_rows, 0 : self.inner_cols]
        return np.stack([ii.ravel(), jj.ravel(), np.zeros(ii.size)], axis=1) * self.square_mm

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_mm, self.marker_mm, dictionary
        )

    def sim_target(self, px_per_mm: int = 40) -> Any:
        """The same board as a `hw.sim.targets` target, for rendering simulated views."""
        from hw.sim.targets import CharucoTarget, CheckerboardTarget

        if self.kind == "checkerboard":
            return CheckerboardTarget(self.inner_cols, self.inner_rows, self.square_mm, px_per_mm)
        return CharucoTarget(
            self.squares_x,
            self.squares_y,
            self.square_mm,
            self.marker_mm,
            getattr(cv2.aruco, self.dictionary),
            px_per_mm,
        )

    def describe(self) -> str:
        if self.kind == "checkerboard":
            return (
                f"checkerboard {self.inner_cols}×{self.inner_rows} inner corners, "
                f"{self.square_mm:g} mm squares"
            )
        return (
            f"ChArUco {self.squares_x}×{self.squares_y} squares, {self.square_mm:g} mm squares, "
            f"{self.marker_mm:g} mm markers, {self.dictionary}"
        )

    def as_dict(self) -> dict[str, Any]:
        keys = _KEYS[self.kind]
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name in keys}


def load_board(path: str | Path) -> BoardConfig:
    """Read a board config (``.toml``, or ``.yaml``/``.yml`` as OpenCV FileStorage reads it)."""
    path = Path(path)
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            table = _read_yaml_table(path)
        else:
            with path.open("rb") as handle:
                table = tomllib.load(handle).get("board")
    except OSError as error:
        raise CalibrationError(
            f"{path}: cannot read the board config ({error.strerror})"
        ) from error
    except tomllib.TOMLDecodeError as error:
        raise CalibrationError(f"{path}: not valid TOML ({error})") from error
    if not isinstance(table, dict):
        raise CalibrationError(f"{path}: needs a [board] table (see {EXAMPLE_DIR})")
    kind = table.get("kind")
    if kind not in KINDS:
        raise CalibrationError(f"{path}: board kind must be one of {KINDS}, got {kind!r}")
    unknown = sorted(set(table) - _KEYS[kind])
    missing = sorted(_KEYS[kind] - set(table) - {"dictionary"})
    if unknown or missing:
        raise CalibrationError(
            f"{path}: {kind} board has unknown keys {unknown} / missing keys {missing}; "
            f"it takes {sorted(_KEYS[kind])}"
        )
    try:
        return BoardConfig(**table)
    except CalibrationError as error:
        raise CalibrationError(f"{path}: {error}") from error
    except TypeError as error:
        raise CalibrationError(f"{path}: {error}") from error


def _read_yaml_table(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        raise CalibrationError(f"{path}: cannot read the board config (no such file)")
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        node = storage.getNode("board")
        if node.empty() or not node.isMap():
            return None
        table: dict[str, Any] = {}
        for key in node.keys():  # noqa: SIM118 (a FileNode, not a dict)
            value = node.getNode(key)
            if value.isString():
                table[key] = value.string()
            elif value.isInt():
                table[key] = int(value.real())
            else:
                table[key] = float(value.real())
        return table
    finally:
        storage.release()


# ---------------------------------------------------------------------- printing


def board_image(board: BoardConfig, dpi: float = 600.0, caption: bool = True) -> np.ndarray:
    """The board at true scale for a printer at `dpi`: a grey uint8 image whose pixels are
    25.4 / dpi mm, with a white margin of one square, and (with `caption`) a strip below with
    the description and a 10 mm ruler to check the print with."""
    if dpi <= 0:
        raise CalibrationError(f"dpi must be > 0, got {dpi}")
    px_per_mm = dpi / 25.4
    cols, rows = board.squares
    size_mm = ((cols + 2) * board.square_mm, (rows + 2) * board.square_mm)
    out_size = (round(size_mm[0] * px_per_mm), round(size_mm[1] * px_per_mm))
    # draw with integer pixels per square, at least 8× finer than the output, then area-resample
    fine = max(8 * int(np.ceil(board.square_mm * px_per_mm)), 64)
    if board.kind == "checkerboard":
        pattern = (np.indices((rows, cols)).sum(axis=0) % 2 == 1).astype(np.uint8) * 255
        pattern = np.kron(pattern, np.ones((fine, fine), np.uint8))
        image = cv2.copyMakeBorder(pattern, *[fine] * 4, cv2.BORDER_CONSTANT, value=255)
    else:
        image = board.charuco_board().generateImage(
            ((cols + 2) * fine, (rows + 2) * fine), marginSize=fine, borderBits=1
        )
    image = cv2.resize(image, out_size, interpolation=cv2.INTER_AREA)
    if not caption:
        return image
    strip_h = max(round(8 * px_per_mm), 60)
    strip = np.full((strip_h, image.shape[1]), 255, np.uint8)
    ruler = round(10 * px_per_mm)
    x0, y0 = round(board.square_mm * px_per_mm), round(strip_h * 0.15)
    thick = max(round(0.4 * px_per_mm), 1)
    cv2.rectangle(strip, (x0, y0), (x0 + ruler, y0 + thick), 0, -1)
    for tick in range(11):
        x = x0 + round(tick * px_per_mm)
        cv2.line(strip, (x, y0), (x, y0 + 3 * thick), 0, max(thick // 3, 1))
    lines = (board.describe().replace("×", "x"), f"print at {dpi:g} dpi, 100% scale; bar = 10 mm")
    room = image.shape[1] - 2 * x0
    for k, text in enumerate(lines):
        scale = strip_h / 180.0
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        scale *= min(1.0, room / max(w, 1))
        cv2.putText(
            strip,
            text,
            (x0, round(strip_h * (0.62 + 0.3 * k))),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            0,
            max(round(scale * 1.5), 1),
            cv2.LINE_AA,
        )
    return np.vstack([image, strip])


def write_pdf(path: Path, image: np.ndarray, dpi: float) -> None:
    """Write a one-page PDF whose page is exactly the image's physical size at `dpi` (points
    = 1/72 inch), the grey image embedded losslessly (Flate), so it prints at true scale."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise CalibrationError(f"{path}: the board image must be grey uint8")
    height, width = image.shape
    page_w, page_h = width / dpi * 72.0, height / dpi * 72.0
    pixels = zlib.compress(np.ascontiguousarray(image).tobytes())
    content = f"q {page_w:.4f} 0 0 {page_h:.4f} 0 0 cm /Im0 Do Q".encode()
    objects = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {page_w:.4f} {page_h:.4f}] "
        "/Resources << /XObject << /Im0 4 0 R >> >> /Contents 5 0 R >>".encode(),
        f"<< /Type /XObject /Subtype /Image /Width {width} /Height {height} /ColorSpace "
        f"/DeviceGray /BitsPerComponent 8 /Filter /FlateDecode /Length {len(pixels)} >>\n"
        "stream\n".encode()
        + pixels
        + b"\nendstream",
        f"<< /Length {len(content)} >>\nstream\n".encode() + content + b"\nendstream",
    ]
    out = bytearray(b"%PDF-1.4\n")
    offsets = []
    for number, body in enumerate(objects, start=1):
        offsets.append(len(out))
        out += f"{number} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode()
    out += b"".join(f"{offset:010d} 00000 n \n".encode() for offset in offsets)
    out += (
        f"trailer\n<< /Size {len(objects) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
    )
    path.write_bytes(bytes(out))


def write_png_with_dpi(path: Path, image: np.ndarray, dpi: float) -> None:
    """Write a PNG carrying a pHYs chunk, so that print dialogs default to true scale."""
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise CalibrationError(f"{path}: PNG encoding failed")
    data = encoded.tobytes()
    px_per_m = round(dpi / 0.0254)
    body = b"pHYs" + struct.pack(">IIB", px_per_m, px_per_m, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_of_ihdr = 8 + 4 + 4 + 13 + 4
    path.write_bytes(data[:end_of_ihdr] + chunk + data[end_of_ihdr:])
