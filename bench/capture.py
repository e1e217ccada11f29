"""Capture bench: one JSON line with `write_fps` (384×384 stereo frames/s the recorder sustains,
as fast as possible), `realtime_factor` (write_fps / 25) and `dropped_at_25fps` (frames a
25 fps camera source lost because the recorder fell behind, over a paced session with 40 Hz
tracker samples; must be 0). `mjpg_write_fps` and `mjpg_realtime_factor`: the same fast
run with frames as two MJPG devices give them (each eye's JPEG kept as sent, no encoding).
`stored_uncompressed`, `paced_stored_uncompressed`: frames of the fast and the paced run the
recorder PNG-stored without compression because its writers were behind
(`RecorderConfig.store_behind_frames`, `--store-behind N`; 0 turns it off).

    python bench/capture.py [--seconds 60] [--fast-frames 300] [--no-fsync] [--store-behind N]
                            [--dir DIR]

Frames are smooth procedural textures (PNG compresses them like endoscope images, not like
noise); the paced session goes through a real `StereoSource` (bounded queue, drop-oldest).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture.session import RecorderConfig, SessionRecorder
from hw.endoscope.source import StereoFrame, StereoSource
from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample


def textures(n: int = 16, size: int = 384) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    out = []
    for i in range(n):
        f = rng.uniform(0.02, 0.2, 6)
        img = np.stack([110 + 50 * np.sin(xx * f[c] + yy * f[c + 3] + i) for c in range(3)], -1)
        img += rng.normal(0, 3, img.shape)  # sensor noise
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def stereo(images: list[np.ndarray], k: int, t_ns: int, dropped: int = 0,
           jpegs: list[bytes] | None = None) -> StereoFrame:  # fmt: skip
    a, b = k % len(images), (k + 1) % len(images)
    return StereoFrame(images[a], images[b], t_ns=t_ns, t_device_ns=t_ns, sequence=k,
                       dropped_before=dropped,
                       encoded=None if jpegs is None else (jpegs[a], jpegs[b]))  # fmt: skip


def as_mjpg(images: list[np.ndarray]) -> list[bytes]:
    """Each image as a UVC camera's MJPG payload (quality 95, as `FakeV4L2` sends it)."""
    return [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for im in images]


def sample(j: int, t_ns: int) -> ToolSample:
    return ToolSample(10, t_ns, j, HandleStatus.VALID, 1, 0, (0.0, 0.0, 0.0, 1.0),
                      (1.0, 2.0, 3.0), 0.1)  # fmt: skip


class PacedSource(StereoSource):
    """A synthetic 25 fps camera on the clock (queue of 4, drop-oldest, as a real source)."""

    def __init__(self, images: list[np.ndarray], n: int, fps: float = 25.0) -> None:
        super().__init__(queue_size=4, name="paced")
        self.images, self.n, self.period_ns = images, n, round(1e9 / fps)
        self.k = 0
        self.t0 = 0

    def _open(self) -> None:
        self.t0 = time.monotonic_ns()

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        if self.k >= self.n:
            return None
        due = self.t0 + self.k * self.period_ns
        wait = (due - time.monotonic_ns()) / 1e9
        if wait > 0 and stop.wait(wait):
            return None
        frame = stereo(self.images, self.k, due)
        self.k += 1
        return frame


def fast(out: Path, images: list[np.ndarray], n: int, config: RecorderConfig,
         jpegs: list[bytes] | None = None) -> tuple[float, int]:  # fmt: skip
    """Frames written per second as fast as the recorder takes them, and how many of them it
    stored uncompressed."""
    T = np.eye(4)
    start = time.perf_counter()
    with SessionRecorder(out, np.eye(4), config=config) as rec:
        for k in range(n):
            rec.add_frame(stereo(images, k, k * 40_000_000, jpegs=jpegs), None, T)
    manifest = rec.close()
    return n / (time.perf_counter() - start), manifest.image.get("stored_uncompressed", 0)


def paced(out: Path, images: list[np.ndarray], seconds: float, config: RecorderConfig) -> dict:
    n = round(seconds * 25)
    source = PacedSource(images, n)
    stop = threading.Event()
    with SessionRecorder(out, np.eye(4), config=config) as rec:

        def tracker() -> None:
            t0, j = time.monotonic_ns(), 0
            while not stop.wait(max(0.0, (t0 + j * 25_000_000 - time.monotonic_ns()) / 1e9)):
                rec.add_sample(sample(j, time.monotonic_ns()))
                j += 1

        thread = threading.Thread(target=tracker)
        with source:
            thread.start()
            max_queue = 0
            try:
                for frame in source:
                    rec.add_frame(frame, None, np.eye(4))
                    max_queue = max(max_queue, rec.status().queue_depth)
            finally:
                stop.set()
                thread.join()
        manifest = rec.close()
    return {"dropped_at_25fps": source.stats.dropped_by_consumer + manifest.counts.dropped_frames,
            "paced_frames": manifest.counts.frames, "paced_tracker_samples":
            manifest.counts.tracker_samples, "max_queue_depth": max_queue,
            "paced_stored_uncompressed": manifest.image.get("stored_uncompressed", 0)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="paced session length")
    parser.add_argument("--fast-frames", type=int, default=300)
    parser.add_argument("--no-fsync", action="store_true")
    parser.add_argument(
        "--store-behind",
        type=int,
        default=RecorderConfig.store_behind_frames,
        help="RecorderConfig.store_behind_frames (0: always compress)",
    )
    parser.add_argument("--dir", type=Path, default=None, help="where to write (a temp folder)")
    args = parser.parse_args()
    config = RecorderConfig(durable=not args.no_fsync, store_behind_frames=args.store_behind)
    images = textures()
    root = Path(tempfile.mkdtemp(prefix="bench-capture-", dir=args.dir))
    try:
        write_fps, stored = fast(root / "fast", images, args.fast_frames, config)
        mjpg_fps, _ = fast(root / "mjpg", images, args.fast_frames, config, as_mjpg(images))
        result = paced(root / "paced", images, args.seconds, config)
        bytes_per_frame = sum(p.stat().st_size for p in (root / "fast").rglob("*.png"))
        bytes_per_frame /= args.fast_frames
        mjpg_bytes = sum(p.stat().st_size for p in (root / "mjpg").rglob("*.jpg"))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps({"write_fps": round(write_fps, 1), "realtime_factor": round(write_fps / 25, 2),
                      "stored_uncompressed": stored, **result,
                      "mb_per_frame": round(bytes_per_frame / 1e6, 3),
                      "mjpg_write_fps": round(mjpg_fps, 1),
                      "mjpg_realtime_factor": round(mjpg_fps / 25, 2),
                      "mjpg_mb_per_frame": round(mjpg_bytes / args.fast_frames / 1e6, 3),
                      "durable": config.durable, "writer_threads": config.writer_threads,
                      "seconds": args.seconds}))  # fmt: skip


if __name__ == "__main__":
    main()
