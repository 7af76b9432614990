"""Probe (issue 24): refinement from the paper's noise within perturbed GT masks, in process, with
variants of what the refiner sees of the masked crop. Not a shipped feature: the variants are
monkeypatches of `refine.refiner`, kept so that docs/benchmarks.md section 4 (2026-12-18) can be rerun.

    .venv/bin/python benchmarks/mask_variants.py --margins 0 3 -3 rough none box0 --limit 30
    .venv/bin/python benchmarks/mask_variants.py --variant blur:0:1:8 --margins 0 3 --limit 30
    .venv/bin/python benchmarks/mask_variants.py --margins 0 3 -3 rough --checkpoint out/masked.pt   # other weights

--margins: px grown (negative: shrunk), `rough` (synth.detector_masks.rough_mask), `none` (the whole
crop), `boxN` (the visible mask's box grown by N px as the mask). --limit: the first N targets (in
target order: the first few images). Variants: base (today's blanking), feather:A:W (black outside
the mask grown A crop px, ramping over W), blur:A:W:S (a Gaussian-blurred image, sigma S, instead
of black), meanfill:A:W, interior:A:R (blank outside the mask grown A crop px; PnP only on rendered
pixels R px inside the silhouette), snap:RATIO (the mask eroded/dilated by the offset whose boundary
the image's edges favour, if RATIO times stronger than at the given boundary), smooth:S (the mask blurred with sigma S px and cut at one half), renderband:D (no
mask: the crop blanked outside the current render grown by D crop px). AR is over all the
dataset's targets: with --limit compare rows, not absolute values; ADD and median t are over the
refined objects.
"""
import argparse
import pickle
import time
from pathlib import Path

import cv2
import numpy as np

from genflow_cli.build import make_refiner
from genflow_cli.geometry.camera import blank_outside, grown
from genflow_cli.synth.detector_masks import rough_mask
from genflow_cli.eval import evaluate
from genflow_cli.geometry.se3 import perturb_pose
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import PoseEstimate
from genflow_cli.refine import refiner as refmod
from genflow_cli.render import get_renderer
from refine_benchmark import LMO_DEV, ROOT, orthonormal, pose_figures


def signed_position(mask):
    u8 = mask.astype(np.uint8)
    d_in = cv2.distanceTransform(u8, cv2.DIST_L2, 5)
    d_out = cv2.distanceTransform(1 - u8, cv2.DIST_L2, 5)
    return np.where(mask, d_in - 0.5, -(d_out - 0.5))


def profile(image, mask, reach=5, smooth=1.0):
    ys, xs = np.nonzero(mask)
    pad = reach + 4
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, mask.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, mask.shape[1])
    m = mask[y0:y1, x0:x1]
    img = cv2.GaussianBlur(image[y0:y1, x0:x1].astype(np.float32), (0, 0), smooth)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3); gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    sdp = signed_position(m)
    nx = cv2.Sobel(sdp, cv2.CV_32F, 1, 0, ksize=3); ny = cv2.Sobel(sdp, cv2.CV_32F, 0, 1, ksize=3)
    nn = np.sqrt(nx**2 + ny**2) + 1e-6
    g = np.abs(gx * (nx / nn)[..., None] + gy * (ny / nn)[..., None]).max(-1)
    offsets = np.arange(-reach, reach + 1)
    prof = np.array([(g * np.clip(1 - np.abs(sdp - s), 0, 1)).sum() / max(np.clip(1 - np.abs(sdp - s), 0, 1).sum(), 1e-6) for s in offsets])
    return offsets, prof


def snap_mask(image, mask, ratio):
    if not mask.any(): return mask
    o, pr = profile(image, mask)
    i = int(np.argmax(pr))
    s = int(o[i]) if pr[i] > ratio * pr[o == 0][0] else 0
    if s == 0: return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(s) + 1,) * 2)
    out = (cv2.erode if s > 0 else cv2.dilate)(mask.astype(np.uint8), k) > 0
    return out if out.any() else mask


def grabcut_mask(image, mask, band, iterations):
    if not mask.any():
        return mask
    ys, xs = np.nonzero(mask)
    pad = 4 * band + 8
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, mask.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, mask.shape[1])
    m = mask[y0:y1, x0:x1]
    labels = np.full(m.shape, cv2.GC_BGD, np.uint8)
    labels[grown(m, band)] = cv2.GC_PR_BGD
    labels[m] = cv2.GC_PR_FGD
    labels[grown(m, -band)] = cv2.GC_FGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    bgr = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])
    try:
        cv2.grabCut(bgr, labels, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return mask
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return out if out.sum() > 0.5 * mask.sum() else mask


OFFSET_PICKS = []


def masks_redrawn(redraw):
    """Patch the refiner to refine within `redraw(image, mask)` instead of each given mask."""
    orig_refine = refmod.Refiner.refine
    def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None, final_certainty=False, final_scores=True, updates=None):
        if masks is not None:
            masks = [None if m is None else redraw(image, m) for m in masks]
        return orig_refine(self, image, K, models, poses, depth, gt_poses, iterations, masks, final_certainty, final_scores, updates)
    refmod.Refiner.refine = refine


