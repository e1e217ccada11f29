"""The paper's supervised pose loss: ``L_pose = L_Trl' + L_Trl'' + L_Ang' + L_Ang''``.

``L_Trl'' = ‖w ⊙ (Trl − T̂rl)‖`` on the translations (mm) and ``L_Trl' `` the same on the unit-
normalised vectors ``Trl / ‖Trl‖``, which keeps frames with small motion from being ignored
(the paper: motion varies > 20× between frames); the translation weights ``w = [0.5, 0.5, 1]``.
``L_Ang`` likewise on the Euler angles (rad), unweighted. ‖·‖ is the Euclidean norm, averaged
over the batch.
"""

from __future__ import annotations

import torch

TRANSLATION_WEIGHTS = (0.5, 0.5, 1.0)
EPS = 1e-8


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=1, keepdim=True).clamp(min=EPS)


def supervised_pose_loss(
    predicted: torch.Tensor,
    true: torch.Tensor,
    translation_weights: tuple[float, float, float] = TRANSLATION_WEIGHTS,
) -> dict[str, torch.Tensor]:
    """Pose vectors (B, 6) ``[α, β, γ, tx, ty, tz]`` (rad, mm) → the four terms, ``translation``
    (L_Trl' + L_Trl''), ``angle`` (L_Ang' + L_Ang'') and ``pose`` (their sum), batch means."""
    w = predicted.new_tensor(translation_weights)
    ang, ang_hat = true[:, :3], predicted[:, :3]
    trl, trl_hat = true[:, 3:], predicted[:, 3:]
    terms = {
        "translation_unit": (w * (_unit(trl) - _unit(trl_hat))).norm(dim=1).mean(),
        "translation_mm": (w * (trl - trl_hat)).norm(dim=1).mean(),
        "angle_unit": (_unit(ang) - _unit(ang_hat)).norm(dim=1).mean(),
        "angle_rad": (ang - ang_hat).norm(dim=1).mean(),
    }
    terms["translation"] = terms["translation_unit"] + terms["translation_mm"]
    terms["angle"] = terms["angle_unit"] + terms["angle_rad"]
    terms["pose"] = terms["translation"] + terms["angle"]
    return terms
