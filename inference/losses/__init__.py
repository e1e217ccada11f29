"""The paper's losses, as functions over tensors (see each module for the maths)."""

from inference.losses.photometric import photometric_error, ssim
from inference.losses.pose import supervised_pose_loss
from inference.losses.selfsup import SelfSupervisedTerms, self_supervised_loss
from inference.losses.smoothness import edge_aware_smoothness
from inference.losses.warp import backproject, warp_image

__all__ = [
    "SelfSupervisedTerms",
    "backproject",
    "edge_aware_smoothness",
    "photometric_error",
    "self_supervised_loss",
    "ssim",
    "supervised_pose_loss",
    "warp_image",
]
