"""The pictures of `estimate --viz` and `refine --viz` and their index page, read back from the files:
each object in its own colour with its label, box and axes; before filled and after outlined; an
index.html that lists and links every picture of a run."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from genflow_cli.errors import InputError
from genflow_cli.stages import DetectionPose
from genflow_cli.io.bop import camera_of, read_camera_file
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import read_results
from genflow_cli.pipeline import prepare_jobs, prepare_refine_folder, run_estimate, run_refine
from genflow_cli.render import get_renderer
from genflow_cli.viz import AXIS_COLOURS, BEFORE_ALPHA, Label, colour_for, draw_estimates, draw_refinement
from genflow_cli.viz_index import Picture, write_index

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"
TWO = (10, 12)  # the egg box (right) and the duck (lower left): far apart in the example image
BOXES = {10: (489, 130, 59, 69), 12: (255, 282, 73, 70)}  # their boxes in examples/lmo/detections.json


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _count(picture: np.ndarray, colour, region=None) -> int:
    """Pixels exactly of `colour` in `region` (x0, y0, x1, y1), or in the whole picture."""
    x0, y0, x1, y1 = region if region is not None else (0, 0, picture.shape[1], picture.shape[0])
    return int((picture[max(y0, 0):y1, max(x0, 0):x1] == colour).all(-1).sum())


@pytest.fixture(scope="module")
def example():
    library = MeshLibrary(EXAMPLE / "models")
    truth = {r.obj_id: r.pose for r in read_results(EXAMPLE / "poses_gt.csv")}
    K = camera_of(read_camera_file(EXAMPLE / "camera.json"), 3, EXAMPLE / "camera.json").K
    return {"library": library, "truth": truth, "K": K, "image": read_rgb(EXAMPLE / "rgb" / "000003.png")}


def test_label_says_id_or_name_and_score():
    assert Label(5, 0.874).text == "obj 5 0.87"
    assert Label(5, 0.874, "drill").text == "drill (5) 0.87"


def test_estimates_each_object_in_its_colour_with_label_box_and_axes(example, tmp_path):
    models = [example["library"].get(o) for o in TWO]
    poses = [example["truth"][o] for o in TWO]
    labels = [Label(o, 0.9, None, BOXES[o]) for o in TWO]
    picture = _rgb(draw_estimates(example["image"], example["K"], models, poses, tmp_path / "p.png", labels))
    assert picture.shape == example["image"].shape

    for index, obj_id in enumerate(TWO):
        mine, other = colour_for(index), colour_for(1 - index)
        x, y, w, h = BOXES[obj_id]
        around = (x - 5, y - 5, x + w + 5, y + h + 5)
        assert _count(picture, mine, around) > 40, f"obj {obj_id}: no outline or box in its colour"
        assert _count(picture, other, around) == 0, f"obj {obj_id}: the other object's colour is on it"
        # the label: a tag of the object's colour just above its box (the text in it is black)
        tag = picture[y - 12:y - 2, x + 2:x + 40]
        assert (tag == mine).all(-1).mean() > 0.4, f"obj {obj_id}: no label above its box"
        assert (tag.sum(-1) < 100).any(), f"obj {obj_id}: the label has no text"
        # the box: its left edge, away from the outline's corners, in the object's colour
        edge = picture[y + h // 4:y + 3 * h // 4, x]
        assert (np.abs(edge.astype(int) - mine).sum(-1) < 60).mean() > 0.6, f"obj {obj_id}: no box"
        # the axes start at the projected model origin
        u, v = (example["K"] @ poses[index][:3, 3])[:2] / poses[index][2, 3]
        window = (int(u) - 30, int(v) - 30, int(u) + 30, int(v) + 30)
        for axis, colour in zip("xyz", AXIS_COLOURS):
            assert _count(picture, colour, window) >= 3, f"obj {obj_id}: no {axis} axis at its origin"
            assert _count(example["image"], colour, window) == 0


def test_refinement_fills_before_and_outlines_after(example, tmp_path):
    obj_id = 12
    model, after_pose = example["library"].get(obj_id), example["truth"][obj_id]
    before_pose = after_pose.copy()
    before_pose[0, 3] += 40.0  # 40 mm to the right: the two regions overlap in part
    path = draw_refinement(example["image"], example["K"], [model], before_pose[None], after_pose[None],
                           tmp_path / "r.png", [Label(obj_id, 0.8)])
    picture, image = _rgb(path).astype(float), example["image"].astype(float)
    colour = np.array(colour_for(0), float)

    def region(pose):
        scene = get_renderer().render_scene([model], pose[None], example["K"], image.shape[1], image.shape[0])
        return scene.instance == 0

    before, after = region(before_pose), region(after_pose)
    kernel = np.ones((9, 9), np.uint8)
    only_before = cv2.erode((before & ~after).astype(np.uint8), kernel).astype(bool)
    assert only_before.sum() > 100
    tinted = (1 - BEFORE_ALPHA) * image + BEFORE_ALPHA * colour
    assert np.abs(picture[only_before] - tinted[only_before]).max() <= 3, "the 'before' region is not a translucent fill"
    # the 'after' outline: the object's colour on the refined region's edge, not inside either region
    ring = cv2.dilate(after.astype(np.uint8), kernel).astype(bool) & ~cv2.erode(after.astype(np.uint8), kernel).astype(bool)
    exact = (picture == colour).all(-1)
    assert exact[ring].sum() > 100, "no 'after' outline"
    assert not exact[only_before].any(), "the 'before' fill looks like the outline"
    only_after = cv2.erode((after & ~before).astype(np.uint8), kernel).astype(bool)
    unchanged = np.abs(picture - image).max(-1) <= 3
    assert only_after.sum() > 100 and unchanged[only_after].mean() > 0.9, "the 'after' region is filled"
    # the legend: white text on a darkened strip at the top left
    strip = picture[2:16, 2:200]
    assert (strip.min(-1) > 240).sum() > 30 and np.median(strip) < np.median(image[2:16, 2:200])


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.hrefs, self.images = [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a":
            self.hrefs.append(attrs["href"])
        if tag == "img":
            self.images.append(attrs["src"])


def test_index_links_every_picture_with_its_objects(tmp_path):
    names = ["000002_000003.png", "000002_000004.png", "000002_000005.png"]
    for name in names:
        (tmp_path / name).write_bytes(b"png")
    pictures = [Picture(tmp_path / n, f"{3 + i:06d}.png", [Label(1, 0.5 + i / 10), Label(7, 0.25, "drill")])
                for i, n in enumerate(names)]
    page = write_index(tmp_path, "genflow estimate", pictures).read_text()
    links = _Links()
    links.feed(page)
    assert links.hrefs == names and links.images == names
    assert all((tmp_path / link).is_file() for link in links.hrefs)
    for i in range(3):
        assert f"{3 + i:06d}.png" in page and f"obj 1 {0.5 + i / 10:.2f}" in page
    assert page.count("drill (7) 0.25") == 3 and "rgb(0, 255, 0)" in page  # the swatch of the first object's colour
    assert "<script" not in page
    assert write_index(tmp_path / "one", "genflow estimate", pictures[:1]) is None
    assert not (tmp_path / "one").exists()


@dataclass
class _Result:
    poses: np.ndarray
    scores: np.ndarray


class _KeepingRefiner:
    """A refiner that keeps the poses it is given (scores 0.7): the pictures, not the refinement, are tested."""

    class backend:
        name = "stub"

    def refine(self, image, K, models, poses, depth, truth, masks=None):
        return _Result(poses, np.full(len(poses), 0.7))


def _named_models(root: Path) -> Path:
    """Two of the example's models in a folder that names them by objects.json."""
    models = root / "models"
    models.mkdir()
    for obj_id, name in ((10, "eggbox"), (12, "duck")):
        shutil.copy(EXAMPLE / "models" / f"obj_{obj_id:06d}.ply", models / f"{name}.ply")
    (models / "objects.json").write_text(json.dumps({"10": "eggbox.ply", "12": "duck.ply"}))
    return models


