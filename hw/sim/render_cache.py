"""A render cache: the simulated endoscope's frames rendered once, ahead, and served in real time.

Ray casting a stereo pair of the knee costs 60–250 ms on two cores, so a live run cannot render
at 25 fps. The camera's frames are on a fixed grid, though: grid frame j shows the trajectory at
``j·period`` seconds since the rig's time origin (`hw.sim.rig`), and a run that starts its camera
at grid frame `first` (`SimulatedRig.start_camera(first_frame=...)`) asks for frames `first`,
`first` + 1, … only, all known before it starts. `RenderCache.ensure` renders those frames
(with a progress bar) into a folder, once; `CachedRenderer` then stands in for
`hw.sim.render.StereoRenderer` inside `hw.endoscope.sim.SimulatedEndoscope`, which keeps its
device clock, drops, sequence numbers and ground truth exactly as when it renders.

Checked, never silent. A cache is made for one scene key (`CacheKey`: look, seed, motion, view,
amplitude, speed, frame rate, renderer version) and holds the pose of every frame it rendered.
`CachedRenderer.render(T_world_cam)` finds the frame rendered at that pose (to 1e-6 mm); any other
pose — another trajectory, frame times off the grid, a run longer than the cache — raises
`RenderCacheMiss` naming the cache and the nearest frame, rather than rendering slowly.

Layout of one cache folder, ``<root>/<key digest>/``::

    cache.json          the key, the image size, the first grid frame and the number of
                        frames complete
    poses.f64           T_world_cam of each frame, 16 float64 each (row-major 4×4, mm)
    left_bgr.u8         per frame (H, W, 3) uint8, the left eye as the sensor delivers it
    right_bgr.u8        the same for the right eye
    left_depth.f32      per frame (H, W) float32 z-depth, mm (0: no surface)
    right_depth.f32
    left_labels.u8      per frame (H, W) uint8 classes
    right_labels.u8

The array files are appended to, then `cache.json` is replaced atomically with the new count, so
a build killed at any moment leaves a cache of the frames it had finished (bytes past the count
are ignored, and overwritten by the next build). A lock file keeps two builds apart. Frames are
read with ``os.preadv`` into fresh arrays: nothing is memory-mapped, so serving a long run does
not grow the process's resident memory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from hw.sim.errors import RenderCacheError, RenderCacheMiss

if TYPE_CHECKING:
    from hw.sim.rig import RigConfig

RENDER_VERSION = 1  # bump when the renderer or the phantom changes what a frame looks like
CACHE_JSON = "cache.json"
POSES_FILE = "poses.f64"
LOCK_FILE = ".lock"
POSE_TOLERANCE = 1e-6  # mm (and rotation-matrix entries): one pose is another's frame
_ARRAYS = (  # (file, dtype, channels): each eye's image, depth and labels
    ("left_bgr.u8", np.uint8, 3),
    ("right_bgr.u8", np.uint8, 3),
    ("left_depth.f32", np.float32, 0),
    ("right_depth.f32", np.float32, 0),
    ("left_labels.u8", np.uint8, 0),
    ("right_labels.u8", np.uint8, 0),
)


def default_root() -> Path:
    """Where caches live unless told otherwise: ``$XDG_CACHE_HOME/arthromap/render`` (or
    ``~/.cache/arthromap/render``)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "arthromap" / "render"


@dataclass(frozen=True)
class CacheKey:
    """Everything that decides what a frame of the simulated camera looks like, besides its
    pose: the scene (`look`, `seed`), the trajectory (`motion`, `view`, `amplitude_mm`,
    `speed_mm_s`), the frame rate and the renderer's version."""

    look: str
    seed: int
    motion: str
    view: int
    amplitude_mm: float
    speed_mm_s: float
    fps: float
    render_version: int = RENDER_VERSION

    @classmethod
    def of(cls, config: RigConfig) -> CacheKey:
        return cls(config.look, int(config.seed), config.motion, int(config.view),
                   float(config.amplitude_mm), float(config.speed_mm_s),
                   float(config.fps))  # fmt: skip

    @property
    def digest(self) -> str:
        text = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def describe(self) -> str:
        return (f"look {self.look}, seed {self.seed}, {self.motion} motion around view "
                f"{self.view}, {self.fps:g} fps")  # fmt: skip


@dataclass(frozen=True, eq=False)
class CachedEye:
    """One eye of a cached frame (the `EyeRender` of `hw.endoscope.sim`)."""

    bgr: np.ndarray
    depth_mm: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True, eq=False)
class CachedStereo:
    """Both eyes of cached frame `index`, rendered with the left camera at `T_world_cam`."""

    index: int
    left: CachedEye
    right: CachedEye
    T_world_cam: np.ndarray


