"""Scoring a refiner network during training: refine a fixed validation set and measure it as BOP does.

Each sample is refined for a few outer iterations inside its own crop: the network's last pose, a new
render there with the crop's K, the network again. The crop stays where the initial pose put it (the
full loop re-centres it; over a few iterations at the training noise this changes little and needs no
full image). Poses are scored before and after by AR_MSPD (5 to 50 px at 640 px width, in the full
image, through its K) and AR_MSSD (0.05 to 0.5 of the diameter) on the model's surface points, and by
the median rotation and translation errors. The held-out objects are procedural and carry no
symmetries: none are applied.
"""

from __future__ import annotations

import numpy as np
import torch

from ..eval.errors import mspd, mssd
from ..geometry.se3 import rotation_error_deg
from ..features.encoder import images_to_tensor
from ..refine.network import GenFlowNet
from ..render import Light, get_renderer
from .data import ValidationSet

MSPD_THRESHOLDS_PX = np.arange(5, 51, 5)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
IDENTITY = np.eye(4)[None]


def pose_scores(poses: np.ndarray, batches: list[dict]) -> dict[str, float]:
    """AR_MSPD, AR_MSSD, median rotation (deg) and translation (mm) errors of poses (N, 4, 4)."""
    gt = np.concatenate([b["pose_gt"].numpy() for b in batches])
    image_K = np.concatenate([b["image_K"].numpy() for b in batches])
    width = 2 * image_K[:, 0, 2]  # principal point near the image centre: the BOP scale factor
    points = [p for b in batches for p in b["points"].numpy()]
    diameters = np.concatenate([b["diameter"].numpy() for b in batches])
    e_mspd = np.array([mspd(p[:3, :3], p[:3, 3], g[:3, :3], g[:3, 3], K, x, IDENTITY)[0]
                       for p, g, K, x in zip(poses, gt, image_K, points)])
    e_mssd = np.array([mssd(p[:3, :3], p[:3, 3], g[:3, :3], g[:3, 3], x, IDENTITY)[0] for p, g, x in zip(poses, gt, points)])
    return {
        "ar_mspd": float(np.mean([(e_mspd < t * width / 640) for t in MSPD_THRESHOLDS_PX])),
        "ar_mssd": float(np.mean([(e_mssd < t * diameters) for t in MSSD_THRESHOLDS])),
        "rot_deg": float(np.median(rotation_error_deg(poses[:, :3, :3], gt[:, :3, :3]))),
        "trans_mm": float(np.median(np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1))),
    }


@torch.no_grad()
def refine_validation(net: GenFlowNet, data: ValidationSet, iterations: int = 2, device="cpu") -> np.ndarray:
    """The refined poses (N, 4, 4) of every validation sample."""
    was_training = net.training
    net.eval()
    renderer = get_renderer()
    out = []
    for batch in data.batches:
        K = batch["K"]
        pose = batch["pose_init"].to(torch.float64)
        rgb, depth = batch["render_rgb"], batch["render_depth"]
        S = rgb.shape[1]
        for k in range(iterations):
            if k:
                renders = [renderer.render(data.generator.objects[i], p, Kc, S, S, Light())
                           for i, p, Kc in zip(batch["obj_index"].tolist(), pose.numpy(), K.numpy())]
                rgb = torch.from_numpy(np.stack([r.rgb[0] for r in renders]))
                depth = torch.from_numpy(np.stack([r.depth[0] for r in renders]))
            result = net(images_to_tensor(batch["rgb"], device), images_to_tensor(rgb, device), depth.to(device),
                         K.to(device), pose.to(device))
            pose = result.updates[-1].pose.cpu()
        out.append(pose.numpy())
    net.train(was_training)
    return np.concatenate(out)


def validate(net: GenFlowNet, data: ValidationSet, iterations: int = 2, device="cpu") -> dict[str, float]:
    """Scores of the initial and the refined poses: keys init_* and * (ar_mspd, ar_mssd, rot_deg, trans_mm)."""
    initial = np.concatenate([b["pose_init"].numpy() for b in data.batches])
    scores = {f"init_{k}": v for k, v in pose_scores(initial, data.batches).items()}
    refined = refine_validation(net, data, iterations, device)
    finite = np.isfinite(refined).all((1, 2))
    refined[~finite] = initial[~finite]  # a diverged item keeps its initial pose, as the refiner's guard does
    return scores | pose_scores(refined, data.batches)
