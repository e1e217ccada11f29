"""The paper's supervised pose loss, ``L_pose = L_Trl' + L_Trl'' + L_Ang' + L_Ang''``, with the
angle terms put on the translations' scale.

``L_Trl'' = ‖w ⊙ (Trl − T̂rl)‖`` on the translations (mm) and ``L_Trl'`` the same on the unit-
normalised vectors ``Trl / ‖Trl‖``, which keeps frames with small motion from being ignored
(the paper: motion varies > 20× between frames); the translation weights ``w = [0.5, 0.5, 1]``.
``L_Ang''`` likewise on the Euler angles, and ``L_Ang'`` on their unit vectors. ‖·‖ is the
Euclidean norm, averaged over the batch.

Why a lever arm. The paper writes ``L_Ang''`` in radians beside ``L_Trl''`` in millimetres; a
pair's rotation is a few hundredths of a radian and its translation ~0.3–3 mm, so the angle
term's gradient is ~1/50 of the translation term's, and the only strong rotation signal left is
the unit-vector term — the *direction* of a rotation that is near zero and mostly tracker
noise, which the net memorises (measured: training angle loss 1.5 → 0.43, validation unchanged
at 1.42–1.56). Here ``L_Ang''`` is taken on ``angle_lever_mm · angles``: the displacement (mm)
a rotation gives a point at the lever arm's distance, so that a rotation and a translation
that move the image as much weigh the same (20 mm: the knee's typical depth here, where
``f·θ`` px of rotation equal ``f·t/20`` px of translation). ``angle_lever_mm = 1`` is the paper.
"""

from __future__ import annotations

import torch

TRANSLATION_WEIGHTS = (0.5, 0.5, 1.0)
ANGLE_LEVER_MM = 20.0
EPS = 1e-8


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=1, keepdim=True).clamp(min=EPS)


def supervised_pose_loss(
    predicted: torch.Tensor,
    true: torch.Tensor,
    translation_weights: tuple[float, float, float] = TRANSLATION_WEIGHTS,
    angle_lever_mm: float = ANGLE_LEVER_MM,
) -> dict[str, torch.Tensor]:
    """Pose vectors (B, 6) ``[α, β, γ, tx, ty, tz]`` (rad, mm) → the four terms, ``translation``
    (L_Trl' + L_Trl''), ``angle`` (L_Ang' + L_Ang'', the latter in mm at `angle_lever_mm`) and
    ``pose`` (their sum), batch means."""
    w = predicted.new_tensor(translation_weights)
    ang, ang_hat = true[:, :3], predicted[:, :3]
    trl, trl_hat = true[:, 3:], predicted[:, 3:]
    terms = {
        "translation_unit": (w * (_unit(trl) - _unit(trl_hat))).norm(dim=1).mean(),
        "translation_mm": (w * (trl - trl_hat)).norm(dim=1).mean(),
        "angle_unit": (_unit(ang) - _unit(ang_hat)).norm(dim=1).mean(),
        "angle_mm": angle_lever_mm * (ang - ang_hat).norm(dim=1).mean(),
    }
    terms["translation"] = terms["translation_unit"] + terms["translation_mm"]
    terms["angle"] = terms["angle_unit"] + terms["angle_mm"]
    terms["pose"] = terms["translation"] + terms["angle"]
    return terms
