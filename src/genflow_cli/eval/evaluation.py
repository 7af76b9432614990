"""`evaluate`: a results list on a BOP dataset split -> `EvalReport` (BOP'19 AR, BOP'24 mAP).

It selects the estimates each protocol scores, computes every error it needs once (MSSD and MSPD
batched per object, VSD per estimate with depth renderings from the project's renderer) and hands
them to `recall` (BOP'19) and `ap` (BOP'24). Images are taken in the order of the targets file,
grouped by scene, as the toolkit does: the order breaks ties in score for the precision curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError
from ..geometry.poses import pose_matrix
from ..io.bop import BopDataset, GtInstance, ModelInfo, Target, targets_from_gt
from ..io.images import image_size
from ..io.meshes import MeshLibrary
from ..io.results import PoseEstimate, check_consistent_times
from ..io.validate import pose_problem
from .ap import AP_KINDS, MAX_ESTIMATES_PER_IMAGE, DetectionErrors, mean_ap
from .errors import VSD_DELTA, VSD_TAUS, mspd, mssd, sphere_projections_overlap, spheres_overlap
from .errors import vsd as vsd_error
from .matching import score_order
from .recall import TargetErrors, recalls, valid_ground_truth
from .report import EvalReport, ObjectScores
from .symmetries import symmetry_transformations

REFERENCE_WIDTH = 640.0  # MSPD thresholds are in pixels of an image this wide
# The toolkit's renderer puts pixel centres on half-integers, ours on integers (as OpenCV): VSD
# renders with the principal point moved by this much so that its masks land where BOP's do.
BOP_RENDER_SHIFT = -0.5

Progress = Callable[[int, int], None]


@dataclass
class _Image:
    """One target image: its ground truth, their visible fractions, its camera and its size (pixels)."""

    scene_id: int
    im_id: int
    gts: list[GtInstance]
    visib_fract: np.ndarray
    K: np.ndarray
    width: int
    height: int

    def gt_ids(self, obj_id: int) -> list[int]:
        return [g for g, gt in enumerate(self.gts) if gt.obj_id == obj_id]


Selection = list[tuple[_Image, int, list[int], list[int]]]  # (image, obj_id, its gt ids, estimate indices)


def check_results(results: Sequence[PoseEstimate], dataset: BopDataset, obj_ids, path: Path | None,
                  line_numbers: Sequence[int] | None) -> None:
    """InputError for rows the dataset cannot score: unknown objects, scenes or images, poses that
    `pose_problem` refuses or behind the camera, a non-finite score, a row repeated, or rows of one
    image with different times. A row is named by its line in the file (`line_numbers`, as the CSV
    reader names them), else by its place in `results` (estimate 1, 2, ...). Scores may be any
    finite number: BOP leaves their range to the method and only ranks by them."""
    known = set(obj_ids)
    unknown = sorted({e.obj_id for e in results} - known)
    if unknown:
        raise InputError(path, f"rows for obj_id {', '.join(map(str, unknown))}, which the dataset does not have "
                               f"(its objects: {', '.join(map(str, sorted(known)))})")
    scenes = set(dataset.scene_ids()) if results else set()
    for scene_id in sorted({e.scene_id for e in results}):
        if scene_id not in scenes:
            raise InputError(path, f"rows for scene {scene_id}, which {dataset.split_dir} does not have")
        im_ids = set(dataset.scene_gt(scene_id))
        missing = sorted({e.im_id for e in results if e.scene_id == scene_id} - im_ids)
        if missing:
            raise InputError(path, f"rows for scene {scene_id} image {missing[0]}, which its scene_gt.json does not list")
    names = [f"line {n}" for n in line_numbers] if line_numbers is not None else [f"estimate {n + 1}" for n in range(len(results))]
    first: dict[tuple, str] = {}
    for name, e in zip(names, results):
        row = f"{name} (scene {e.scene_id}, image {e.im_id}, obj {e.obj_id})"
        problem = pose_problem(e.R, e.t) or (None if np.isfinite(e.score) else "the score must be finite")
        if problem is not None:
            raise InputError(path, f"{row}: {problem}")
        if e.t[2] <= 0:  # its projection can still land on the object's, and MSPD would count it correct
            raise InputError(path, f"{row}: t's z is {e.t[2]:g} mm: the object must be in front of the camera (z > 0)")
        key = (e.scene_id, e.im_id, e.obj_id, e.score, e.R.tobytes(), e.t.tobytes())
        if key in first:  # a file appended to twice: BOP'24 would count every copy as a false positive
            raise InputError(path, f"{name} repeats {first[key]} (scene {e.scene_id}, image {e.im_id}, "
                                   f"obj {e.obj_id}, same score and pose)")
        first[key] = name
    check_consistent_times(results, path)


def check_targets(targets: Sequence[Target], path: Path | None) -> None:
    """InputError (naming the targets file `path`) for targets that would score silently wrong: none
    at all, an inst_count below 1 (no ground truth counts, AR 0), or a target listed twice (its
    ground truth counted twice; the toolkit keys its targets by image and object)."""
    if not targets:
        raise InputError(path, "lists no targets")
    seen: dict[tuple[int, int, int | None], int] = {}
    for n, t in enumerate(targets):
        if t.inst_count is not None and t.inst_count < 1:
            raise InputError(path, f"target {n}: inst_count must be at least 1, got {t.inst_count}")
        key = (t.scene_id, t.im_id, t.obj_id)
        if key in seen:
            raise InputError(path, f"target {n} repeats target {seen[key]} (scene {t.scene_id}, image {t.im_id}"
                                   + (f", obj {t.obj_id})" if t.obj_id is not None else ")"))
        seen[key] = n


def _time_per_image(results: Sequence[PoseEstimate]) -> float:
    """Mean time over the images of the results (BOP: -1 when any row has no time)."""
    if not results or any(e.time < 0 for e in results):
        return -1.0
    times = {}
    for e in results:
        times.setdefault((e.scene_id, e.im_id), e.time)
    return float(np.mean(list(times.values())))


def _localization_targets(dataset: BopDataset, targets: Sequence[Target]) -> list[Target]:
    """BOP'19 targets; a BOP'24 list (images only) gets them from the ground truth as BOP makes them."""
    if all(t.obj_id is not None for t in targets):
        return list(targets)
    out = []
    for scene_id, im_ids in _images_by_scene(targets).items():
        gts = {i: dataset.gt(scene_id, i) for i in im_ids}
        infos = {i: dataset.scene_gt_info(scene_id)[i] for i in im_ids}
        out.extend(targets_from_gt(scene_id, gts, infos))
    return out


def _images_by_scene(targets: Sequence[Target]) -> dict[int, list[int]]:
    """{scene: [im_id, ..]} in first-appearance order, as the toolkit nests its targets."""
    out: dict[int, list[int]] = {}
    for t in targets:
        ims = out.setdefault(t.scene_id, [])
        if t.im_id not in ims:
            ims.append(t.im_id)
    return out


def _load_image(dataset: BopDataset, scene_id: int, im_id: int) -> _Image:
    gts = dataset.gt(scene_id, im_id)
    infos = dataset.scene_gt_info(scene_id).get(im_id)
    if infos is None or len(infos) != len(gts):
        raise InputError(dataset.scene_dir(scene_id) / "scene_gt_info.json",
                         f"image {im_id}: needs one entry per annotation of scene_gt.json ({len(gts)})")
    cam = dataset.image_camera(scene_id, im_id)
    size = (cam.width, cam.height) if cam.width is not None else image_size(dataset.image_path(scene_id, im_id))
    return _Image(scene_id, im_id, gts, np.array([i.visib_fract for i in infos]), cam.K, int(size[0]), int(size[1]))


def _by_score(indices: list[int], results: Sequence[PoseEstimate]) -> list[int]:
    order = score_order([results[i].score for i in indices])
    return [indices[k] for k in order]


class _PairErrors:
    """MSSD / diameter and MSPD x 640 / width of estimate index vs ground-truth id, computed once,
    batched per object, for every pair that either protocol asks for."""

    def __init__(self) -> None:
        self.wanted: dict[int, list[tuple[int, _Image, int]]] = {}
        self.values: dict[tuple[int, int], tuple[float, float]] = {}

    def want(self, est_indices: list[int], obj_id: int, image: _Image, gt_ids: list[int]) -> None:
        self.wanted.setdefault(obj_id, []).extend((i, image, g) for i in est_indices for g in gt_ids)

    def compute(self, results, vertices: Callable[[int], np.ndarray], infos: dict[int, ModelInfo]) -> None:
        for obj_id, pairs in self.wanted.items():
            pairs = list({(i, g): (i, im, g) for i, im, g in pairs}.values())
            if not pairs:
                continue
            info = infos[obj_id]
            syms = symmetry_transformations(info)
            pts = vertices(obj_id)
            R_e = np.stack([results[i].R for i, _, _ in pairs])
            t_e = np.stack([results[i].t for i, _, _ in pairs])
            R_g = np.stack([im.gts[g].R for _, im, g in pairs])
            t_g = np.stack([im.gts[g].t for _, im, g in pairs])
            K = np.stack([im.K for _, im, _ in pairs])
            width = np.array([im.width for _, im, _ in pairs], np.float64)
            e_mssd = np.full(len(pairs), np.inf)
            near = spheres_overlap(t_e, t_g, info.diameter)
            if near.any():
                e_mssd[near] = mssd(R_e[near], t_e[near], R_g[near], t_g[near], pts, syms)
            e_mspd = mspd(R_e, t_e, R_g, t_g, K, pts, syms) * (REFERENCE_WIDTH / width)
            for n, (i, _, g) in enumerate(pairs):
                self.values[(i, g)] = (e_mssd[n] / info.diameter, e_mspd[n])

    def matrix(self, est_indices: list[int], gt_ids: list[int]) -> dict[str, np.ndarray]:
        v = np.array([[self.values[(i, g)] for g in gt_ids] for i in est_indices], np.float64)
        v = v.reshape(len(est_indices), len(gt_ids), 2)
        return {"mssd": v[..., 0], "mspd": v[..., 1]}


def _vsd_errors(
    renderer,
    dataset: BopDataset,
    results: Sequence[PoseEstimate],
    selected: Selection,
    meshes: MeshLibrary,
    infos: dict[int, ModelInfo],
    progress: Progress | None,
) -> dict[tuple[int, int, int, int], np.ndarray]:
    """{(scene, image, obj, est index) -> (n_gt, taus)} VSD of the BOP'19 estimates against each
    ground truth of their object, rendering depth with `renderer` (the project's)."""
    total = sum(len(ests) * len(gt_ids) for _, _, gt_ids, ests in selected)
    done = 0
    out: dict[tuple[int, int, int, int], np.ndarray] = {}
    depth_key, depth = None, None
    for image, obj_id, gt_ids, ests in selected:
        if not gt_ids:  # a target whose object the image does not show
            out.update({(image.scene_id, image.im_id, obj_id, i): np.ones((0, len(VSD_TAUS))) for i in ests})
        if not ests or not gt_ids:
            continue
        if depth_key != (image.scene_id, image.im_id):
            depth_key, depth = (image.scene_id, image.im_id), dataset.load_depth(image.scene_id, image.im_id)
        h, w = depth.shape
        model, info = meshes.get(obj_id), infos[obj_id]
        gt_poses = pose_matrix([image.gts[g].R for g in gt_ids], [image.gts[g].t for g in gt_ids])
        K_bop = image.K + np.array([[0, 0, BOP_RENDER_SHIFT], [0, 0, BOP_RENDER_SHIFT], [0, 0, 0]])
        gt_depth = renderer.render(model, gt_poses, K_bop, w, h).depth
        est_poses = pose_matrix([results[i].R for i in ests], [results[i].t for i in ests])
        est_depth = renderer.render(model, est_poses, K_bop, w, h).depth
        for n, i in enumerate(ests):
            errors = np.ones((len(gt_ids), len(VSD_TAUS)))
            t_gt = np.stack([image.gts[g].t for g in gt_ids])
            overlap = sphere_projections_overlap(np.broadcast_to(results[i].t, t_gt.shape), t_gt, info.diameter / 2)
            for m in np.flatnonzero(overlap):
                errors[m] = vsd_error(depth, est_depth[n], gt_depth[m], image.K, info.diameter, VSD_DELTA, VSD_TAUS)
            out[(image.scene_id, image.im_id, obj_id, i)] = errors
            done += len(gt_ids)
            if progress is not None:
                progress(done, total)
    return out


def _vsd_images(dataset: BopDataset, images: list[_Image], want_vsd: bool) -> tuple[set[tuple[int, int]], str | None]:
    """The images VSD is scored on, those with depth (VSD compares renders with the sensor's depth),
    and why it is not scored on all of them (None if it is)."""
    if not want_vsd:
        return set(), "VSD not requested"
    missing = [im for im in images if not dataset.has_depth(im.scene_id, im.im_id)]
    with_depth = {(im.scene_id, im.im_id) for im in images} - {(im.scene_id, im.im_id) for im in missing}
    if not with_depth:
        return set(), "the dataset has no depth images"
    if missing:
        return with_depth, (f"{len(missing)} of {len(images)} target images have no depth, e.g. scene {missing[0].scene_id} "
                            f"image {missing[0].im_id}")
    return with_depth, None


def check_depth_sizes(dataset: BopDataset, images: Sequence[_Image]) -> None:
    """InputError for a depth image of another size than its image (camera.json's, else its RGB's):
    VSD renders the model at the image's size, and a depth of another size scores as no overlap."""
    for im in images:
        depth = dataset.depth_path(im.scene_id, im.im_id)
        found = image_size(depth)
        if found != (im.width, im.height):
            raise InputError(depth, f"depth image is {found[0]}x{found[1]} but its image is {im.width}x{im.height}")


def evaluate(
    results: Sequence[PoseEstimate],
    dataset: BopDataset,
    targets: Sequence[Target] | None = None,
    *,
    vsd: bool = True,
    only_present: bool = False,
    results_path: str | Path | None = None,
    targets_path: str | Path | None = None,
    line_numbers: Sequence[int] | None = None,
    progress: Progress | None = None,
) -> EvalReport:
    """Score pose estimates on a BOP dataset split as the BOP toolkit does.

    targets: BOP'19 targets (default: the dataset's test_targets_bop19.json, else _bop24.json); a
    BOP'24 list of images gets its BOP'19 targets from the ground truth (visib_fract >= 0.1). Both
    protocols score the same images. vsd=False skips VSD (slow: two renderings per estimate); so
    does a dataset without depth, and the report then says AR is the mean of MSSD and MSPD. Where
    only some images have depth, VSD is scored on those, and the report says on how many.
    only_present: score only the target images the results have rows for (by default the others
    count too, as misses, as BOP counts them). progress(done, total) is called while VSD runs.
    Bad input raises InputError naming `results_path`, a bad row by its line (`line_numbers`: the
    rows' lines in that file; by default its place in `results`), and bad targets `targets_path`
    (by default the dataset's targets file)."""
    results = list(results)
    path = Path(results_path) if results_path is not None else None
    infos = dataset.models_info(eval=True)
    obj_ids = sorted(infos)
    check_results(results, dataset, obj_ids, path, line_numbers)
    if targets is None:
        targets, targets_path = dataset.targets(), dataset.targets_path()
    targets = list(targets)
    check_targets(targets, Path(targets_path) if targets_path is not None else None)
    if only_present:
        n_images = len({(t.scene_id, t.im_id) for t in targets})
        present = {(e.scene_id, e.im_id) for e in results}
        targets = [t for t in targets if (t.scene_id, t.im_id) in present]
        if not targets:
            raise InputError(path, f"has rows for none of the {n_images} target images (--only-present)")
    loc_targets = _localization_targets(dataset, targets)
    strangers = sorted({t.obj_id for t in loc_targets} - set(obj_ids))
    if strangers:
        raise InputError(dataset.models_dir(eval=True) / "models_info.json",
                         f"has no entry for obj_id {', '.join(map(str, strangers))}, which the targets list")
    images = {(s, i): _load_image(dataset, s, i) for s, i in _image_order(targets)}
    vsd_keys, vsd_note = _vsd_images(dataset, list(images.values()), vsd)
    check_depth_sizes(dataset, [im for key, im in images.items() if key in vsd_keys])
    loc_selected = _select_localization(loc_targets, images, results)
    det_selected = _select_detection(images, results)
    pairs = _PairErrors()
    for image, obj_id, gt_ids, ests in loc_selected + det_selected:
        pairs.want(ests, obj_id, image, gt_ids)
    meshes = MeshLibrary(dataset.models_dir(eval=True))
    pairs.compute(results, lambda o: meshes.get(o).vertices.astype(np.float64), infos)

    vsd_values = {}
    if vsd_keys:
        from ..render import get_renderer

        try:
            renderer = get_renderer()
        except RuntimeError as exc:  # no OpenGL here: say so, and score without VSD
            vsd_keys, vsd_note = set(), f"cannot render depth: {exc}"
        else:
            with_depth = [sel for sel in loc_selected if (sel[0].scene_id, sel[0].im_id) in vsd_keys]
            vsd_values = _vsd_errors(renderer, dataset, results, with_depth, meshes, infos, progress)

    inst_counts: dict[tuple[int, int], dict[int, int]] = {}
    for t in loc_targets:
        inst_counts.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    loc_errors = []
    for image, obj_id, gt_ids, ests in loc_selected:
        key = (image.scene_id, image.im_id)
        valid = valid_ground_truth([gt.obj_id for gt in image.gts], image.visib_fract, inst_counts[key])
        errors = pairs.matrix(ests, gt_ids)
        if key in vsd_keys:
            errors["vsd"] = np.array([vsd_values[(*key, obj_id, i)] for i in ests]).reshape(
                len(ests), len(gt_ids), len(VSD_TAUS))
        loc_errors.append(TargetErrors(*key, obj_id, valid[gt_ids], errors))
    det_errors = [
        DetectionErrors(image.scene_id, image.im_id, obj_id, np.array([results[i].score for i in ests]),
                        image.visib_fract[gt_ids], pairs.matrix(ests, gt_ids))
        for image, obj_id, gt_ids, ests in det_selected
    ]
    return _report(results, loc_errors, det_errors, obj_ids, vsd_note, dataset, images, vsd_keys)


def _select_localization(targets: Sequence[Target], images: dict, results: Sequence[PoseEstimate]) -> Selection:
    """BOP'19: per target, the inst_count estimates of highest score."""
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for n, e in enumerate(results):
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(n)
    out = []
    for t in targets:
        ests = _by_score(by_key.get((t.scene_id, t.im_id, t.obj_id), []), results)[: t.inst_count]
        image = images[(t.scene_id, t.im_id)]
        out.append((image, t.obj_id, image.gt_ids(t.obj_id), ests))
    return out


def _select_detection(images: dict, results: Sequence[PoseEstimate]) -> Selection:
    """BOP'24: per image its 100 estimates of highest score, grouped by the objects the image
    contains (in the order they first appear in its ground truth)."""
    by_image: dict[tuple[int, int], list[int]] = {}
    for n, e in enumerate(results):
        by_image.setdefault((e.scene_id, e.im_id), []).append(n)
    out = []
    for key, image in images.items():
        top = _by_score(by_image.get(key, []), results)[:MAX_ESTIMATES_PER_IMAGE]
        for obj_id in dict.fromkeys(gt.obj_id for gt in image.gts):
            out.append((image, obj_id, image.gt_ids(obj_id), [i for i in top if results[i].obj_id == obj_id]))
    return out


def _image_order(targets: Sequence[Target]) -> list[tuple[int, int]]:
    return [(s, i) for s, ims in _images_by_scene(targets).items() for i in ims]


def _report(results, loc_errors, det_errors, obj_ids, vsd_note, dataset, images, vsd_keys) -> EvalReport:
    rec = {k: recalls(loc_errors, k, obj_ids) for k in ("mssd", "mspd")}
    with_vsd = [t for t in loc_errors if "vsd" in t.errors]  # the targets of the images with depth
    if with_vsd:
        rec["vsd"] = recalls(with_vsd, "vsd", obj_ids)
    maps = {k: mean_ap(det_errors, k, obj_ids) for k in AP_KINDS}
    n_est_obj = {o: 0 for o in obj_ids}
    for t in loc_errors:
        n_est_obj[t.obj_id] += t.n_est
    objects = [
        ObjectScores(
            obj_id=o,
            n_gt=rec["mssd"].n_gt_per_object[o],
            n_est=n_est_obj[o],
            ar_vsd=rec["vsd"].object_ar(o) if "vsd" in rec and rec["vsd"].n_gt_per_object[o] else None,
            ar_mssd=rec["mssd"].object_ar(o),
            ar_mspd=rec["mspd"].object_ar(o),
        )
        for o in obj_ids
        if rec["mssd"].n_gt_per_object[o] > 0
    ]
    return EvalReport(
        ar_vsd=rec["vsd"].ar if "vsd" in rec else None,
        ar_mssd=rec["mssd"].ar,
        ar_mspd=rec["mspd"].ar,
        n_gt=rec["mssd"].n_gt,
        n_est=sum(n_est_obj.values()),
        n_rows=len(results),
        time_per_image=_time_per_image(results),
        objects=objects,
        recalls={k: r.overall.tolist() for k, r in rec.items()},
        map_mssd=maps["mssd"].map,
        map_mspd=maps["mspd"].map,
        n_gt_bop24=sum(maps["mssd"].n_gt_per_object.values()),
        n_est_bop24=sum(len(g.scores) for g in det_errors),
        vsd_note=vsd_note,
        n_images=len(images),
        n_images_with_results=len(images.keys() & {(e.scene_id, e.im_id) for e in results}),
        vsd_images=len(vsd_keys),
        meta={"dataset": str(dataset.root), "split": dataset.split_dir.name},
    )
