"""Issue 21, item 16: a model exported from a real training run says where it came from by
run id and checksum (the run, the sessions trained on, the parity session), with no path of
the machine that trained or exported it."""

from __future__ import annotations

from arthromap.cli import main
from inference.train.checkpoint import load_checkpoint
from inference.train.run import session_digest
from tests.inference.machine_paths import machine_paths, model_metadata


def test_exported_models_carry_run_ids_and_digests_not_paths(
    trained_runs, printed_sessions, tmp_path
) -> None:
    dp_run, _ = trained_runs
    parity = printed_sessions[1]
    out = tmp_path / "m.onnx"
    args = ["export", str(dp_run / "best.pt"), "--out", str(out), "--parity-session", str(parity)]
    assert main(args) == 0
    state = load_checkpoint(dp_run / "best.pt")
    trained_on = [{"name": d["name"], "sha256": d["sha256"]} for d in state["data"]]
    digest = session_digest(parity)
    for kind in ("depth", "pose"):
        metadata = model_metadata(tmp_path / f"m_{kind}.onnx")
        assert machine_paths(metadata) == [], kind
        training = metadata["training"]
        assert (training["run_id"], training["checkpoint"]) == (state["run_id"], "best.pt")
        assert training["data"] == trained_on and len(trained_on) == 2
        frames = metadata["export"]["parity"]["frames"]
        assert frames.startswith(f"session {parity.name} (sha256 {digest['sha256']}, frames ")