class RenderCache:
    """The frames of one cache folder; see the module docstring. `open` reads one, `ensure`
    makes or extends one. Close it (or use ``with``) to release its file descriptors."""

    def __init__(self, folder: Path, key: CacheKey, size: tuple[int, int], first: int,
                 frames: int, poses: np.ndarray) -> None:  # fmt: skip
        self.folder = folder
        self.key = key
        self.width, self.height = size
        self.first = first  # the grid frame of cache frame 0
        self.frames = frames
        self.poses = poses  # (frames, 4, 4)
        self._fds: list[int] = []
        try:
            for name, _, _ in _ARRAYS:
                self._fds.append(os.open(folder / name, os.O_RDONLY))
        except OSError as error:
            self.close()
            raise RenderCacheError(f"{folder}: cannot open {error.filename}: "
                                   f"{error.strerror}") from error  # fmt: skip

    @property
    def seconds(self) -> float:
        return self.frames / self.key.fps

    @classmethod
    def open(cls, folder: str | Path) -> RenderCache:
        """The cache in `folder`; `RenderCacheError` naming the file if it is not a complete
        cache."""
        folder = Path(folder)
        meta = _read_meta(folder)
        try:
            key = CacheKey(**meta["key"])
            width, height = (int(v) for v in meta["size"])
            first, frames = int(meta["first"]), int(meta["frames"])
        except (KeyError, TypeError, ValueError) as error:
            raise RenderCacheError(f"{folder / CACHE_JSON}: not a render cache description "
                                   f"({error})") from error  # fmt: skip
        for name, dtype, channels in ((POSES_FILE, np.float64, 0), *_ARRAYS):
            need = frames * (128 if name == POSES_FILE else _frame_bytes(width, height, dtype,
                                                                         channels))  # fmt: skip
            have = (folder / name).stat().st_size if (folder / name).is_file() else -1
            if have < need:
                raise RenderCacheError(f"{folder / name}: {max(have, 0)} bytes, the {frames} "
                                       f"frames of {CACHE_JSON} need {need}")  # fmt: skip
        poses = np.fromfile(folder / POSES_FILE, np.float64, frames * 16).reshape(frames, 4, 4)
        return cls(folder, key, (width, height), first, frames, poses)

    @classmethod
    def ensure(cls, config: RigConfig, first: int, frames: int, root: str | Path | None = None,
               *, progress: TextIO | None = sys.stderr) -> RenderCache:  # fmt: skip
        """A cache of grid frames `first` … `first` + `frames` − 1 of the simulated rig
        `config`, under `root` (default `default_root()`): reused when one exists for the same
        key and first frame, extended when it is shorter, rendered otherwise (a cache of the
        same key from another first frame is replaced), with a progress bar on `progress`
        (None: silent)."""
        if frames < 1 or first < 0:
            raise RenderCacheError(f"a render cache needs a first frame >= 0 and at least one "
                                   f"frame, got {first} and {frames}")  # fmt: skip
        key = CacheKey.of(config)
        folder = Path(root or default_root()) / key.digest
        folder.mkdir(parents=True, exist_ok=True)
        with _locked(folder):
            have = 0
            if (folder / CACHE_JSON).is_file():
                with cls.open(folder) as existing:
                    if existing.key != key:
                        raise RenderCacheError(f"{folder}: made for {existing.key}, not {key}")
                    have = existing.frames if existing.first == first else 0
            if have < frames:
                _render_frames(folder, config, key, first, have, frames, progress)
        return cls.open(folder)

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []

    def __enter__(self) -> RenderCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def index_of(self, T_world_cam: np.ndarray, hint: int = 0) -> int:
        """The frame rendered at `T_world_cam` (tried first at `hint`); `RenderCacheMiss` when
        none was."""
        T = np.asarray(T_world_cam, np.float64)
        if 0 <= hint < self.frames and np.abs(self.poses[hint] - T).max() <= POSE_TOLERANCE:
            return hint
        distance = np.abs(self.poses - T).max(axis=(1, 2))
        nearest = int(np.argmin(distance))
        if distance[nearest] > POSE_TOLERANCE:
            raise RenderCacheMiss(
                f"render cache {self.folder}: no frame at this camera pose (nearest: frame "
                f"{nearest}, {distance[nearest]:.3g} off); it holds grid frames {self.first}-"
                f"{self.first + self.frames - 1} ({self.seconds:.1f} s) of {self.key.describe()}"
            )
        return nearest

    def frame(self, index: int) -> CachedStereo:
        """Frame `index` read from disk into fresh arrays."""
        if not 0 <= index < self.frames:
            raise RenderCacheMiss(f"render cache {self.folder}: frame {index} is not among its "
                                  f"{self.frames} frames")  # fmt: skip
        arrays = []
        for fd, (_, dtype, channels) in zip(self._fds, _ARRAYS, strict=True):
            shape = (self.height, self.width, channels) if channels else (self.height, self.width)
            array = np.empty(shape, dtype)
            if os.preadv(fd, [memoryview(array).cast("B")], index * array.nbytes) != array.nbytes:
                raise RenderCacheError(f"{self.folder}: frame {index} is truncated")
            arrays.append(array)
        left = CachedEye(arrays[0], arrays[2], arrays[4])
        right = CachedEye(arrays[1], arrays[3], arrays[5])
        return CachedStereo(index, left, right, self.poses[index].copy())


