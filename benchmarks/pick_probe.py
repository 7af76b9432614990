"""Probe (issues 20, 24): how a box alone's refined hypotheses are told apart, RGB.

Every detection (a GT visible box, no mask, no depth) gets the coarse stage's hypotheses, each
refined the pipeline's full iterations without culling; then each refined pose is rated by every
cue the pick could use (the coarse model's probability, the weights-free scorer's edges, colour and
colour region, the network's certainty) and its error against the truth kept. `--collect` writes
them to a pickle (slow: the refiner's work for every hypothesis); without it, the pickles named are
scored for several pick rules offline: AR_MSSD / AR_MSPD of the chosen poses, and the oracle (the
hypothesis nearest the truth). A rule must hold on the held-out sets, not lmo-dev alone.

    .venv/bin/python benchmarks/pick_probe.py --collect --images 10 --out out/pick/lmo.pkl
    .venv/bin/python benchmarks/pick_probe.py --collect --dataset out/heldout202 --out out/pick/h202.pkl
    .venv/bin/python benchmarks/pick_probe.py out/pick/lmo.pkl out/pick/h202.pkl
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np

from coarse_benchmark import LMO_DEV
from estimate_benchmark import ROOT, gt_jobs
from genflow_cli.build import build_pose_estimator
from genflow_cli.coarse.scorer import BOXED, ClassicalScorer
from genflow_cli.config import PipelineConfig
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.images import read_rgb
from genflow_cli.io.results import PoseEstimate
from genflow_cli.selection import fit

CUES = ("model", "edges", "colour", "region", "certainty")


def collect(dataset_path: Path, images: int | None, out: Path) -> None:
    dataset = BopDataset(dataset_path)
    library, jobs, targets = gt_jobs(dataset, out.parent / f"jobs_{dataset_path.name}", images, with_masks=False)
    estimator = build_pose_estimator(PipelineConfig())
    classical = ClassicalScorer()
    items = []
    for job in jobs:
        image = read_rgb(job.path)
        for det in job.detections:
            model = library.get(det.obj_id)
            top = estimator.coarse.best(image, job.K, model, det.bbox)
            n = len(top.poses)
            result = estimator.refiner.refine(image, job.K, [model] * n, top.poses, None, final_scores=False)
            view, renders = estimator.coarse.rendered(image, job.K, model, det.bbox, None, result.poses)
            cues = {"model": estimator.coarse.score_poses(view, renders), "certainty": result.certainty,
                    **classical.terms(view, renders)}
            items.append(dict(scene=job.scene_id, im=job.im_id, obj=det.obj_id, poses=result.poses,
                              cues={k: np.asarray(v, np.float64) for k, v in cues.items()}))
        print(f"{dataset_path.name} scene {job.scene_id} image {job.im_id}: {len(items)} detections", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    pickle.dump(dict(dataset=str(dataset_path), targets=targets, items=items), open(out, "wb"))


def chosen_rows(items, choose) -> list[PoseEstimate]:
    rows = []
    for it in items:
        i = choose(it)
        pose = it["poses"][i]
        rows.append(PoseEstimate(it["scene"], it["im"], it["obj"], 1.0, pose[:3, :3], pose[:3, 3]))
    return rows


def cue(it, name: str) -> np.ndarray:
    """A recorded cue, or "classical": the weights-free scorer's score of a box (its BOXED mean)."""
    if name == "classical":
        return fit([it["cues"][k] for k in BOXED], weights=list(BOXED.values()))
    return it["cues"][name]


def by_weights(weights: dict[str, float]):
    def choose(it):
        names = [k for k, w in weights.items() if w]
        return int(np.argmax(fit([cue(it, k) for k in names], weights=[weights[k] for k in names])))
    return choose


