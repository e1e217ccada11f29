"""The self-supervised term of the paper: ``L_self = L_phot ⊙ M_phot + λ·L_smoo``.

At each of the four disparity scales, each source image is warped into the target with the
depth of that scale and its known or predicted motion; ``L_phot`` is the per-pixel *minimum*
over the sources of the photometric error; the auto-mask ``M_phot`` keeps the pixels where that
minimum is lower than the minimum over the *unwarped* sources (identity reprojection), which
drops static pixels and regions moving with the camera. The masked error is averaged over all
pixels; the smoothness term (weight λ = 1e-3) is taken on σ against the image. The result is
the mean over scales.

Scales are judged at their own resolution (images area-downsampled, intrinsics scaled), as in
Godard et al. 2017, not upsampled to the input size as Monodepth2 does: on a CPU the full-size
warps of four scales cost 3× more per step (measured on this project's 2-core machine), for a
difference Monodepth2 reports mostly at object edges.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from inference.losses.photometric import photometric_error
from inference.losses.smoothness import SMOOTHNESS_WEIGHT, edge_aware_smoothness
from inference.losses.warp import warp_image


@dataclass(frozen=True)
class SelfSupervisedTerms:
    """Scalars: ``total`` (what is minimised), ``photometric`` (masked minimum reprojection
    error, mean over scales), ``smoothness`` (unweighted, mean over scales), ``automask`` (the
    fraction of pixels kept at full scale)."""

    total: torch.Tensor
    photometric: torch.Tensor
    smoothness: torch.Tensor
    automask: torch.Tensor


def scale_intrinsics(K: torch.Tensor, factor: float) -> torch.Tensor:
    """(B, 3, 3) intrinsics of the image resized by `factor` (pixel centres at integers: a
    pixel edge at −0.5 stays the edge)."""
    S = K.clone()
    S[:, 0, 0] *= factor
    S[:, 1, 1] *= factor
    S[:, :2, 2] = (K[:, :2, 2] + 0.5) * factor - 0.5
    return S


def self_supervised_loss(
    target: torch.Tensor,
    sources: Sequence[torch.Tensor],
    T_src_tgt: Sequence[torch.Tensor],
    sigmas: Sequence[torch.Tensor],
    depth_from_sigma: Callable[[torch.Tensor], torch.Tensor],
    K: torch.Tensor,
    *,
    automask: bool = True,
    smoothness_weight: float = SMOOTHNESS_WEIGHT,
) -> SelfSupervisedTerms:
    """`target` and `sources` (B, 3, H, W) in [0, 1]; `T_src_tgt[i]` (B, 4, 4) the motion from
    the target camera to source i (mm); `sigmas` the net's σ at its scales (finest first, each
    (B, 1, H/2^s, W/2^s)); `depth_from_sigma` its σ → mm map; `K` (B, 3, 3) at H×W."""
    if len(sources) != len(T_src_tgt) or not sources:
        raise ValueError("need one motion per source and at least one source")
    h = target.shape[-2]
    photometric, smoothness, kept = [], [], None
    for sigma in sigmas:
        size = sigma.shape[-2:]
        factor = size[0] / h

        def resize(image: torch.Tensor, size=size) -> torch.Tensor:
            return (
                image if image.shape[-2:] == size else F.interpolate(image, size=size, mode="area")
            )

        tgt, srcs = resize(target), [resize(s) for s in sources]
        K_s = K if factor == 1 else scale_intrinsics(K, factor)
        depth = depth_from_sigma(sigma)
        errors = [
            photometric_error(warp_image(s, depth, K_s, T)[0], tgt)
            for s, T in zip(srcs, T_src_tgt, strict=True)
        ]
        reprojection = torch.cat(errors, 1).min(1, True)[0]
        if automask:
            identity = torch.cat([photometric_error(s, tgt) for s in srcs], 1).min(1, True)[0]
            mask = (reprojection < identity).float()
        else:
            mask = torch.ones_like(reprojection)
        photometric.append((reprojection * mask).mean())
        kept = mask.mean() if kept is None else kept
        smoothness.append(edge_aware_smoothness(sigma, tgt))
    photo, smooth = torch.stack(photometric).mean(), torch.stack(smoothness).mean()
    return SelfSupervisedTerms(photo + smoothness_weight * smooth, photo, smooth, kept)
