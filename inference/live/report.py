"""The report folder of a live run, written when it ends however it ended.

In the run's output folder, beside the chunk maps the run wrote as each closed
(`inference.fusion.run_record`: ``chunk_NNN_mesh.ply``, ``chunk_NNN_points.ply``)::

    chunk_NNN.png      each map from a few viewpoints, in the class colours (`finish_chunks`)
    trajectory.png     the camera centres used, by chunk, skipped frames by reason, truth beneath
    report.md          what happened, the headline figures and the per-stage timing table
    figures.json       every figure of the run (`summary` holds the headline ones)

Headline figures (`summary`), each defined here once:

- ``input_fps``: camera frames received per second, (received − 1) / (last receipt − first
  receipt), host clock;
- ``processed_fps``: frames *fused* per second of wall time, ``frames_fused`` / (end of the
  last fused frame's fusion − receipt of the first frame received), host clock
  (``fused_span_s`` is that span); frames skipped by fusion or dropped are not counted;
- ``latency_ms_p50`` / ``latency_ms_p95``: frame receipt to the end of its fusion;
- ``dropped`` by reason (`inference.live.counters`: ``busy`` at the skip point, ``camera``
  lost by the device, ``camera_queue`` by its source queue, ``arrivals`` by the arrival queue,
  ``tracker`` frames the tracker measured and this process never received,
  ``failed_inference`` / ``failed_fusion`` let go by a failed stage), ``tracker_lost``;
- ``peak_mb`` (peak resident memory), ``rss_growth_mb`` (resident memory at the end minus
  after the first quarter of the run);
- for a run with truth, the maps' ``chamfer_mm``, ``fscore`` at 0.5 and 1 mm and
  ``label_acc``, pooled over the chunks (`finish_chunks`, `inference.fusion.evaluate.
  overall_scores`, as offline ``fuse``: each chunk's truth samples against its own map).

With ``--pose network``, ``drift`` gives per chunk the camera-centre error against truth at its
first and last fused frame (mm), its growth ``drift_mm`` and ``drift_mm_per_100_frames`` =
``drift_mm`` · 100 / (last fused frame index − first fused frame index): per 100 camera frames
of the chunk's span, whichever of them were fused.

The accounting identities of `inference.live.counters` are checked into ``accounting``
(``balanced``). A chunk that cannot be pictured or scored fails the run, and the report is
written all the same, with every other chunk.
"""

from __future__ import annotations

import json
import resource
from pathlib import Path
from typing import Any

import numpy as np

from inference.fusion.run_record import timing_stats, truth_samples, write_picture
from inference.live.pipeline import LiveConfig, LiveResult

FIGURES_JSON = "figures.json"
REPORT_MD = "report.md"
TRAJECTORY_PNG = "trajectory.png"
REPORT_FILES = (FIGURES_JSON, REPORT_MD, TRAJECTORY_PNG)
STAGES = ("sync_wait", "slot_wait", "rectify", "depth", "depth_refine", "seg", "pose", "fusion",
          "partial_map", "latency")  # fmt: skip


def finish_chunks(result: LiveResult, out: Path, truth: Any, K: np.ndarray, volume: Any,
                  view_px: int = 320) -> dict[str, Any] | None:  # fmt: skip
    """After the run, one chunk at a time: its picture (``chunk_NNN.png``, from its PLY read
    back) and, with `truth` (an `inference.fusion.evaluate.TruthSurface`), its scores from the
    true depth and poses the run spilled (`LiveResult.truth_files`, removed once read), pooled
    over the chunks (`inference.fusion.evaluate.overall_scores`, the one definition offline
    fusion uses too: each chunk's truth samples against its own map). The
    evaluation for the figures; None without truth. A chunk whose picture or scores fail
    (its PLY unreadable, say) gets the error in its summary and fails the run
    (`LiveResult.fail`); the other chunks go on."""
    from inference.fusion.evaluate import overall_scores, score_map
    from inference.fusion.ply import read_ply

    scored = []
    for chunk in result.chunks:
        index = chunk.summary["index"]
        path = result.truth_files.get(index)
        mesh = chunk.mesh
        try:
            chunk.mesh = read_ply(out / chunk.summary["files"][0])
            write_picture(chunk, out, "class", view_px)
            if truth is not None and path is not None and len(chunk.mesh):
                with np.load(path) as saved:
                    depth, poses = list(saved["depth_mm"]), list(saved["T_world_cam"])
                seen = truth_samples(truth, K, depth, poses, volume.depth_max_mm,
                                     volume.voxel_mm)  # fmt: skip
                if seen is not None and chunk.mesh.triangles is not None:
                    scores = score_map(chunk.mesh, truth, seen)
                    chunk.summary["scores"] = scores.as_dict()
                    scored.append(scores)
        except Exception as exc:  # this chunk's picture or scores: the others still get theirs
            message = f"chunk {index}: {type(exc).__name__}: {exc}"
            chunk.summary["error"] = message
            result.fail(message)
        finally:
            if path is not None:
                path.unlink(missing_ok=True)
            chunk.mesh = mesh  # let the map go again
    if truth is None:
        return None
    overall = overall_scores(scored)
    if overall is None:
        return {"skipped": "no chunk with true poses and a mesh"}
    return {"overall": overall.as_dict(), "chunks_scored": len(scored),
            "pooled": "each chunk's truth samples against its own map"}  # fmt: skip


