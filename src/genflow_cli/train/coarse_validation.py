"""Scoring a coarse model during training: does it rank the right hypotheses first?

Each validation detection goes through `CoarseEstimator` with the model as its scorer, as at test
time (M grid rotations, GMM resampling around the best k, 2M hypotheses at box translations; the
box only, no mask), without the local search: that would climb whatever the model scores high, and
take four times as long. Scores:
  top1      share of detections whose best hypothesis is within TOP_ROT_DEG and TOP_TRANS_DIAMETERS
            of the truth;
  top10     share with such a hypothesis among the best 10 (what multi-hypothesis refinement gets);
  rot_deg   median rotation error of the best hypothesis;
  pos_rank  mean rank (1 = best) of the ideal hypothesis, the true rotation at the box's
            translation, among the 2M;
  bce, acc  BCE and accuracy on the fixed labelled hypotheses (the training mix).
Held-out procedural objects carry no symmetries: errors are plain.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..coarse.estimator import CoarseEstimator
from ..coarse.learned import LearnedScorer
from ..coarse.network import CoarseNet
from ..config import CoarseConfig, SearchConfig
from ..features.encoder import images_to_tensor
from ..geometry.se3 import rotation_error_deg
from .coarse_data import CoarseValidationSet

TOP_ROT_DEG = 15.0
TOP_TRANS_DIAMETERS = 0.1


def close(poses: np.ndarray, gt: np.ndarray, diameter: float) -> np.ndarray:
    """(H,) whether each pose (H, 4, 4) is within TOP_ROT_DEG and TOP_TRANS_DIAMETERS of gt."""
    rot = rotation_error_deg(poses[:, :3, :3], gt[:3, :3])
    trans = np.linalg.norm(poses[:, :3, 3] - gt[:3, 3], axis=1)
    return (rot < TOP_ROT_DEG) & (trans < TOP_TRANS_DIAMETERS * diameter)


@torch.no_grad()
def pair_scores(net: CoarseNet, data: CoarseValidationSet, device) -> dict[str, float]:
    losses, hits, count = [], 0, 0
    for b in data.batches:
        H = b["renders"].shape[1]
        observed = images_to_tensor(b["rgb"], device).repeat_interleave(H, 0)
        logits = net(observed, images_to_tensor(b["renders"].flatten(0, 1), device))
        labels = b["labels"].flatten().to(device)
        losses.append(float(F.binary_cross_entropy_with_logits(logits, labels, reduction="sum")))
        hits += int(((logits > 0) == (labels > 0.5)).sum())
        count += len(labels)
    return {"bce": sum(losses) / count, "acc": hits / count}


def validate_coarse(net: CoarseNet, data: CoarseValidationSet, device="cpu") -> dict[str, float]:
    was_training = net.training
    net.eval()
    estimator = CoarseEstimator(LearnedScorer(net, device), CoarseConfig(search=SearchConfig(rounds=0)))
    top1, top10, rot, ranks = [], [], [], []
    for d in data.detections:
        model = data.sampler.generator.objects[d.obj_index]
        hyps = estimator.hypotheses(d.rgb, d.K, model, d.bbox)
        hit = close(hyps.poses[:10], d.pose_gt, model.diameter)
        top1.append(hit[0])
        top10.append(hit.any())
        rot.append(rotation_error_deg(hyps.poses[0, :3, :3], d.pose_gt[:3, :3]))
        ideal = d.pose_gt.copy()
        ideal[:3, 3] = data.sampler.box_translations(d, ideal[None, :3, :3])[0]
        score = estimator.score_poses(*estimator.rendered(d.rgb, d.K, model, d.bbox, None, ideal[None]))[0]
        ranks.append(1 + int((hyps.scores > score).sum()))
    scores = {"top1": float(np.mean(top1)), "top10": float(np.mean(top10)), "rot_deg": float(np.median(rot)),
              "pos_rank": float(np.mean(ranks))}
    scores |= pair_scores(net, data, device)
    net.train(was_training)
    return scores
