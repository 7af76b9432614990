"""Boxes without masks (issue 24): masks made from the boxes by GrabCut (OpenCV), how close they come
to the ground truth's visible masks, and `genflow bop-csv` with them (refining within them, and the
whole crop), against the boxes alone in `estimate_benchmark.py`.

    .venv/bin/python benchmarks/box_masks.py --images 4
    .venv/bin/python benchmarks/estimate_benchmark.py --images 4          # the boxes alone

GrabCut starts from the box (outside it background, inside probably the object; with --core F an
ellipse of F times the box's size at its centre certainly the object); where it keeps less than a
fifth of the box the object was lost, and the detection keeps its box alone. A detection made from
a mask takes the mask's extent as its box (`Detection.from_mask`).
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from coarse_benchmark import LMO_DEV, detections
from estimate_benchmark import target_images
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.detections import Detection, write_detections
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import read_results
from machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
GRABCUT_ITERATIONS = 5
CONTEXT = 0.5  # of the box's size on each side: the background GrabCut learns from
MIN_KEPT = 0.2  # of the box's area: less, and GrabCut lost the object


def grabcut_mask(image: np.ndarray, box, core: float = 0.0) -> np.ndarray:
    """(H, W) the object's mask inside `box` (x, y, w, h) by GrabCut, or all False where it lost it."""
    x, y, w, h = box
    H, W = image.shape[:2]
    x0, y0 = int(max(0, x - CONTEXT * w)), int(max(0, y - CONTEXT * h))
    x1, y1 = int(min(W, x + w + CONTEXT * w)), int(min(H, y + h + CONTEXT * h))
    crop = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])  # OpenCV's BGR
    labels = np.zeros(crop.shape[:2], np.uint8)
    rect = (int(x - x0), int(y - y0), max(1, int(round(w))), max(1, int(round(h))))
    if core > 0:
        labels[:] = cv2.GC_BGD
        labels[rect[1]:rect[1] + rect[3], rect[0]:rect[0] + rect[2]] = cv2.GC_PR_FGD
        centre, axes = (rect[0] + rect[2] // 2, rect[1] + rect[3] // 2), (max(1, int(core * w / 2)), max(1, int(core * h / 2)))
        cv2.ellipse(labels, centre, axes, 0, 0, 360, int(cv2.GC_FGD), -1)
        cv2.grabCut(crop, labels, None, np.zeros((1, 65)), np.zeros((1, 65)), GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    else:
        cv2.grabCut(crop, labels, rect, np.zeros((1, 65)), np.zeros((1, 65)), GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_RECT)
    out = np.zeros((H, W), bool)
    out[y0:y1, x0:x1] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return out if out.sum() >= MIN_KEPT * w * h else np.zeros_like(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=None, help="only the first N target images")
    parser.add_argument("--core", type=float, default=0.0, help="an ellipse of this share of the box at its centre is the object for sure")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "box_masks")
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    keep = target_images(dataset, args.images)
    found, ious, lost = [], [], 0
    for scene_id, im_id, image, _, g, box, mask in detections(dataset, MeshLibrary(dataset.models_dir()), True):
        if (scene_id, im_id) not in keep:
            continue
        made = grabcut_mask(image, box, args.core)
        lost += not made.any()
        ious.append((made & mask).sum() / max((made | mask).sum(), 1))
        found.append(Detection.from_mask(made, g.obj_id, scene_id, im_id) if made.any()
                     else Detection(scene_id, im_id, g.obj_id, tuple(float(v) for v in box)))
    args.out.mkdir(parents=True, exist_ok=True)
    dets = args.out / "grabcut_detections.json"
    write_detections(dets, found)
    table = Table(title=f"bop-csv on {args.dataset.name} from GT boxes with GrabCut masks (core {args.core}): {len(found)} detections, "
                        f"{lost} lost (box alone), IoU with the visible masks median {np.median(ious):.2f} "
                        f"({cpu_model()}, {datetime.date.today()})")
    for col in ("refiner sees", "AR_MSSD", "AR_MSPD", "mean"):
        table.add_column(col, justify="right")
    for extra in ([], ["--refine-whole-crop"]):
        out = args.out / ("whole" if extra else "in_mask")
        (out / "genflow_bench-test.csv").unlink(missing_ok=True)
        subprocess.run([sys.executable, "-m", "genflow_cli", "-q", "bop-csv", str(args.dataset), "--detections", str(dets),
                        "--out-dir", str(out), "--dataset-name", "bench", *extra], check=True)
        report = evaluate(read_results(out / "genflow_bench-test.csv"), dataset,
                          [t for t in dataset.targets() if (t.scene_id, t.im_id) in keep])
        table.add_row("the whole crop" if extra else "the masked crop", f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}",
                      f"{(report.ar_mssd + report.ar_mspd) / 2:.3f}")
    Console(width=150).print(table)


if __name__ == "__main__":
    main()