def write_report(result: LiveResult, out: Path, config: LiveConfig, *, about: dict[str, Any],
                 evaluation: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    """Write the report of `result` into `out` (see the module docstring), with the maps'
    `evaluation` (`finish_chunks`); its figures. `about`: what ran (devices, models, command)
    for the record."""
    from inference.fusion.plots import plot_trajectory

    record = result.record
    c = result.counts
    if len(record.t_ns):
        title = (f"live: {len(result.chunks)} chunks, {c.frames_fused} of "
                 f"{c.frames_received} frames fused ({config.pose} poses)")  # fmt: skip
        plot_trajectory(out / TRAJECTORY_PNG, record.t_s(), record.positions(), record.status,
                        record.true_positions(), title=title)  # fmt: skip
    timing = {name: timing_stats(result.timings.get(name, [])) for name in STAGES}
    summary = _summary(result, timing, evaluation)
    skipped = {k: len(v) for k, v in result.skipped.items()}
    first_ns = c.first_frame_ns or 0
    figures = {
        "state": result.state, "error": result.error, "later_errors": result.later_errors,
        "summary": summary, "frames": c.frames(), "dropped": c.dropped,
        "refused_by_sync": c.refused_by_sync, "fusion_skipped": skipped,
        "accounting": {"balanced": c.balanced(sum(skipped.values()))},
        "seconds": result.seconds, "timing_ms": timing,
        "tracker": {**result.tracker, "dropped_at_arrivals": result.arrivals["samples_dropped"]},
        "camera": result.camera, "arrivals": result.arrivals,
        "tracker_gaps": {"over_100ms": c.tracker_gaps, "longest_s": c.longest_tracker_gap_s,
                         "lost_at_s": [(t - first_ns) / 1e9 for t in c.tracker_lost_at_ns]},
        "memory": {"peak_mb": summary["peak_mb"], "rss_mb": result.memory_mb},
        "chunks": [chunk.summary for chunk in result.chunks],
        "evaluation": evaluation, "drift": _drift(result) if config.pose == "network" else None,
        "outputs": result.outputs, "config": _plain(config), "about": about,
    }  # fmt: skip
    (out / FIGURES_JSON).write_text(json.dumps(figures, indent=2, default=_json) + "\n",
                                    encoding="utf-8")  # fmt: skip
    (out / REPORT_MD).write_text(_markdown(figures, config), encoding="utf-8")
    return figures


def _summary(result: LiveResult, timing: dict[str, dict[str, float]],
             evaluation: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    """The headline figures (see the module docstring)."""
    c = result.counts
    first_s = (c.first_frame_ns or 0) / 1e9
    received_s = (c.last_frame_ns or 0) / 1e9 - first_s
    fused = result.timings.get("fused_s", [])
    fused_span_s = fused[-1] - first_s if len(fused) else 0.0
    memory = [mb for _, mb in result.memory_mb]
    growth = memory[-1] - memory[len(memory) // 4] if len(memory) >= 4 else 0.0
    summary: dict[str, Any] = {
        "state": result.state,
        "input_fps": (c.frames_received - 1) / received_s if received_s > 0 else 0.0,
        "processed_fps": c.frames_fused / fused_span_s if fused_span_s > 0 else 0.0,
        "fused_span_s": fused_span_s,
        "latency_ms_p50": timing["latency"]["p50"], "latency_ms_p95": timing["latency"]["p95"],
        "dropped": c.dropped, "tracker_lost": c.dropped.get("tracker", 0),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_growth_mb": growth,
        "chunks": len(result.chunks),
    }  # fmt: skip
    overall = (evaluation or {}).get("overall")
    if overall:
        summary.update(chamfer_mm=overall["chamfer_mm"], fscore=overall["fscore"],
                       label_acc=overall["label_accuracy"])  # fmt: skip
    return summary


def _drift(result: LiveResult) -> list[dict[str, Any]]:
    """Per chunk, for chained network poses: the camera-centre error against truth at the
    chunk's first and last fused frame with truth, its growth over the chunk (mm), and that
    growth per 100 frames of the chunk's frame span (see the module docstring)."""
    record = result.record
    drift = []
    for chunk in result.chunks:
        frames = [i for i in chunk.frames if np.isfinite(record.T_true[record.rows[i]][0, 0])]
        if len(frames) < 2:
            continue
        rows = [record.rows[i] for i in frames]
        errors = [float(np.linalg.norm(record.centre[k] - record.T_true[k][:3, 3])) for k in rows]
        growth = errors[-1] - errors[0]
        span = frames[-1] - frames[0]
        drift.append({
            "chunk": chunk.summary["index"], "frames": len(rows), "frame_span": span,
            "error_first_mm": errors[0], "error_last_mm": errors[-1], "drift_mm": growth,
            "drift_mm_per_100_frames": growth * 100 / span,
        })  # fmt: skip
    return drift


def _gated(config: LiveConfig) -> str:
    """What the depth gate did to the run's depth, for the report's first line."""
    gate = config.fusion_gate
    if gate is None:
        return ""
    return (f" (fused to {config.fusion_volume.depth_max_mm:.1f} mm, without depth edges and "
            "grazing views: `inference.fusion.depth_gate`; the scores count the surface within "
            "that range)")  # fmt: skip


def _markdown(figures: dict[str, Any], config: LiveConfig) -> str:
    s = figures["summary"]
    lines = [
        "# Live run",
        "",
        f"State: **{figures['state']}**" + (f" — {figures['error']}" if figures["error"] else ""),
        "",
        f"Poses: {config.pose}; depth and labels: {config.depth}{_gated(config)}; "
        f"{figures['seconds']:.1f} s.",
        "",
        *_replayed(figures["about"].get("devices", {})),
        "| figure | value |",
        "|---|---|",
        f"| input fps | {s['input_fps']:.2f} |",
        f"| fused fps (frames fused per wall s) | {s['processed_fps']:.2f} |",
        f"| latency p50 / p95 (ms) | {s['latency_ms_p50']:.0f} / {s['latency_ms_p95']:.0f} |",
        f"| dropped | {_counts(s['dropped'])} |",
        f"| tracker frames lost | {s['tracker_lost']} |",
        f"| refused by sync | {_counts(figures['refused_by_sync'])} |",
        f"| skipped by fusion | {_counts(figures['fusion_skipped'])} |",
        f"| peak memory (MB) | {s['peak_mb']:.0f} (growth after the first quarter: "
        f"{s['rss_growth_mb']:+.0f}) |",
        f"| chunks | {s['chunks']} |",
    ]
    if "chamfer_mm" in s:
        lines += [f"| map Chamfer (mm) | {s['chamfer_mm']:.3f} |",
                  f"| F-score @0.5 / 1 mm | {s['fscore'].get('0.5', 0):.3f} / "
                  f"{s['fscore'].get('1', 0):.3f} |",
                  f"| label accuracy | {s['label_acc']:.3f} |"]  # fmt: skip
    lines += ["", "## Time per frame (ms)", "", "| stage | n | mean | p50 | p95 | max |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for name, t in figures["timing_ms"].items():
        if t["n"]:
            lines.append(f"| {name} | {t['n']} | {t['mean']:.1f} | {t['p50']:.1f} | "
                         f"{t['p95']:.1f} | {t['max']:.1f} |")  # fmt: skip
    t = figures["timing_ms"]
    inference_ms = sum(
        t[name]["mean"] for name in ("rectify", "depth", "depth_refine", "seg", "pose")
    )
    fusion_ms = t["fusion"]["mean"]
    if t["fusion"]["n"]:
        bound_fps = 1000 / max(inference_ms, fusion_ms, 1e-3)
        lines += ["", f"What bounds the processed rate: the inference thread takes "
                  f"{inference_ms:.0f} ms a frame and the fusion thread {fusion_ms:.0f} ms; they "
                  f"overlap, so the slower bounds the rate at {bound_fps:.0f} fps when both have "
                  f"a core, and their sum ({inference_ms + fusion_ms:.0f} ms) is what two busy "
                  "cores share."]  # fmt: skip
    if figures["drift"]:
        lines += ["", "## Network poses: drift per chunk (camera centre against truth, mm)", "",
                  "| chunk | frames | error first | error last | drift | per 100 frames |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        lines += [f"| {d['chunk']} | {d['frames']} | {d['error_first_mm']:.2f} | "
                  f"{d['error_last_mm']:.2f} | {d['drift_mm']:+.2f} | "
                  f"{d['drift_mm_per_100_frames']:+.2f} |" for d in figures["drift"]]  # fmt: skip
    lines += ["", "`sync_wait`: frame receipt to its pose being ready; `slot_wait`: pose ready "
              "to the networks taking the frame (the skip point keeps the newest); `depth_refine`: "
              "the stereo refinement of the depth; `pose`: the pose net chained at its stride, "
              "with its photometric refinement; `latency`: "
              "frame receipt to fused. Files: the chunk maps (`chunk_NNN_mesh.ply`, "
              "`_points.ply`, `.png`), `trajectory.png`, `figures.json`.", ""]  # fmt: skip
    return "\n".join(lines)


def _replayed(devices: dict[str, Any]) -> list[str]:
    """The report's line saying that the run replayed a session, and which (none for a run
    on devices)."""
    replay = devices.get("replay")
    if replay is None:
        return []
    rig = replay["simulated_rig"]
    what = (f"a simulated {rig.get('look', '')} knee (seed {rig.get('seed', 0)}) with truth"
            if rig and replay["truth"] else "a session without truth")  # fmt: skip
    return [
        f"Replay of `{replay['session']}` ({replay['frames']} frames recorded "
        f"{replay['recorded_utc']}, {what}) at {replay['speed']:g}× the recorded pace.",
        "",
    ]


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if v) or "none"


def _plain(config: LiveConfig) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(config)


def _json(value: Any) -> Any:
    if isinstance(value, np.integer | np.floating):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
