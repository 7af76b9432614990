"""Boxes without masks (issue 24): could the onboarding templates give a box-only detection better
candidates, ranked by their outline against the image's edges (LINEMOD-like) instead of a mask?

For each BOP'19 target of the first --images images (GT visible boxes), the rotation error to the
truth of the best of the top 1, 10 and 104 distinct candidates from:
- `edges`: the templates ranked by the share of their outline's points (64 per template, the
  orientation of the silhouette's edge in 8 bins) that meet an image edge of that orientation (or a
  neighbouring bin), spread 2 px, among the strongest fifth of the box's gradients;
- `mask`: the templates ranked by IoU with the GT visible mask (the masked pipeline's, for scale);
- `box path`: the pipeline's coarse stage for a box today (M rotations rendered and scored, the GMM's
  M more, the local search), and the same with the edge-ranked templates in place of its M rotations
  (`edges, then rendered`).

    .venv/bin/python benchmarks/box_templates.py --images 4
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from coarse_benchmark import LMO_DEV, detections
from estimate_benchmark import target_images
from genflow_cli.coarse.estimator import CoarseEstimator, top_distinct
from genflow_cli.coarse.search import distinct
from genflow_cli.coarse.templates import Templates, line_of_sight
from genflow_cli.geometry.poses import rotation_angle_deg
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.meshes import MeshLibrary
from machine import cpu_model

BINS = 8  # edge orientations over 180 degrees (an outline's contrast can have either sign)
POINTS = 64  # outline points per template
CANDIDATES = 104  # as many as the masked pipeline renders


def outlines(templates: Templates) -> tuple[np.ndarray, np.ndarray]:
    """(N, POINTS, 2) template-pixel points (x, y) along each silhouette's outline, (N, POINTS) their
    edge orientation bins."""
    masks = templates.masks
    points = np.zeros((len(masks), POINTS, 2), np.float32)
    bins = np.zeros((len(masks), POINTS), np.uint8)
    for n, mask in enumerate(masks.astype(np.uint8)):
        ys, xs = np.nonzero(mask & ~cv2.erode(mask, np.ones((3, 3), np.uint8)))
        if len(xs) == 0:
            continue
        smooth = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 1.0)
        pick = np.linspace(0, len(xs) - 1, POINTS).astype(int)
        ys, xs = ys[pick], xs[pick]
        angle = np.arctan2(cv2.Sobel(smooth, cv2.CV_32F, 0, 1)[ys, xs], cv2.Sobel(smooth, cv2.CV_32F, 1, 0)[ys, xs]) % np.pi
        points[n] = np.stack([xs, ys], 1)
        bins[n] = (angle / np.pi * BINS).astype(int) % BINS
    return points, bins


def edge_bits(image: np.ndarray, bbox) -> np.ndarray:
    """(H, W) uint8: bit b set where an edge of orientation bin b (or a neighbouring one) lies within
    2 px, among the strongest fifth of the box's gradients."""
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1.0)
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)
    magnitude = np.hypot(gx, gy)
    x, y, w, h = (int(round(v)) for v in bbox)
    region = magnitude[max(y, 0):y + h, max(x, 0):x + w]
    strong = magnitude > max(np.percentile(region, 80) if region.size else magnitude.max(), 1e-3)
    orientation = ((np.arctan2(gy, gx) % np.pi) / np.pi * BINS).astype(int) % BINS
    bits = np.zeros(grey.shape, np.uint8)
    for b in range(BINS):
        near = cv2.dilate((strong & (orientation == b)).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        for accepted in (b - 1, b, b + 1):
            bits[near] |= np.uint8(1 << (accepted % BINS))
    return bits


def edge_scores(templates: Templates, points: np.ndarray, bins: np.ndarray, bits: np.ndarray, bbox) -> np.ndarray:
    """(N,) the share of each template's outline points, fitted into the box as `Templates.match`
    fits a template, that meet an edge of their orientation."""
    x, y, w, h = (float(v) for v in bbox)
    ex, ey = max(w - 1, 1), max(h - 1, 1)
    centre = np.array([x + ex / 2, y + ey / 2])
    scale = np.min(np.array([ex, ey]) / templates.boxes[:, 2:], 1)
    placed = centre + (points - templates.boxes[:, None, :2]) * scale[:, None, None]
    u = np.clip(np.rint(placed[..., 0]).astype(int), 0, bits.shape[1] - 1)
    v = np.clip(np.rint(placed[..., 1]).astype(int), 0, bits.shape[0] - 1)
    return ((bits[v, u] >> bins) & 1).mean(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=4)
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    library = MeshLibrary(dataset.models_dir())
    coarse = CoarseEstimator()
    tc = coarse.config.templates
    keep = target_images(dataset, args.images)
    made: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    errors: dict[str, list[tuple[float, float, float]]] = {"edges": [], "mask": [], "box path": [], "edges, then rendered": []}

    def best_of(name: str, rotations: np.ndarray, truth: np.ndarray) -> None:
        e = rotation_angle_deg(rotations, truth[None])
        errors[name].append((e[0], e[:10].min(), e.min()))

    for scene_id, im_id, image, K, g, box, mask in detections(dataset, library, True):
        if (scene_id, im_id) not in keep:
            continue
        model = library.get(g.obj_id)
        templates = coarse._templates(model)
        if g.obj_id not in made:
            made[g.obj_id] = outlines(templates)
        turned = line_of_sight(K, box) @ templates.rotations
        by_edges = distinct(templates.rotations, np.argsort(-edge_scores(templates, *made[g.obj_id], edge_bits(image, box), box), kind="stable"),
                            CANDIDATES, tc.separation_deg)
        best_of("edges", turned[by_edges], g.R)
        best_of("mask", turned[distinct(templates.rotations, templates.ranked(mask, box, tc.size), CANDIDATES, tc.separation_deg)], g.R)
        for name, grid in (("box path", coarse.grid), ("edges, then rendered", turned[by_edges])):
            saved, coarse.grid = coarse.grid, grid
            hypotheses = coarse.hypotheses(image, K, model, box, None)
            coarse.grid = saved
            top = top_distinct(hypotheses, CANDIDATES, coarse.config.distinct_deg).poses[:, :3, :3]
            e = rotation_angle_deg(top, g.R[None])
            e10 = rotation_angle_deg(top_distinct(hypotheses, 10, coarse.config.distinct_deg).poses[:, :3, :3], g.R[None])
            errors[name].append((rotation_angle_deg(hypotheses.poses[:1, :3, :3], g.R[None])[0], e10.min(), e.min()))

    table = Table(title=f"{args.dataset.name}, first {args.images} images, {len(errors['edges'])} GT boxes: share within 15 deg "
                        f"of the truth ({cpu_model()}, {datetime.date.today()})")
    for column in ("candidates", "top 1", "best of 10", f"best of {CANDIDATES}", "median best of 10"):
        table.add_column(column)
    for name, rows in errors.items():
        r = np.array(rows)
        table.add_row(name, f"{np.mean(r[:, 0] < 15):.2f}", f"{np.mean(r[:, 1] < 15):.2f}", f"{np.mean(r[:, 2] < 15):.2f}",
                      f"{np.median(r[:, 1]):.1f} deg")
    Console().print(table)


if __name__ == "__main__":
    main()
