"""The oracle backend: the true flow from the ground-truth pose, for tests and benchmarks only.

It bounds what the loop's geometry can do: with it, every remaining error is the geometry's (crops,
lifting, PnP), never the flow's.
"""

from __future__ import annotations

import torch

from ..geometry.flow import pose_induced_flow
from ..stages import CropBatch, FlowEstimate


class OracleBackend:
    name = "oracle"
    guarded = False

    def estimate(self, batch: CropBatch) -> FlowEstimate:
        if batch.gt_poses is None:
            raise ValueError("the oracle backend needs ground-truth poses (benchmarks and tests only)")
        depth = torch.as_tensor(batch.rendered_depth, dtype=torch.float64)
        flow = pose_induced_flow(
            depth,
            torch.as_tensor(batch.K, dtype=torch.float64),
            torch.as_tensor(batch.poses, dtype=torch.float64),
            torch.as_tensor(batch.gt_poses, dtype=torch.float64),
        )
        mask = (depth > 0).to(torch.float32)
        return FlowEstimate(flow.float(), mask, mask)
