"""The whole pipeline on a BOP dataset (default lmo-dev) from ground-truth boxes: `genflow bop-csv`
on a detection file made from the ground truth, scored with `genflow eval`.

Detections: each BOP'19 target's visible box (scene_gt_info's bbox_visib), score 1, and with --masks
its visible mask (the GT render z-buffered against the other annotated objects), as CNOS-style
detectors give. Prints AR_MSSD, AR_MSPD (and AR_VSD / AR where the images have depth) and the
seconds per image, for each --hypotheses value asked for: the command's wall time over the images,
and the CSV's (an image's time in its worker: with bop-csv's workers, several at once).

    .venv/bin/python benchmarks/estimate_benchmark.py --masks
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --coarse-search 0   # no local search after the templates' (or the 2M's) candidates
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --mask-margin 4   # a sloppier detector's masks
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --rough-masks   # boundaries 1-3 px off, rough (SAM/CNOS-like)
    .venv/bin/python benchmarks/estimate_benchmark.py --images 8   # boxes only, the first 8 target images
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --refine-whole-crop   # the refiner ignores the masks
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --hypotheses 1 10 --backend classical
    .venv/bin/python benchmarks/estimate_benchmark.py --scorer classical   # boxes scored weights-free, not by the coarse model
    .venv/bin/python benchmarks/estimate_benchmark.py --masks --scorer learned --coarse-checkpoint out/coarse.pt
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from coarse_benchmark import LMO_DEV, detections
from genflow_cli.config import SCORERS, PipelineConfig, RefineConfig, SearchConfig
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.detections import Detection, write_detections
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import read_results
from genflow_cli.geometry.camera import grown
from genflow_cli.synth.detector_masks import rough_mask
from machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]


def target_images(dataset: BopDataset, images: int | None = None) -> set[tuple[int, int]]:
    """(scene_id, im_id) of the dataset's target images, the first `images` of them if given."""
    return set(sorted({(t.scene_id, t.im_id) for t in dataset.targets()})[:images])


def write_gt_detections(dataset: BopDataset, out: Path, with_masks: bool, margin: int = 0, rough: bool = False,
                        seed: int = 0, images: int | None = None) -> int:
    """A detection per BOP'19 target instance from the ground truth: its visible box or, with
    `with_masks`, its visible mask grown by `margin` px (shrunk if negative) and, with `rough`, given
    a rough boundary (`rough_mask`, drawn from `seed`), the box the mask's extent. `images`: only
    the first that many target images (bop-csv then runs on those alone)."""
    found = []
    rng = np.random.default_rng(seed)
    keep = target_images(dataset, images)
    for scene_id, im_id, _, _, g, box, mask in detections(dataset, MeshLibrary(dataset.models_dir()), with_masks):
        if (scene_id, im_id) not in keep:
            continue
        mask = None if mask is None else grown(mask, margin)
        if mask is not None and rough:
            mask = rough_mask(mask, rng)
        if mask is not None and mask.any():  # (a shrunk sliver may be empty: the box alone then)
            found.append(Detection.from_mask(mask, g.obj_id, scene_id, im_id))
        else:
            found.append(Detection(scene_id, im_id, g.obj_id, tuple(float(v) for v in box)))
    write_detections(out, found)
    return len(found)


