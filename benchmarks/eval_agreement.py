"""`genflow eval` against the BOP toolkit's own scripts: every AR and mAP, side by side.

Run: .venv/bin/python benchmarks/eval_agreement.py --toolkit /path/to/bop_toolkit --python /path/to/python
Without --toolkit it prints only how long `evaluate` takes.

--toolkit is a checkout of github.com/thodan/bop_toolkit (never part of this project); --python a
Python that can run it (numpy<2, scipy, pypng, imageio, pillow, vispy, pyopengl, opencv, scikit-image).
Its scripts call `python`, so that interpreter's folder goes first on PATH; EGL_PLATFORM=surfaceless
lets its vispy renderer run headless for VSD.

Two datasets, both named "lmo" for the toolkit (it knows datasets by name): (a) a synthetic scene
rendered here from examples/lmo/models (depth with holes, several instances of one object, scores at
random, false positives, missed objects; object 1 given a continuous symmetry), scored with VSD, MSSD and MSPD by eval_bop19_pose.py and by
eval_bop24_pose.py; (b) lmo-dev (../shared/data/lmo-dev) with its ground truth perturbed, scored with
MSSD and MSPD (it has depth for one image only) by the toolkit's eval_calc_errors.py and
eval_calc_scores.py as eval_bop19_pose.py runs them, and by eval_bop24_pose.py; plus its image 3 alone
(which has depth) with all three. Prints one table; --limit 0.005 fails the run beyond that.
Then a table of `evaluate`'s speed: thousands of estimates without VSD, and VSD per estimate.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table
from scipy.spatial.transform import Rotation

from genflow_cli.eval import evaluate
from genflow_cli.io.bop import (
    BopDataset, CameraInfo, GtInfo, GtInstance, Target, read_camera, read_models_info, targets_from_gt,
)
from genflow_cli.io.bop_write import (
    write_camera, write_models_info, write_scene_camera, write_scene_gt, write_scene_gt_info, write_targets,
)
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from genflow_cli.render import get_renderer

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "lmo"
LMO_DEV = ROOT.parent / "shared" / "data" / "lmo-dev"
SCENE = 2  # the toolkit knows LM-O's test split as scene 2 only
NOISE = [(0.5, 1.0), (3.0, 8.0), (15.0, 30.0)]  # rotation std per axis (deg), translation std (mm; x3 in z)


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def make_synthetic(root: Path, n_images: int, seed: int) -> None:
    """A BOP-layout scene of LM-O objects at random poses: depth (mm, holes), scene_gt(+_info), targets."""
    rng = np.random.default_rng(seed)
    cam = read_camera(EXAMPLE / "camera.json")
    width, height = cam.width, cam.height
    library = MeshLibrary(EXAMPLE / "models")
    renderer = get_renderer()
    scene_dir = root / "test" / f"{SCENE:06d}"
    (scene_dir / "depth").mkdir(parents=True)
    (scene_dir / "rgb").mkdir()
    # Object 1 gets a continuous symmetry about its z axis (not true of the ape, but both sides
    # read the same models_info.json): it exercises the 315 sampled turns.
    infos = read_models_info(EXAMPLE / "models" / "models_info.json")
    infos[1].symmetries_continuous = [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    for name in ("models", "models_eval"):
        shutil.copytree(EXAMPLE / "models", root / name)
        write_models_info(root / name / "models_info.json", infos)
    write_camera(root / "camera.json", cam)
    scene_gt, scene_info, scene_cam = {}, {}, {}
    for im_id in range(n_images):
        objs = list(rng.choice(library.obj_ids, size=rng.integers(3, 6), replace=False))
        objs += [objs[0]] * int(rng.integers(0, 2))  # sometimes a second instance of one object
        gts = []
        for obj_id in objs:
            z = rng.uniform(600, 1100)
            u, v = rng.uniform(80, width - 80), rng.uniform(80, height - 80)
            t = np.linalg.inv(cam.K) @ np.array([u, v, 1.0]) * z
            gts.append(GtInstance(int(obj_id), Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), t))
        models = [library.get(g.obj_id) for g in gts]
        poses = np.stack([_pose(g.R, g.t) for g in gts])
        scene = renderer.render_scene(models, poses, cam.K, width, height)
        infos = []
        for k, (model, pose) in enumerate(zip(models, poses)):
            alone = renderer.render(model, pose, cam.K, width, height).mask[0]
            visible = scene.instance == k
            ys, xs = np.nonzero(alone)
            box = [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)] if len(xs) else [-1, -1, -1, -1]
            vys, vxs = np.nonzero(visible)
            vbox = [int(vxs.min()), int(vys.min()), int(np.ptp(vxs) + 1), int(np.ptp(vys) + 1)] if len(vxs) else [-1, -1, -1, -1]
            infos.append(GtInfo(tuple(box), tuple(vbox), float(visible.sum() / max(alone.sum(), 1)),
                                int(alone.sum()), int(alone.sum()), int(visible.sum())))
        depth = np.round(scene.depth).astype(np.uint16)
        depth[rng.random(depth.shape) < 0.03] = 0  # missing measurements (the BOP'19 rule keeps them visible)
        cv2.imwrite(str(scene_dir / "depth" / f"{im_id:06d}.png"), depth)
        cv2.imwrite(str(scene_dir / "rgb" / f"{im_id:06d}.png"), scene.rgb[..., ::-1])
        scene_gt[im_id], scene_info[im_id] = gts, infos
        scene_cam[im_id] = CameraInfo(cam.K, 1.0)
    write_scene_gt(scene_dir / "scene_gt.json", scene_gt)
    write_scene_gt_info(scene_dir / "scene_gt_info.json", scene_info)
    write_scene_camera(scene_dir / "scene_camera.json", scene_cam)
    targets = targets_from_gt(SCENE, scene_gt, scene_info)
    write_targets(root / "test_targets_bop19.json", targets)
    write_targets(root / "test_targets_bop24.json", [Target(SCENE, i) for i in sorted(scene_gt)])


def copy_lmo_dev(root: Path, im_ids: list[int] | None = None) -> None:
    """lmo-dev as the toolkit wants it (models_eval/, a BOP'24 targets file), optionally a subset."""
    shutil.copytree(LMO_DEV, root, ignore=shutil.ignore_patterns("README.md"))
    shutil.copytree(root / "models", root / "models_eval")
    targets = BopDataset(root).targets("bop19")
    if im_ids is not None:
        targets = [t for t in targets if t.im_id in im_ids]
        write_targets(root / "test_targets_bop19.json", targets)
    write_targets(root / "test_targets_bop24.json", list(dict.fromkeys(Target(t.scene_id, t.im_id) for t in targets)))


def _pose(R, t) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, t
    return P


def perturbed_results(dataset: BopDataset, rot_deg: float, t_mm: float, seed: int) -> list[PoseEstimate]:
    """Noisy ground truth with random scores; some instances missed, some estimated twice, and
    false positives of objects present and absent."""
    rng = np.random.default_rng(seed)
    obj_ids = sorted(dataset.models_info())
    out = []
    for scene_id in dataset.scene_ids():
        for im_id, gts in dataset.scene_gt(scene_id).items():
            time_s = float(rng.uniform(0.5, 2.0))
            rows = []
            for gt in gts:
                for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
                    noise = Rotation.from_euler("xyz", rng.normal(0, rot_deg, 3), degrees=True).as_matrix()
                    t = gt.t + rng.normal(0, t_mm, 3) * np.array([1, 1, 3])
                    rows.append((gt.obj_id, noise @ gt.R, t))
            for _ in range(int(rng.integers(0, 3))):
                gt = gts[int(rng.integers(len(gts)))]
                obj_id = int(rng.choice(obj_ids)) if rng.random() < 0.5 else gt.obj_id
                rows.append((obj_id, Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(),
                             gt.t + rng.normal(0, 60, 3)))
            for obj_id, R, t in rows:
                out.append(PoseEstimate(scene_id, im_id, obj_id, float(rng.uniform(0.05, 1.0)), R, t, time_s))
    return out


# ----------------------------------------------------------------------------------------------
# The toolkit
# ----------------------------------------------------------------------------------------------


class Toolkit:
    """Runs the toolkit's scripts on datasets under `datasets` and results under `results`."""

    def __init__(self, toolkit: Path, python: Path, work: Path):
        self.toolkit, self.work = toolkit, work
        self.datasets, self.results, self.eval = work / "datasets", work / "results", work / "eval"
        for d in (self.datasets, self.results, self.eval):
            d.mkdir(parents=True, exist_ok=True)
        self.env = {
            **os.environ,
            "PATH": f"{Path(python).parent}{os.pathsep}{os.environ['PATH']}",
            "PYTHONPATH": str(toolkit),
            "BOP_PATH": str(self.datasets),
            "BOP_RESULTS_PATH": str(self.results),
            "BOP_EVAL_PATH": str(self.eval),
            "EGL_PLATFORM": "surfaceless",
        }

    def _run(self, script: str, *args: str) -> None:
        cmd = ["python", str(self.toolkit / "scripts" / script), *args]
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")

    def bop19(self, name: str) -> dict:
        self._run("eval_bop19_pose.py", f"--result_filenames={name}", "--renderer_type=vispy", "--num_workers=1")
        scores = json.loads((self.eval / Path(name).stem / "scores_bop19.json").read_text())
        return {k: scores[f"bop19_average_recall_{k}"] for k in ("vsd", "mssd", "mspd")} | {
            "ar": scores["bop19_average_recall"], "time": scores["bop19_average_time_per_image"]}

    def bop19_without_vsd(self, name: str) -> dict:
        """AR_MSSD and AR_MSPD by eval_calc_errors.py + eval_calc_scores.py with the arguments and
        thresholds eval_bop19_pose.py gives them (it would insist on VSD, which needs every depth)."""
        out = {}
        thresholds = {"mssd": np.arange(0.05, 0.51, 0.05), "mspd": np.arange(5, 51, 5)}
        for kind, ths in thresholds.items():
            self._run("eval_calc_errors.py", "--n_top=-1", f"--error_type={kind}", f"--result_filenames={name}",
                      "--renderer_type=vispy", f"--results_path={self.results}", f"--eval_path={self.eval}",
                      "--targets_filename=test_targets_bop19.json", "--max_sym_disc_step=0.01",
                      "--skip_missing=1", "--num_workers=1")
            sign = f"error={kind}_ntop=-1"
            recalls = []
            for th in ths:
                self._run("eval_calc_scores.py", f"--error_dir_paths={Path(name).stem}/{sign}",
                          f"--eval_path={self.eval}", "--targets_filename=test_targets_bop19.json",
                          "--visib_gt_min=-1", f"--correct_th_{kind}={th}")
                score_file = self.eval / Path(name).stem / sign / f"scores_th={th:.3f}_min-visib=-1.000.json"
                recalls.append(json.loads(score_file.read_text())["recall"])
            out[kind] = float(np.mean(recalls))
        return out

    def bop24(self, name: str) -> dict:
        self._run("eval_bop24_pose.py", f"--result_filenames={name}", "--num_workers=1")
        scores = json.loads((self.eval / Path(name).stem / "scores_bop24.json").read_text())
        return {"map": scores["bop24_mAP"], "map_mssd": scores["bop24_mAP_mssd"], "map_mspd": scores["bop24_mAP_mspd"]}


# ----------------------------------------------------------------------------------------------
# The comparison
# ----------------------------------------------------------------------------------------------


def compare(tk: Toolkit, dataset_root: Path, label: str, name: str, results, with_vsd: bool) -> list[tuple]:
    """Rows (case, metric, ours, toolkit, |difference|, our seconds) for one results file."""
    shutil.rmtree(tk.eval / Path(name).stem, ignore_errors=True)
    write_results(tk.results / name, results)
    start = time.perf_counter()
    report = evaluate(read_results(tk.results / name), BopDataset(dataset_root), vsd=with_vsd)
    ours_s = time.perf_counter() - start
    theirs = tk.bop19(name) if with_vsd else tk.bop19_without_vsd(name)
    theirs |= tk.bop24(name)
    ours = {"vsd": report.ar_vsd, "mssd": report.ar_mssd, "mspd": report.ar_mspd, "ar": report.ar,
            "map": report.map, "map_mssd": report.map_mssd, "map_mspd": report.map_mspd}
    if with_vsd:
        ours["time"], theirs["time"] = report.time_per_image, theirs["time"]
    rows = []
    for key in ("vsd", "mssd", "mspd", "ar", "map_mssd", "map_mspd", "map", "time"):
        if key in theirs and ours.get(key) is not None and not (key == "ar" and not with_vsd):
            rows.append((label, key, ours[key], theirs[key], abs(ours[key] - theirs[key]), ours_s))
    return rows


def speed(console: Console, work: Path) -> None:
    """Seconds of `evaluate` on many estimates (30 noisy ones per instance) without and with VSD."""
    table = Table(title="evaluate() speed")
    for col in ("dataset", "estimates", "VSD", "seconds", "ms per estimate"):
        table.add_column(col, justify="right")
    root = work / "speed-synthetic"
    if not root.exists():
        make_synthetic(root, 4, seed=2)
    cases = [("synthetic (4 images)", root)] + ([("lmo-dev (20 images)", LMO_DEV)] if LMO_DEV.is_dir() else [])
    for name, ds_root in cases:
        dataset = BopDataset(ds_root)
        rows = [r for seed in range(30) for r in perturbed_results(dataset, 3.0, 8.0, seed=100 + seed)]
        for r in rows:
            r.time = 1.0  # one time per image, as BOP requires
        with_depth = all(dataset.has_depth(t.scene_id, t.im_id) for t in dataset.targets())
        many = [Target(t.scene_id, t.im_id, t.obj_id, 30 * t.inst_count) for t in dataset.targets()]  # score all
        for vsd in (False, True) if with_depth else (False,):
            start = time.perf_counter()
            report = evaluate(rows, dataset, many, vsd=vsd)
            secs = time.perf_counter() - start
            table.add_row(name, str(report.n_est), "yes" if vsd else "no", f"{secs:.1f}", f"{1000 * secs / report.n_est:.2f}")
    console.print(table)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--toolkit", type=Path, default=None, help="checkout of thodan/bop_toolkit")
    parser.add_argument("--python", type=Path, default=Path(sys.executable), help="a Python that runs the toolkit")
    parser.add_argument("--images", type=int, default=12, help="images of the synthetic scene")
    parser.add_argument("--limit", type=float, default=0.005, help="largest difference allowed")
    parser.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="eval-agreement-"))
    console = Console(width=110)
    console.print(f"{platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
                  f"{datetime.datetime.now():%Y-%m-%d %H:%M}")
    if args.toolkit is None:
        speed(console, work)
        return 0
    rows = []
    cases = [("synthetic", lambda root: make_synthetic(root, args.images, seed=1), True)]
    if LMO_DEV.is_dir():
        cases += [("lmo-dev", lambda root: copy_lmo_dev(root), False),
                  ("lmo-dev im 3", lambda root: copy_lmo_dev(root, [3]), True)]
    else:
        console.print(f"{LMO_DEV} not found: lmo-dev cases skipped")
    for case, make, with_vsd in cases:
        tk = Toolkit(args.toolkit, args.python, work / case.replace(" ", "-"))
        root = tk.datasets / "lmo"
        make(root)
        dataset = BopDataset(root)
        for level, (rot, trans) in enumerate(NOISE):
            name = f"noise{level}_lmo-test.csv"
            label = f"{case}, {rot:g} deg / {trans:g} mm"
            console.print(f"running {label} ...")
            rows += compare(tk, root, label, name, perturbed_results(dataset, rot, trans, seed=10 + level), with_vsd)
    table = Table(title="genflow eval vs BOP toolkit")
    for col in ("case", "metric", "genflow", "toolkit", "|diff|", "genflow s"):
        table.add_column(col, justify="right")
    for case, key, ours, theirs, diff, secs in rows:
        table.add_row(case, key, f"{ours:.4f}", f"{theirs:.4f}", f"{diff:.1e}", f"{secs:.1f}")
    console.print(table)
    worst = max(r[4] for r in rows if r[1] != "time")
    console.print(f"largest difference {worst:.1e} (limit {args.limit}); work folder {work}")
    speed(console, work)
    return 0 if worst <= args.limit else 1


if __name__ == "__main__":
    sys.exit(main())
