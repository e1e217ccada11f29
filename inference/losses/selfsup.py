"""The self-supervised term of the paper: ``L_self = L_phot ⊙ M_phot + λ·L_smoo``.

At each of the four disparity scales, each source image is warped into the target with the
depth of that scale and its known or predicted motion; ``L_phot`` is the per-pixel *minimum*
over the sources of the photometric error; the auto-mask ``M_phot`` keeps the pixels where that
minimum is lower than the minimum over the *unwarped* sources (identity reprojection), which
drops static pixels and regions moving with the camera. The masked error is averaged over all
pixels; the smoothness term (weight λ = 1e-3) is taken on σ against the image. The result is
the mean over scales.

Scales are judged at their own resolution (images area-downsampled, intrinsics scaled), as in
Godard et al. 2017, by default; ``full_resolution=True`` upsamples every scale's σ to the input
size before warping, as Monodepth2 does (it reports fewer holes in low-texture regions; on a
CPU the full-size warps of four scales cost ~3× more per step).

Depth Hints (Watson et al. 2019): with `hint_disparity` (B, 1, H, W) px (0 = none), the
classical stereo match of each target pixel, the hint's depth warps the stereo source too, and
where its photometric error is lower than the net's minimum reprojection error the net's
disparity is pulled towards it by ``log(1 + |d − d_hint|)`` (px), averaged over all pixels of
the full scale and added to the total as ``hints``: the proxy labels pull the net out of the
local minima of a textureless or repetitive surface, and are ignored where they are wrong.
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
    hints: torch.Tensor | None = None
    """The Depth Hints term (None without hints)."""
    hint_share: torch.Tensor | None = None
    """The fraction of full-scale pixels where a hint was used."""


def scale_intrinsics(K: torch.Tensor, factor: float) -> torch.Tensor:
    """(B, 3, 3) intrinsics of the image resized by `factor` (pixel centres at integers: a
    pixel edge at −0.5 stays the edge)."""
    S = K.clone()
    S[:, 0, 0] *= factor
    S[:, 1, 1] *= factor
    S[:, :2, 2] = (K[:, :2, 2] + 0.5) * factor - 0.5
    return S


def _resize(image: torch.Tensor, size: torch.Size) -> torch.Tensor:
    return image if image.shape[-2:] == size else F.interpolate(image, size=size, mode="area")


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
    full_resolution: bool = False,
    hint_disparity: torch.Tensor | None = None,
    hint_source: int = -1,
    disparity_from_sigma: Callable[[torch.Tensor], torch.Tensor] | None = None,
    focal_baseline: float | None = None,
) -> SelfSupervisedTerms:
    """`target` and `sources` (B, 3, H, W) in [0, 1]; `T_src_tgt[i]` (B, 4, 4) the motion from
    the target camera to source i (mm); `sigmas` the net's σ at its scales (finest first, each
    (B, 1, H/2^s, W/2^s)); `depth_from_sigma` its σ → mm map; `K` (B, 3, 3) at H×W.
    Hints (see module): `hint_disparity` (B, 1, H, W) px, `hint_source` the index of the
    stereo source in `sources`, `disparity_from_sigma` the net's σ → px map and
    `focal_baseline` f·B (px·mm) that turns the hints into depth."""
    if len(sources) != len(T_src_tgt) or not sources:
        raise ValueError("need one motion per source and at least one source")
    if hint_disparity is not None and (disparity_from_sigma is None or focal_baseline is None):
        raise ValueError("hints need disparity_from_sigma and focal_baseline")
    h = target.shape[-2]
    photometric, smoothness, kept = [], [], None
    hints = hint_share = None
    for scale, sigma in enumerate(sigmas):
        smoothness.append(edge_aware_smoothness(sigma, _resize(target, sigma.shape[-2:])))
        if full_resolution and sigma.shape[-2:] != target.shape[-2:]:
            sigma = F.interpolate(
                sigma, size=target.shape[-2:], mode="bilinear", align_corners=False
            )
        size = sigma.shape[-2:]
        factor = size[0] / h
        tgt, srcs = _resize(target, size), [_resize(s, size) for s in sources]
        K_s = K if factor == 1 else scale_intrinsics(K, factor)
        depth = depth_from_sigma(sigma)
        errors = [
            photometric_error(warp_image(s, depth, K_s, T)[0], tgt)
            for s, T in zip(srcs, T_src_tgt, strict=True)
        ]
        reprojection = torch.cat(errors, 1).min(1, True)[0]
        if hint_disparity is not None and scale == 0:
            hints, hint_share = _hint_term(
                hint_disparity, sigma, reprojection, srcs[hint_source], tgt, K_s,
                T_src_tgt[hint_source], focal_baseline, disparity_from_sigma,
            )  # fmt: skip
        if automask:
            identity = torch.cat([photometric_error(s, tgt) for s in srcs], 1).min(1, True)[0]
            mask = (reprojection < identity).float()
        else:
            mask = torch.ones_like(reprojection)
        photometric.append((reprojection * mask).mean())
        kept = mask.mean() if kept is None else kept
    photo, smooth = torch.stack(photometric).mean(), torch.stack(smoothness).mean()
    total = photo + smoothness_weight * smooth
    if hints is not None:
        total = total + hints
    return SelfSupervisedTerms(total, photo, smooth, kept, hints, hint_share)


def _hint_term(
    hint_px: torch.Tensor,
    sigma: torch.Tensor,
    reprojection: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    K: torch.Tensor,
    T_src_tgt: torch.Tensor,
    focal_baseline: float,
    disparity_from_sigma: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the hint loss, the share of pixels it was used on) at the full scale (see module)."""
    has_hint = hint_px > 0
    hint_depth = focal_baseline / hint_px.clamp(min=1e-3)
    with torch.no_grad():
        hint_error = photometric_error(warp_image(source, hint_depth, K, T_src_tgt)[0], target)
        use = (has_hint & (hint_error < reprojection.detach())).float()
    loss = (torch.log1p((disparity_from_sigma(sigma) - hint_px).abs()) * use).mean()
    return loss, use.mean()