class CachedRenderer:
    """A renderer (``render(T_world_cam)``) that serves the frames of a `RenderCache`, for
    `hw.endoscope.sim.SimulatedEndoscope`; a pose the cache lacks raises `RenderCacheMiss`."""

    def __init__(self, cache: RenderCache) -> None:
        self.cache = cache
        self.served = 0
        self._next = 0

    def render(self, T_world_cam: np.ndarray) -> CachedStereo:
        index = self.cache.index_of(T_world_cam, hint=self._next)
        self._next = index + 1
        self.served += 1
        return self.cache.frame(index)


def frame_poses(config: RigConfig, trajectory: Any, first: int, stop: int) -> np.ndarray:
    """T_world_cam of sensor frames first … stop−1 of the simulated camera: the trajectory at
    ``j·period`` seconds, computed as `hw.endoscope.sim.SimulatedEndoscope` computes it."""
    period_ns = round(1e9 / config.fps)
    return np.stack([np.asarray(trajectory.pose_at(j * period_ns / 1e9))
                     for j in range(first, stop)])  # fmt: skip


# -- building -----------------------------------------------------------------------------------
def _frame_bytes(width: int, height: int, dtype: type, channels: int) -> int:
    return width * height * max(channels, 1) * np.dtype(dtype).itemsize


def _read_meta(folder: Path) -> dict[str, Any]:
    path = folder / CACHE_JSON
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise RenderCacheError(f"{folder}: not a render cache (no {CACHE_JSON})") from error
    except (OSError, ValueError) as error:
        raise RenderCacheError(f"{path}: unreadable ({error})") from error
    if not isinstance(meta, dict):
        raise RenderCacheError(f"{path}: not a render cache description")
    return meta


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    with open(folder / LOCK_FILE, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _render_frames(folder: Path, config: RigConfig, key: CacheKey, first: int, have: int,
                   frames: int, progress: TextIO | None) -> None:  # fmt: skip
    """Render cache frames have … frames−1 (grid frames from `first`) and append them to the
    `have` complete ones, committing the count every few frames."""
    from tqdm import tqdm

    from hw.sim.camera import arthroscope_rig
    from hw.sim.phantom import knee_phantom
    from hw.sim.render import StereoRenderer
    from hw.sim.rig import knee_trajectory

    phantom = knee_phantom(config.look, config.seed)
    trajectory = knee_trajectory(phantom, config)
    rig = arthroscope_rig()
    renderer = StereoRenderer(phantom, rig, seed=config.seed + first + have,
                              threads=config.render_threads)  # fmt: skip
    size = (rig.left.width, rig.left.height)
    poses = frame_poses(config, trajectory, first + have, first + frames)
    names = [POSES_FILE] + [name for name, _, _ in _ARRAYS]
    with contextlib.ExitStack() as stack:
        files = {}
        for name in names:  # drop bytes past the committed count (a build that was killed)
            mode = "r+b" if (folder / name).exists() else "wb"
            files[name] = stack.enter_context(open(folder / name, mode))
            files[name].truncate(have * _row_bytes(name, size))
            files[name].seek(0, os.SEEK_END)
        with tqdm(total=frames - have, desc="rendering the camera's frames", unit="frame",
                  file=progress, disable=progress is None, dynamic_ncols=True) as bar:  # fmt: skip
            for offset, T in enumerate(poses):
                view = renderer.render(T)
                files[POSES_FILE].write(T.astype(np.float64).tobytes())
                for name, array in zip(names[1:], (
                    view.left.bgr, view.right.bgr, view.left.depth_mm, view.right.depth_mm,
                    view.left.labels, view.right.labels,
                ), strict=True):  # fmt: skip
                    files[name].write(np.ascontiguousarray(array).tobytes())
                done = have + offset + 1
                if offset % 25 == 24 or done == frames:
                    _commit(folder, files, key, size, first, done)
                bar.update(1)


def _row_bytes(name: str, size: tuple[int, int]) -> int:
    if name == POSES_FILE:
        return 128
    _, dtype, channels = next(a for a in _ARRAYS if a[0] == name)
    return _frame_bytes(size[0], size[1], dtype, channels)


def _commit(folder: Path, files: dict[str, Any], key: CacheKey, size: tuple[int, int],
            first: int, frames: int) -> None:  # fmt: skip
    """Make the frames written so far durable, then say so in cache.json (atomically)."""
    for handle in files.values():
        handle.flush()
        os.fsync(handle.fileno())
    meta = {"key": dataclasses.asdict(key), "size": list(size), "first": first, "frames": frames}
    temporary = folder / f"{CACHE_JSON}.tmp"
    temporary.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    os.replace(temporary, folder / CACHE_JSON)
