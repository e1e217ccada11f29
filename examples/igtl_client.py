"""Watch a live run over OpenIGTLink with pyigtl's client, the side 3D Slicer plays.

    arthromap live --sim --igtl 18944 --out build/live          # in one terminal
    .venv/bin/python examples/igtl_client.py --save build/igtl  # in another

or the tracker alone (its tools' poses, TRANSFORM ``Tool<handle>``):

    arthromap tracker --sim --quiet --igtl 18944                # in one terminal
    .venv/bin/python examples/igtl_client.py                    # in another

Prints a line for each message it receives (device, type, host time, what it holds), and at
the end how many of each it got. With ``--save DIR``, writes the last of each into DIR:
``LeftRectified.png`` (RGB), ``Depth.npy`` (float32 mm), ``Labels.png`` (the class ids as grey
levels, lossless) and ``MapChunk<N>.ply`` for each chunk map (world mm, class colours, the
class as the vertex property ``label``). Stops when the server has sent nothing for
``--idle-s`` after its first message (the run ended), after ``--seconds``, or on Ctrl-C.

The device names and message types: `inference.outputs.igtl_messages` (TRANSFORM and IMAGE
are built by `hw.igtl.messages`, the server is `hw.igtl.server`). pyigtl 0.3.4 does not
decode POLYDATA: `register_polydata` adds our decoder to it.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout

import numpy as np
import pyigtl

from inference.outputs.igtl_messages import LabelledPolyDataMessage, register_polydata

POLL_S = 0.02


def describe(message: pyigtl.MessageBase) -> str:
    """One line: device, type, timestamp (host seconds) and a summary of the content."""
    head = f"{message.device_name:16s} {message.message_type:9s} t={message.timestamp:.6f} s"
    if isinstance(message, pyigtl.TransformMessage):
        x, y, z = message.matrix[:3, 3]
        return f"{head} translation ({x:.2f}, {y:.2f}, {z:.2f}) mm"
    if isinstance(message, pyigtl.ImageMessage):
        image = message.image
        return f"{head} {image.shape[1:]} {image.dtype} range {image.min()}..{image.max()}"
    if isinstance(message, LabelledPolyDataMessage):
        classes = np.bincount(message.labels, minlength=5).tolist()
        return f"{head} {len(message.points)} vertices, {len(message.triangles)} triangles, " \
               f"vertices per class {classes}"  # fmt: skip
    return head


def save(last: dict[str, pyigtl.MessageBase], folder: Path) -> list[Path]:
    """The last image of each kind and the last map of each chunk into `folder`."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for device, message in last.items():
        if isinstance(message, pyigtl.ImageMessage):
            image = message.image[0]
            if image.dtype == np.float32:
                path = folder / f"{device}.npy"
                np.save(path, image)
            else:
                path = folder / f"{device}.png"
                cv2.imwrite(str(path), image[..., ::-1] if image.ndim == 3 else image)
            written.append(path)
        elif isinstance(message, LabelledPolyDataMessage):
            written.append(save_mesh(message, folder / f"{device}.ply"))
    return written


def save_mesh(message: LabelledPolyDataMessage, path: Path) -> Path:
    from hw.classes import CLASS_COLOURS_BGR
    from inference.fusion.ply import write_ply
    from inference.fusion.types import LabelledGeometry

    labels = message.labels
    class_rgb = CLASS_COLOURS_BGR[:, ::-1]
    mesh = LabelledGeometry(np.asarray(message.points, np.float32), labels,
                            np.zeros((len(labels), 3), np.uint8),
                            triangles=message.triangles.astype(np.int32))  # fmt: skip
    return write_ply(path, mesh, class_rgb[np.minimum(labels, len(class_rgb) - 1)])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=18944)
    parser.add_argument("--save", type=Path, default=None, metavar="DIR",
                        help="write the last images and maps here at the end")  # fmt: skip
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long")
    parser.add_argument("--idle-s", type=float, default=5.0,
                        help="stop when nothing came for this long (default 5)")  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="only the counts at the end")
    args = parser.parse_args()
    register_polydata()
    client = pyigtl.OpenIGTLinkClient(args.host, args.port)
    counts: collections.Counter[str] = collections.Counter()
    last: dict[str, pyigtl.MessageBase] = {}
    start = last_seen = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if args.seconds is not None and now - start > args.seconds:
                break
            if counts and now - last_seen > args.idle_s:
                break
            messages = client.get_latest_messages()
            for message in messages:
                counts[message.device_name] += 1
                last[message.device_name] = message
                if not args.quiet:
                    print(describe(message), flush=True)
            if messages:
                last_seen = now
            else:
                time.sleep(POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        client.stop()
    print(
        "received (the newest of each device per poll): "
        + (", ".join(f"{device} {n}" for device, n in sorted(counts.items())) or "nothing")
    )
    if args.save is not None and last:
        for path in save(last, args.save):
            print(f"saved {path}")
    return 0 if counts else 1


if __name__ == "__main__":
    sys.exit(main())
