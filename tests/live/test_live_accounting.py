"""The live pipeline's accounting and failure paths, on real components (the simulated rig from
its render cache or the real drivers on a pty and a fake V4L2 kernel, Open3D fusion): a stage
that fails still closes the last chunk and counts what it let go, the devices' drops are those
of the frames the run read, the arrival queue is bounded, a chunk that cannot be read back
fails the run with its report written, and the headline rates are what their docs say."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat
from hw.ndi.sim_model import FRAME_PERIOD_NS
from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.live.arrivals import MAX_FRAMES
from inference.live.devices import START_MARGIN_S
from inference.live.inference_stage import InferenceStage
from inference.live.pipeline import LiveConfig
from inference.live.run import load_models, run_live
from tests.live.conftest import LONGEST_S, SIM
from tests.live.support import (
    SlowNets,
    SlowObserver,
    accounting_holds,
    real_rig_run,
    sbs_frame,
)

ROOT = Path(__file__).resolve().parents[2]


def slow_finish(monkeypatch, seconds: float) -> None:
    """`ChunkFuser.finish` takes `seconds` more (a large last chunk's marching cubes)."""
    finish = ChunkFuser.finish

    def slow(self):
        time.sleep(seconds)
        return finish(self)

    monkeypatch.setattr(ChunkFuser, "finish", slow)


def test_an_inference_failure_still_writes_the_last_chunk(live_cache, tmp_path, monkeypatch):
    """Issue 21, item 1: the networks' stage raises on the 6th frame while fusion is in a slow
    `finish`; the 5 frames fused make the last chunk, written, and the frames let go are
    counted."""
    infer, calls = InferenceStage.infer, []

    def failing(self, job):
        calls.append(job)
        if len(calls) == 6:
            raise RuntimeError("injected at the 6th frame")
        return infer(self, job)

    monkeypatch.setattr(InferenceStage, "infer", failing)
    slow_finish(monkeypatch, 0.2)
    out = tmp_path / "run"
    # the whole cache: the failure ends the run, however few frames a second a busy machine
    # takes through
    figures = run_live(out, LiveConfig(pose="gt", depth="gt"), sim=SIM, seconds=LONGEST_S,
                       cache_root=live_cache, status=None, progress=None)  # fmt: skip
    assert figures["state"] == "failed"
    assert figures["error"] == "RuntimeError: injected at the 6th frame"
    frames = figures["frames"]
    assert frames["frames_inferred"] == 5
    assert frames["frames_fused"] + sum(figures["fusion_skipped"].values()) == 5
    assert [chunk["frames"] for chunk in figures["chunks"]] == [frames["frames_fused"]]
    assert (out / figures["chunks"][0]["files"][0]).is_file()
    assert figures["dropped"]["failed_inference"] >= 1  # the frame it raised on, at least
    accounting_holds(figures)


class FailingObserver(SlowObserver):
    """An output whose `on_frame` raises at frame `at` (a bug in an output: the fusion stage
    fails), `seconds` a frame before that and `hold_s` at that frame before it raises, so that
    frames wait for fusion however slowly a loaded machine infers them (CI once inferred no
    frame in the 0.1 s the 7th frame took; at load 5 on 2 cores, the 7th frame was the last
    of the 3 s the run inferred)."""

    name = "failing"

    def __init__(self, seconds: float, at: int, hold_s: float) -> None:
        super().__init__(seconds)
        self.at, self.hold_s = at, hold_s

    def on_frame(self, frame, prediction, T_world_cam) -> None:
        super().on_frame(frame, prediction, T_world_cam)
        if self.frames == self.at:
            time.sleep(self.hold_s)
            raise RuntimeError(f"output failed at frame {self.at}")


def test_a_fusion_failure_counts_the_frames_it_let_go_and_closes_the_last_chunk(
    live_cache, tmp_path
):
    """Issue 21, item 5: the fusion stage fails with frames in its queue and at the skip
    point; they are counted (``failed_fusion``, ``failed_inference``), the frames fused before
    make the last chunk, and the report is written."""
    out = tmp_path / "run"
    # the whole cache: the failure ends the run
    figures = run_live(out, LiveConfig(pose="gt", depth="gt"), sim=SIM, seconds=LONGEST_S,
                       cache_root=live_cache, status=None, progress=None,
                       outputs=(FailingObserver(0.1, at=3, hold_s=2.0),))  # fmt: skip
    assert figures["state"] == "failed"
    assert figures["error"] == "RuntimeError: output failed at frame 3"
    frames = figures["frames"]
    assert frames["frames_fused"] + sum(figures["fusion_skipped"].values()) == 3
    assert figures["dropped"]["failed_fusion"] >= 1  # queued between inference and fusion
    accounting_holds(figures)
    assert [chunk["frames"] for chunk in figures["chunks"]] == [frames["frames_fused"]]
    assert (out / "report.md").is_file() and (out / "chunk_000.png").is_file()


def test_a_chunk_that_cannot_be_read_back_fails_the_run_and_the_report_is_written(
    live_cache, tmp_path, monkeypatch
):
    """Issue 21, item 5: chunk 0's mesh is damaged on disk after the run wrote it; picturing it
    fails, the run says so naming the chunk, and the other chunks and the report are written."""
    from inference.fusion.run_record import write_chunk

    def damaging(chunk, out_dir, *args, **kwargs):
        written = write_chunk(chunk, out_dir, *args, **kwargs)
        if chunk.index == 0:
            (out_dir / written.summary["files"][0]).write_bytes(b"ply\nformat binary_")
        return written

    monkeypatch.setattr("inference.live.run.write_chunk", damaging)
    out = tmp_path / "run"
    # chunks of 2 frames: two chunks need 3 of the ~37 frames fused (at load 11 a run fused 4)
    config = LiveConfig(pose="gt", depth="gt", policy=ChunkPolicy(max_frames=2))
    figures = run_live(out, config, sim=SIM, seconds=1.5, cache_root=live_cache, status=None,
                       progress=None)  # fmt: skip
    assert figures["state"] == "failed"
    assert figures["error"].startswith("chunk 0: ") and "chunk_000_mesh.ply" in figures["error"]
    chunks = figures["chunks"]
    assert len(chunks) >= 2 and "error" in chunks[0]
    assert all("error" not in chunk and chunk["scores"]["chamfer_mm"] < 0.1 for chunk in chunks[1:])
    for chunk in chunks[1:]:
        assert (out / f"chunk_{chunk['index']:03d}.png").is_file()
    assert (out / "report.md").is_file() and (out / "figures.json").is_file()
    accounting_holds(figures)


@pytest.mark.slow
def test_the_camera_drops_are_those_of_the_frames_the_run_read(tmp_path, monkeypatch):
    """Issue 21, item 2: a 25 fps camera with a 16-frame source queue, a run of 2 s, and 2 s of
    closing (a slow last chunk): the camera stops capturing when the run stops
    (`StereoSource.stop_capture`), so the drops it counts are the frames missing among those
    the run read, plus those before the first frame and the few frames it captured and the
    run did not read (a busy machine's fake kernel drops frames too) — not the ~34 frames its
    queue would drop while the stages finished (45 before the fix; 8 more than the run read
    saw at load 8, when the camera was closed only once its reader's 0.2 s read time-out had
    passed).

    The camera's first 2 s of frames never come (a camera settling its exposure; a loaded
    machine's fake camera once delivered its first frame more than 1 s after the run began):
    the run's 2 s are camera time from its first frame, not host time from its start, which
    ended such a run before any frame came."""
    slow_finish(monkeypatch, 2.0)
    late = 50  # frames (2 s) before the camera's first
    camera = FakeCamera("/dev/video0", formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
                        frame_source=sbs_frame, lost_frames=frozenset(range(late)))  # fmt: skip
    figures = real_rig_run(tmp_path, camera, config=LiveConfig(seconds=2.0, stall_s=5.0))
    assert figures["state"] == "complete", figures["error"]
    cam, dropped = figures["camera"], figures["dropped"]
    received = figures["frames"]["frames_received"]
    assert received > 0, figures["camera"]
    first, last = cam["first_sequence"], cam["last_sequence"]
    assert first >= late
    # the run's 2 s began with the first frame, which came 2 s after the start, and its close
    # took 2 s more: however slowly a loaded host reads the frames (once 19 of the 50 camera
    # frames of those 2 s), it ran 6 s (2 s from the start, the fault fixed, ran 4)
    assert figures["seconds"] >= late / 25 + 2.0 + 2.0, figures["seconds"]
    missing = last - first + 1 - received
    camera_drops = dropped.get("camera", 0) + dropped.get("camera_queue", 0)
    assert missing + first <= camera_drops <= missing + first + 6
    assert cam["delivered"] == received + dropped.get("arrivals", 0)
    assert figures["tracker"]["queue_dropped"] == 0
    accounting_holds(figures)


class HoldingSampleObserver(SlowObserver):
    """An output that holds the synchroniser's thread `hold_s` (outputs must not) once, on the
    first tracker sample measured `after_s` past the simulated Aurora's power-up (its frame
    number, one per `FRAME_PERIOD_NS`: the rig's clock): the arrivals pile up in front of it."""

    def __init__(self, hold_s: float, after_s: float) -> None:
        super().__init__(0.0)
        self.hold_s, self.held = hold_s, False
        self.first_frame = round(after_s * 1e9 / FRAME_PERIOD_NS)

    def on_sample(self, sample) -> None:
        if sample.frame >= self.first_frame and not self.held:
            self.held = True
            time.sleep(self.hold_s)


def test_a_slow_synchroniser_drops_at_the_bounded_arrival_queue_and_counts_it(live_cache, tmp_path):
    """Issue 21, item 3: the synchroniser's thread held 1.5 s (37 camera frames) 0.3 s of rig
    time after the camera's first frame: the frames waiting for it never exceed the queue's
    bound, and every frame the camera delivered is received or counted (dropped by the queue,
    or left in it when the run stopped). The hold is on the rig's clock, not on the first
    frame fused: on a loaded machine that came so late in a 2.5 s run that 4 frames waited at
    most. (At 60 ms a sample and 1.5 s, a loaded machine's camera once sent too few frames to
    fill the queue.)"""
    observer = HoldingSampleObserver(1.5, after_s=START_MARGIN_S + 0.3)
    figures = run_live(tmp_path / "run", LiveConfig(pose="gt", depth="gt", seconds=2.5),
                       sim=SIM, seconds=3.0, cache_root=live_cache, status=None, progress=None,
                       outputs=(observer,))  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    assert observer.held
    arrivals, dropped = figures["arrivals"], figures["dropped"]
    assert arrivals["peak_frames"] == MAX_FRAMES
    assert dropped["arrivals"] >= arrivals["frames_dropped"] > 0
    received = figures["frames"]["frames_received"]
    assert figures["camera"]["delivered"] == received + dropped["arrivals"]
    accounting_holds(figures)


def test_processed_fps_counts_the_frames_fused_only(live_cache, tmp_path):
    """Issue 21, item 7: the sensor leaves the field for the middle 0.6 s of a 1.5 s run, so
    fusion skips frames (``no_pose``); ``processed_fps`` is frames fused per wall second
    (`inference.live.report`), not frames through fusion. (A noisy tracker and a tight
    pose-jump bound skipped none on a loaded CI machine: the bound grows with the time between
    the frames fusion takes.)"""
    gap = (START_MARGIN_S + 0.45, START_MARGIN_S + 1.05)  # trajectory seconds
    sim = dataclasses.replace(SIM, sensor_missing_s=gap)
    config = LiveConfig(pose="tracker", depth="gt")
    figures = run_live(tmp_path / "run", config, sim=sim, seconds=1.5, cache_root=live_cache,
                       status=None, progress=None)  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    s, frames = figures["summary"], figures["frames"]
    assert figures["fusion_skipped"]["no_pose"] > 0 and frames["frames_fused"] >= 2
    assert s["processed_fps"] == pytest.approx(frames["frames_fused"] / s["fused_span_s"])
    assert 0 < s["fused_span_s"] < figures["seconds"]
    accounting_holds(figures)


def test_network_drift_is_per_100_frames_of_the_chunks_span(live_cache, tmp_path, monkeypatch):
    """Issue 21, item 7: chained network poses with the networks slowed to a third of the
    camera's rate (most frames busy); the drift per 100 frames divides by the chunk's frame
    span, not by the frames fused."""
    slow = SlowNets(load_models(ROOT / "models", threads=1), delay_s=0.1)
    monkeypatch.setattr(
        "inference.live.run.load_models", lambda folder, threads, refine_pose, refine_depth: slow
    )
    figures = run_live(tmp_path / "run", LiveConfig(pose="network", depth="gt"), sim=SIM,
                       seconds=2.0, cache_root=live_cache, status=None, progress=None)  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    assert figures["dropped"]["busy"] > 0
    (drift,) = figures["drift"]
    assert drift["frame_span"] > 2 * (drift["frames"] - 1)  # most frames between were busy
    assert drift["drift_mm_per_100_frames"] == pytest.approx(
        drift["drift_mm"] * 100 / drift["frame_span"]
    )
    accounting_holds(figures)


def test_the_readme_states_the_accounting_identity_the_tests_check():
    """Issue 21, item 6: the README's identity is the one `accounting_holds` checks."""
    text = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    assert "received = synchronised = inferred + busy" in text
    assert "inferred = fused + skipped by fusion" in text
    assert "inferred + busy = fused" not in text
