"""Virtual sensors of a posed body model (the piece both the simulator and stage 1/2 call)."""

from __future__ import annotations

import numpy as np
import torch

from emdb_core.body.model import BodyModel
from emdb_core.sensors.placement import SENSOR_RULES, SOURCE_RULE, Anchor, SensorRule, place_anchors
from emdb_core.sensors.virtual import AnchorSet, apply_offsets


def model_anchors(model: BodyModel, rules: tuple[SensorRule, ...] = SENSOR_RULES) -> list[Anchor]:
    """Anchors of ``rules`` on the model's mean-shape rest mesh (fixed per model file)."""
    v = model.smpl.v_template.detach().cpu().numpy().astype(np.float64)
    J = model.J_regressor.detach().cpu().numpy() @ v
    return place_anchors(v, model.faces, model.smpl.lbs_weights.detach().cpu().numpy(), J, rules)


class BodySensors:
    """Sensors (12 by default) plus the EM source, as anchor frames on a body model."""

    def __init__(self, model: BodyModel, rules: tuple[SensorRule, ...] = SENSOR_RULES) -> None:
        self.model = model
        self.anchors = model_anchors(model, rules + (SOURCE_RULE,))
        self.names = [a.name for a in self.anchors[:-1]]
        self.set = AnchorSet(self.anchors)

    def anchor_frames(self, poses_root, poses_body, trans, betas) -> tuple[torch.Tensor, torch.Tensor]:
        """Anchor positions (B, S+1, 3) [m] and rotations (B, S+1, 3, 3); the last is the source."""
        out = self.model.forward_sparse(poses_root, poses_body, trans, betas, self.set.vertex_ids)
        return self.set.frames(out.vertices)

    def sensors(self, poses_root, poses_body, trans, betas, v_offset, Q_offset):
        """Sensor and source poses (B, S+1, 3)/(B, S+1, 3, 3) in the body's world frame for offsets
        ``v_offset`` (S+1, 3) or (B, S+1, 3) [m] and ``Q_offset`` (S+1, 3, 3) or (B, S+1, 3, 3)."""
        p, R = self.anchor_frames(poses_root, poses_body, trans, betas)
        def as_t(x):
            return torch.as_tensor(x, dtype=p.dtype, device=p.device)

        return apply_offsets(p, R, as_t(v_offset), as_t(Q_offset))