RULES = {  # the pipeline's pick today (RGB, box): coarse score (the model's for a box), certainty, region 0.5
    "today (model 1, certainty 1, region 0.5)": {"model": 1, "certainty": 1, "region": 0.5},
    "model 1, certainty 1": {"model": 1, "certainty": 1},
    "model 1, certainty 1, region 1": {"model": 1, "certainty": 1, "region": 1},
    "model 1, certainty 1, region 0.5, edges 0.5": {"model": 1, "certainty": 1, "region": 0.5, "edges": 0.5},
    "model 1, certainty 1, region 0.5, colour 0.5": {"model": 1, "certainty": 1, "region": 0.5, "colour": 0.5},
    "model 1, certainty 1, edges 1, colour 0.5, region 1": {"model": 1, "certainty": 1, "edges": 1, "colour": 0.5, "region": 1},
    "model 0.5, certainty 1, region 0.5": {"model": 0.5, "certainty": 1, "region": 0.5},
    "model 1, certainty 2, region 0.5": {"model": 1, "certainty": 2, "region": 0.5},
    "certainty 1, edges 1, colour 0.5, region 1": {"certainty": 1, "edges": 1, "colour": 0.5, "region": 1},
    "certainty 2, edges 1, colour 0.5, region 1": {"certainty": 2, "edges": 1, "colour": 0.5, "region": 1},
    "certainty 1, edges 1, region 1": {"certainty": 1, "edges": 1, "region": 1},
    "certainty 1, edges 1, colour 0.5, region 0.5": {"certainty": 1, "edges": 1, "colour": 0.5, "region": 0.5},
    "certainty 1, edges 2, colour 1, region 2": {"certainty": 1, "edges": 2, "colour": 1, "region": 2},
    "model 0.5, certainty 1, edges 1, colour 0.5, region 1": {"model": 0.5, "certainty": 1, "edges": 1, "colour": 0.5, "region": 1},
    "certainty 1, edges 1": {"certainty": 1, "edges": 1},
    "model 1, certainty 1, classical 1": {"model": 1, "certainty": 1, "classical": 1},
    "model 1, certainty 1, classical 1, region 0.5": {"model": 1, "certainty": 1, "classical": 1, "region": 0.5},
    "model 1, certainty 1, classical 2": {"model": 1, "certainty": 1, "classical": 2},
    "classical 1, certainty 1, region 0.5 (the classical scorer's pick)": {"classical": 1, "certainty": 1, "region": 0.5},
    "certainty alone": {"certainty": 1},
    "model alone": {"model": 1},
    "region alone": {"region": 1},
}


def oracle(dataset: BopDataset):
    def choose(it):
        gts = [g.pose for g in dataset.gt(it["scene"], it["im"]) if g.obj_id == it["obj"]]
        err = [min(np.linalg.norm(p[:3, 3] - g[:3, 3]) + 100 * np.linalg.norm(p[:3, :3] - g[:3, :3]) for g in gts) for p in it["poses"]]
        return int(np.argmin(err))
    return choose


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("pickles", nargs="*", type=Path)
    p.add_argument("--collect", action="store_true")
    p.add_argument("--dataset", type=Path, default=LMO_DEV)
    p.add_argument("--images", type=int, default=None)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "pick" / "lmo.pkl")
    args = p.parse_args()
    if args.collect:
        collect(args.dataset, args.images, args.out)
        return
    for path in args.pickles:
        data = pickle.load(open(path, "rb"))
        dataset = BopDataset(Path(data["dataset"]))
        print(f"\n{path} ({len(data['items'])} detections)")
        for name, choose in [*((n, by_weights(w)) for n, w in RULES.items()), ("oracle (nearest the truth)", oracle(dataset))]:
            rep = evaluate(chosen_rows(data["items"], choose), dataset, data["targets"], vsd=False)
            print(f"  {name:55s} {rep.ar_mssd:.3f} / {rep.ar_mspd:.3f}, mean {(rep.ar_mssd + rep.ar_mspd) / 2:.3f}")


if __name__ == "__main__":
    main()
