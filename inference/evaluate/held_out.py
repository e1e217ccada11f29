"""Whether the sessions scored are held out: each `--data` session's checksum (the digest of
its index files, `inference.train.run.session_digest`) against the sessions a checkpoint keeps
in its ``data`` (every session of its run: trained on, or validated on to choose it).

A session with the same checksum is one the net has seen: its figures measure memory, not
generalisation. `evaluate` still scores it (comparing a net on its own data is a legitimate
check), but says so loudly and marks it in ``figures.json``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO


@dataclass(frozen=True)
class SeenSession:
    """The session at `path` (its `name` and `sha256`) is in the data of the `checkpoint`
    (file) of `kind` ("depth-pose", "seg") and run `run_id`, as a `role` of that run:
    "validation" when the run's ``val_sessions`` names it, else "training"."""

    path: Path
    name: str
    sha256: str
    kind: str
    checkpoint: Path
    run_id: str
    role: str

    def as_dict(self) -> dict[str, str]:
        return {"kind": self.kind, "checkpoint": str(self.checkpoint), "run_id": self.run_id,
                "role": self.role}  # fmt: skip


def seen_sessions(
    sessions: Sequence[Path], checkpoints: Mapping[Path, Mapping[str, Any]]
) -> list[SeenSession]:
    """Every (session, checkpoint) pair where the checkpoint's state (`checkpoints`: file →
    loaded state) holds the session's checksum, in the order given."""
    from inference.train.run import session_digest

    found = []
    for path in sessions:
        digest = session_digest(Path(path))
        for checkpoint, state in checkpoints.items():
            if any(d["sha256"] == digest["sha256"] for d in state["data"]):
                validation = digest["name"] in state["config"].get("val_sessions", ())
                found.append(SeenSession(Path(path), digest["name"], digest["sha256"],
                                         state["kind"], checkpoint, state["run_id"],
                                         "validation" if validation else "training"))  # fmt: skip
    return found


def warn(seen: Sequence[SeenSession], log: TextIO) -> None:
    """A banner on `log` per session a checkpoint has seen (nothing when none)."""
    for s in seen:
        print(f"WARNING: scoring on {s.role} data: session {s.name} ({s.path}, sha256 "
              f"{s.sha256[:12]}) is a {s.role} session of the {s.kind} checkpoint "
              f"{s.checkpoint} (run {s.run_id}); its figures do not measure generalisation",
              file=log, flush=True)  # fmt: skip