def install(name):
    if name == "base":
        return
    kind, *params = name.split(":")
    params = [float(x) for x in params]
    if kind == "feather":  # alpha 1 inside mask dilated by a (crop px), ramp to 0 over w, blend to black
        a, w = params
        def f(image, mask):
            m = mask.astype(np.uint8)
            d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
            alpha = np.clip(1 - (d_out - a) / max(w, 1e-6), 0, 1)
            return (image * alpha[..., None]).astype(image.dtype)
        refmod.blank_outside = f
    elif kind == "blur":  # outside the band: a blurred image instead of black
        a, w, s = params
        def f(image, mask):
            m = mask.astype(np.uint8)
            d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
            alpha = np.clip(1 - (d_out - a) / max(w, 1e-6), 0, 1)[..., None]
            blurred = cv2.GaussianBlur(image, (0, 0), s)
            return (image * alpha + blurred * (1 - alpha)).astype(image.dtype)
        refmod.blank_outside = f
    elif kind == "meanfill":  # fill with mean colour of a ring around the mask
        a, w = params
        def f(image, mask):
            m = mask.astype(np.uint8)
            d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
            alpha = np.clip(1 - (d_out - a) / max(w, 1e-6), 0, 1)[..., None]
            ring = (d_out > 0) & (d_out < a + w + 8)
            fill = image[ring].mean(0) if ring.any() else np.zeros(3)
            return (image * alpha + fill * (1 - alpha)).astype(image.dtype)
        refmod.blank_outside = f
    elif kind == "interior":  # blank outside mask dilated by a crop px; PnP only on rendered pixels r px inside
        a, r = params
        base = refmod.blank_outside
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(a) + 1,) * 2)
        refmod.blank_outside = lambda image, mask: base(image, cv2.dilate(mask.astype(np.uint8), k) > 0) if a > 0 else base(image, mask)
        orig = refmod.correspondences
        kr = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1,) * 2)
        import torch
        def corr(batch, estimate, *args, **kw):
            inner = np.stack([cv2.erode((d > 0).astype(np.uint8), kr) for d in batch.rendered_depth])
            est = type(estimate)(estimate.flow, estimate.certainty, estimate.sensitivity * torch.as_tensor(inner, dtype=estimate.sensitivity.dtype))
            return orig(batch, est, *args, **kw)
        refmod.correspondences = corr
    elif kind == "snap":  # the mask moved in or out by the offset its boundary's image edges favour
        ratio, = params
        masks_redrawn(lambda image, m: snap_mask(image, m, ratio))
    elif kind == "grabcut":  # the mask redrawn by GrabCut, seeded by it: sure inside/outside B px from its edge
        b, iters = int(params[0]), int(params[1])
        masks_redrawn(lambda image, m: grabcut_mask(image, m, b, iters))
    elif kind == "smooth":  # the mask's boundary smoothed: blurred with sigma S px, then cut at one half
        sigma, = params
        def smoothed(image, m):
            out = cv2.GaussianBlur(m.astype(np.float32), (0, 0), max(sigma, 1e-3)) > 0.5  # smooth:0 is the mask itself
            return out if out.any() else m
        masks_redrawn(smoothed)
    elif kind == "polish":  # then N more iterations in the whole crop (no mask)
        n, = params
        orig_refine = refmod.Refiner.refine
        def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None, final_certainty=False, final_scores=True, updates=None):
            res = orig_refine(self, image, K, models, poses, depth, gt_poses, iterations, masks, False, False, updates)
            return orig_refine(self, image, K, models, res.poses, depth, gt_poses, int(n), None, final_certainty, final_scores, updates)
        refmod.Refiner.refine = refine
    elif kind == "offsets":  # refine within the mask grown by -R..R px; keep the one the whole crop rates best
        r, cue = int(params[0]), int(params[1])  # cue 0 certainty, 1 alignment score, 2 (or more) their mean
        orig_refine = refmod.Refiner.refine
        def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None, final_certainty=False, final_scores=True, updates=None):
            if masks is None or all(m is None for m in masks):
                return orig_refine(self, image, K, models, poses, depth, gt_poses, iterations, masks, final_certainty, final_scores, updates)
            results = []
            def offset(m, d):  # a mask shrunk to nothing stays as it was
                g = grown(m, d)
                return g if g.any() else m
            for d in range(-r, r + 1):
                ms = [None if m is None else offset(m, d) for m in masks]
                res = orig_refine(self, image, K, models, poses, depth, gt_poses, iterations, ms, False, False, updates)
                rated = orig_refine(self, image, K, models, res.poses, depth, gt_poses, 0, None, True, True)
                cues = [rated.final_certainty, rated.scores]
                results.append((res, cues[cue] if cue < 2 else np.mean(cues, 0)))
            fits = np.stack([f for _, f in results])
            best = fits.argmax(0)
            poses_out = np.stack([results[b][0].poses[i] for i, b in enumerate(best)])
            OFFSET_PICKS.extend(best - r)
            return orig_refine(self, image, K, models, poses_out, depth, gt_poses, 0, masks, final_certainty, final_scores, updates)
        refmod.Refiner.refine = refine
    elif kind == "renderband":  # no mask: the crop blanked outside the current render grown by D crop px
        d, = params
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(d) + 1,) * 2)
        orig_batch = refmod.Refiner._batch
        def _batch(self, image, depth, K, models, poses, gt_poses, masks=None, updates=None):
            b = orig_batch(self, image, depth, K, models, poses, gt_poses, masks, updates)
            for j in range(len(b.observed)):
                if masks is None or masks[j] is None:
                    keep = cv2.dilate((b.rendered_depth[j] > 0).astype(np.uint8), k) > 0
                    b.observed[j] = blank_outside(b.observed[j], keep)
            return b
        refmod.Refiner._batch = _batch
    else:
        raise SystemExit(f"unknown variant {name}")