def gt_jobs(dataset: BopDataset, out: Path, images: int | None = None, with_masks: bool = True, margin: int = 0,
            rough: bool = False):
    """(mesh library, bop-csv's jobs, BOP'19 targets) for GT boxes and visible masks (or boxes alone,
    or masks made worse: `write_gt_detections`) written into `out` (made): the in-process pipeline
    benchmarks' common start."""
    from genflow_cli.pipeline import prepare_bop_jobs

    library = MeshLibrary(dataset.models_dir())
    out.mkdir(parents=True, exist_ok=True)
    detections = out / "gt_detections.json"
    write_gt_detections(dataset, detections, with_masks=with_masks, margin=margin, rough=rough, images=images)
    jobs = prepare_bop_jobs(dataset, detections, library)
    done = {(j.scene_id, j.im_id) for j in jobs}
    return library, jobs, [t for t in dataset.targets() if (t.scene_id, t.im_id) in done]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--masks", action="store_true", help="give the detections visible masks")
    parser.add_argument("--mask-margin", type=int, default=0, help="grow the masks by this many pixels (shrink if negative), as a worse detector")
    parser.add_argument("--rough-masks", action="store_true", help="with --masks: give the masks a rough boundary, 1-3 px off (rough_mask)")
    parser.add_argument("--mask-seed", type=int, default=0, help="seed of --rough-masks")
    parser.add_argument("--images", type=int, default=None, help="only the first N target images (a quicker, noisier figure)")
    parser.add_argument("--hypotheses", type=int, nargs="+", default=[None],
                        help="n per detection, each value a run (default: bop-csv's, which differ with and without templates)")
    parser.add_argument("--backend", default="genflow")
    parser.add_argument("--checkpoint", type=Path, default=None, help="GenFlow checkpoint (default: the shipped one)")
    parser.add_argument("--scorer", default=PipelineConfig.scorer, choices=SCORERS)
    parser.add_argument("--coarse-checkpoint", type=Path, default=None, help="coarse model for --scorer learned or auto")
    parser.add_argument("--iterations", type=int, default=RefineConfig.iterations)
    parser.add_argument("--coarse-search", type=int, default=SearchConfig.rounds, help="rounds of the coarse stage's local search (0: none)")
    parser.add_argument("--refine-whole-crop", action="store_true", help="the refiner sees the whole crop, not the image within the mask")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "estimate_benchmark")
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    tag = f"_masks{args.mask_margin:+d}{f'_rough{args.mask_seed}' if args.rough_masks else ''}" if args.masks else ""
    tag += "" if args.images is None else f"_first{args.images}"
    dets = args.out / f"gt_detections{tag}.json"
    n = write_gt_detections(dataset, dets, args.masks, args.mask_margin, args.rough_masks, args.mask_seed, args.images)
    rough = ", rough" if args.rough_masks else ""
    subset = "" if args.images is None else f" (first {args.images} images)"
    table = Table(title=f"genflow bop-csv on {args.dataset.name}{subset}, {n} detections from GT boxes{f' and masks (grown {args.mask_margin:+d} px{rough})' if args.masks else ''}, "
                        f"refiner sees {'the whole crop' if args.refine_whole_crop else 'the masked crop'}, backend {args.backend}, scorer {args.scorer}, "
                        f"coarse search {args.coarse_search} rounds ({cpu_model()}, {datetime.date.today()})")
    for col in ("hypotheses", "AR_MSSD", "AR_MSPD", "AR_VSD", "AR", "wall s/image", "CSV s/image"):
        table.add_column(col, justify="right")
    for hyps in args.hypotheses:
        out_dir = args.out / f"h{hyps or 'default'}{tag}{'_whole' if args.refine_whole_crop else ''}_{args.backend}_{args.scorer}_s{args.coarse_search}"
        csv = out_dir / "genflow_bench-test.csv"
        if csv.exists():
            csv.unlink()
        cmd = [sys.executable, "-m", "genflow_cli", "bop-csv", str(args.dataset), "--detections", str(dets), "--out-dir", str(out_dir),
               "--dataset-name", "bench", "--iterations", str(args.iterations), "--backend", args.backend,
               "--scorer", args.scorer, "--coarse-search", str(args.coarse_search)] + (["--refine-whole-crop"] if args.refine_whole_crop else [])
        cmd += [] if hyps is None else ["--hypotheses", str(hyps)]
        for flag, value in (("--checkpoint", args.checkpoint), ("--coarse-checkpoint", args.coarse_checkpoint)):
            cmd += [] if value is None else [flag, str(value)]
        start = time.perf_counter()
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - start
        results = read_results(csv)
        keep = target_images(dataset, args.images)
        report = evaluate(results, dataset, [t for t in dataset.targets() if (t.scene_id, t.im_id) in keep])
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        per_image = {(r.scene_id, r.im_id): r.time for r in results}  # an image's time in its worker
        table.add_row("default" if hyps is None else str(hyps), fmt(report.ar_mssd), fmt(report.ar_mspd), fmt(report.ar_vsd), fmt(report.ar),
                      f"{wall / len(per_image):.1f}", f"{sum(per_image.values()) / len(per_image):.1f}")
        Console().print(table)


if __name__ == "__main__":
    main()
