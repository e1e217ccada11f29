"""Starting a child Python process that talks to its parent over a socket pair: the simulated
Aurora (`hw.ndi.sim_process`) and the driver (`hw.ndi.driver_process`) each run so.

The child is ``python -m MODULE FD`` (a fresh interpreter: unlike `multiprocessing`'s spawn it
never re-imports the parent's main script), in its own session (Ctrl-C reaches only the
parent), with the checkout on its path; FD is its end of the socket pair, which only the child
holds once it has started, so that its end-of-file means the parent is gone (even after a
SIGKILL). The parent gets the process and its end as a `multiprocessing.connection.Connection`
(pickled messages). `reap` ends one that was asked to stop.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path


def spawn_child(module: str) -> tuple[subprocess.Popen[bytes], Connection]:
    """Start ``python -m module FD``; the process and the parent's end of the socket pair."""
    ours, theirs = socket.socketpair()
    root = str(Path(__file__).resolve().parents[2])  # the checkout holding `hw`
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (root, env.get("PYTHONPATH"))))
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env,
            start_new_session=True,
        )  # fmt: skip
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()  # only the child holds that end now: its EOF means we are gone
    return process, Connection(ours.detach())


def reap(process: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait up to `timeout_s` for the child to end (it was asked to), then SIGTERM it, then
    SIGKILL it, waiting as long after each; it is reaped either way."""
    for stop in (None, process.terminate, process.kill):
        if stop is not None:
            stop()
        try:
            process.wait(timeout_s)
            return
        except subprocess.TimeoutExpired:
            continue