p = argparse.ArgumentParser()
p.add_argument("--dataset", default=str(LMO_DEV))
p.add_argument("--margins", nargs="+", default=["0"])
p.add_argument("--variant", default="base")
p.add_argument("--starts", type=int, default=1)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--limit", type=int, default=0)
p.add_argument("--checkpoint", default=None, help="GenFlow weights (default: the shipped ones)")
args = p.parse_args()
ds = BopDataset(Path(args.dataset))
meshes = MeshLibrary(ds.models_dir())
cache = ROOT / "out" / "mask_variants" / f"cache_{Path(args.dataset).name}_{args.seed}.pkl"
cache.parent.mkdir(parents=True, exist_ok=True)
if cache.exists():
    items = pickle.load(open(cache, "rb"))
else:
    rng = np.random.default_rng(args.seed)
    items = []
    by_image = {}
    for t in ds.targets("bop19"):
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    for t in ds.targets("bop19"):
        gts = ds.gt(t.scene_id, t.im_id)
        cam = ds.image_camera(t.scene_id, t.im_id)
        img = read_rgb(ds.image_path(t.scene_id, t.im_id))
        scene = get_renderer().render_scene([meshes.get(g.obj_id) for g in gts], np.stack([g.pose for g in gts]), cam.K, img.shape[1], img.shape[0])
        idx = [i for i, g in enumerate(gts) if g.obj_id == t.obj_id][: t.inst_count]
        for i in idx:
            pose = gts[i].pose; pose[:3, :3] = orthonormal(pose[:3, :3])
            noisy = perturb_pose(pose, rng)
            items.append(dict(scene=t.scene_id, im=t.im_id, obj=t.obj_id, K=cam.K, path=ds.image_path(t.scene_id, t.im_id),
                              init=noisy, mask=scene.instance == i))
    pickle.dump(items, open(cache, "wb"))
if args.limit:
    items = items[: args.limit]

def perturb(mask, spec, k):
    if spec == "none":
        return None
    if spec.startswith("box"):
        ys, xs = np.nonzero(mask)
        out = np.zeros_like(mask)
        if len(xs):
            g = int(spec[3:] or 0)
            out[max(ys.min() - g, 0): ys.max() + 1 + g, max(xs.min() - g, 0): xs.max() + 1 + g] = True
        return out
    if spec.startswith("rough"):
        return rough_mask(mask, np.random.default_rng(1000 + k))
    return grown(mask, int(spec))

install(args.variant)
ref = make_refiner(starts=args.starts, checkpoint=args.checkpoint)
for spec in args.margins:
    t0 = time.time()
    rows = []
    groups = {}
    for k, it in enumerate(items):
        groups.setdefault((it["scene"], it["im"]), []).append((k, it))
    for key, group in groups.items():
        img = read_rgb(group[0][1]["path"])
        K = group[0][1]["K"]
        models = [meshes.get(it["obj"]) for _, it in group]
        poses = np.stack([it["init"] for _, it in group])
        masks = [perturb(it["mask"], spec, k) for k, it in group]
        masks = [m if m is None or m.any() else None for m in masks]
        res = ref.refine(img, K, models, poses, None, masks=masks)
        for (k, it), pose in zip(group, res.poses):
            rows.append(PoseEstimate(it["scene"], it["im"], it["obj"], 1.0, pose[:3, :3], pose[:3, 3]))
    rep = evaluate(rows, ds, vsd=False)
    fig = pose_figures(rows, ds)
    print(f"{args.variant:24s} mask {spec:>6s} MSSD {rep.ar_mssd:.3f} MSPD {rep.ar_mspd:.3f} mean {(rep.ar_mssd+rep.ar_mspd)/2:.3f} ADD {fig['add']:.3f} rot {fig['rot']:.1f} t {fig['trans']:.1f}mm  {time.time()-t0:.0f}s", flush=True)
    if OFFSET_PICKS:
        print("  picked offsets:", np.bincount(np.array(OFFSET_PICKS) + 10, minlength=21)[5:16], flush=True)
        OFFSET_PICKS.clear()
