"""The one conversion from camera images to the graphs' inputs (`inference.runtime.contract`):
rectified RGB uint8 (H, W, 3) → float32 (N, 3, H, W) in [0, 1], value / 255, nothing else (the
graphs normalise inside). Used by the runtime and by the export's parity check alike."""

from __future__ import annotations

import numpy as np

from inference.errors import InferenceUsageError
from inference.runtime.contract import SIZE


def image_batch(images: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) or (N, H, W, 3), H = W = 256 → (N, 3, H, W) float32 in [0, 1]."""
    images = np.asarray(images)
    batch = images[None] if images.ndim == 3 else images
    if batch.ndim != 4 or batch.shape[1:] != (SIZE, SIZE, 3) or batch.dtype != np.uint8:
        raise InferenceUsageError(
            f"images must be uint8 ({SIZE}, {SIZE}, 3) RGB, or a stack of them; got "
            f"{images.dtype} {images.shape}"
        )
    out = batch.transpose(0, 3, 1, 2).astype(np.float32)
    out /= np.float32(255.0)  # as `inference.train.data.to_tensor`, bit for bit
    return out


def pair_batch(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Two float image batches (N, 3, H, W) (as `image_batch` gives them) stacked on channels
    → (N, 6, H, W) float32: the pose graph's input (the frames at t and t+1) and the stereo
    depth graph's (the left and right images at t)."""
    return np.concatenate([first, second], axis=1)