def test_refine_run_writes_an_index_of_its_pictures_with_names(tmp_path):
    library = MeshLibrary(_named_models(tmp_path))
    (tmp_path / "rgb").mkdir()
    for im_id in (3, 4):
        shutil.copy(EXAMPLE / "rgb" / "000003.png", tmp_path / "rgb" / f"{im_id:06d}.png")
    lines = [line for line in (EXAMPLE / "poses_init.csv").read_text().splitlines() if line.split(",")[2] in ("10", "12")]
    (tmp_path / "init.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(
        line.replace("2,3,", f"2,{im_id},", 1) for im_id in (3, 4) for line in lines) + "\n")
    jobs = prepare_refine_folder(tmp_path / "rgb", EXAMPLE / "camera.json", tmp_path / "init.csv", library)
    viz = tmp_path / "viz"
    assert run_refine(jobs, library, _KeepingRefiner(), tmp_path / "out.csv", viz) == 2

    page = (viz / "index.html").read_text()
    links = _Links()
    links.feed(page)
    assert links.hrefs == ["000002_000003.png", "000002_000004.png"] == sorted(p.name for p in viz.glob("*.png"))
    assert page.count("eggbox (10) 0.70") == 2 and page.count("duck (12) 0.70") == 2
    assert "000003.png" in page and "000004.png" in page

    # the index page is an output too: it never overwrites an input
    shutil.copy(tmp_path / "init.csv", viz / "index.html")
    jobs = prepare_refine_folder(tmp_path / "rgb", EXAMPLE / "camera.json", viz / "index.html", library)
    with pytest.raises(InputError, match="never overwrites an input"):
        run_refine(jobs, library, _KeepingRefiner(), tmp_path / "again.csv", viz)


class _TruthEstimator:
    """An estimator that answers each detection with its object's true pose (score 0.6)."""

    def __init__(self, truth):
        self.truth = truth

    def estimate(self, image, K, detections, meshes, depth):
        return [DetectionPose(d, self.truth[d.obj_id], 0.6, self.truth[d.obj_id]) for d in detections]


def test_estimate_run_labels_each_kept_estimate_at_its_detection(example, tmp_path):
    (tmp_path / "rgb").mkdir()
    shutil.copy(EXAMPLE / "rgb" / "000003.png", tmp_path / "rgb")
    library = example["library"]
    jobs = prepare_jobs(tmp_path / "rgb", EXAMPLE / "camera.json", EXAMPLE / "detections.json", library)
    jobs[0].inst_counts = {12: 1, 10: 1}  # as bop-csv's BOP'19 targets: these two objects alone are kept
    viz = tmp_path / "viz"
    run_estimate(jobs, library, _TruthEstimator(example["truth"]), tmp_path / "out.csv", viz)
    assert [r.obj_id for r in read_results(tmp_path / "out.csv")] == [12, 10]
    picture = _rgb(viz / "000002_000003.png")
    for index, obj_id in enumerate((12, 10)):
        x, y, w, h = BOXES[obj_id]
        assert (picture[y - 12:y - 2, x + 2:x + 40] == colour_for(index)).all(-1).mean() > 0.4
    assert not (viz / "index.html").exists()  # one picture needs no index
