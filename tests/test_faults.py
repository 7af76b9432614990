"""Bad input and bad output paths, tried the way users break things (issue 22): each one is one line
naming the file, the place and the problem, exit code 2, before any work (no output appears) and
with every input left as it was.

The cases are a table: each makes its damaged file in a fresh folder and returns the command line.
They run `genflow` in this process (`genflow_here`): they stop in the checks, so no network runs.
Faults during runs (resume, lock, Ctrl-C, a full disk, items skipped) are in test_faults_runs.py.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from cli_helpers import EXAMPLE, assert_one_line_error, genflow_here, small_world

FAST = ("--backend", "classical", "--hypotheses", "1", "--coarse-search", "0", "--iterations", "1")
GT_ROW = (EXAMPLE / "poses_gt.csv").read_text().splitlines()[1]  # obj_id 1 in image 3 of scene 2
UNWRITABLE = Path("/proc/genflow-faults")  # no one, not even root, can make anything there


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The example's first object, as user folders and as a BOP dataset (read-only for the cases)."""
    return small_world(tmp_path_factory.mktemp("world"))


# ----------------------------------------------------------------------------------------------
# command lines
# ----------------------------------------------------------------------------------------------


def estimate(w, tmp, **given):
    a = {"images": w["rgb"], "meshes": w["models"], "camera": w["camera"], "detections": w["detections"], "out": tmp / "out.csv", **given}
    extra = [x for opt in ("depth", "viz") if opt in a for x in (f"--{opt}", a[opt])]
    return ["estimate", a["images"], "--meshes", a["meshes"], "--camera", a["camera"], "--detections", a["detections"],
            "--out", a["out"], *extra, *FAST]


def refine(w, tmp, **given):
    a = {"images": w["rgb"], "meshes": w["models"], "camera": w["camera"], "init": w["init"], "out": tmp / "out.csv", **given}
    extra = [x for opt in ("depth", "viz", "detections") if opt in a for x in (f"--{opt}", a[opt])]
    return ["refine", a["images"], "--meshes", a["meshes"], "--camera", a["camera"], "--init", a["init"], "--out", a["out"],
            *extra, "--backend", "classical", "--iterations", "1", "--starts", "1"]


def refine_dataset(w, tmp, init, bop=None, out=None):
    return ["refine", "--dataset", bop or w["bop"], "--init", init, "--out", out or tmp / "out.csv", "--backend", "classical",
            "--iterations", "1", "--starts", "1"]


def bop_csv(w, tmp, bop=None, detections=None, out_dir=None):
    bop = bop or w["bop"]
    return ["bop-csv", bop, "--detections", detections or bop / "detections.json", "--out-dir", out_dir or tmp / "sub", *FAST]


def render(w, tmp, out=None, poses=None, image=None, pose=None, meshes=None):
    what = ["--poses", poses or w["init"]] if pose is None else ["--obj-id", 1, "--pose", pose]
    return ["render", image or w["image"], "--meshes", meshes or w["models"], "--camera", w["camera"], *what, "--out", out or tmp / "o.png"]


def evaluate(w, tmp, results=None, json_out=None, dataset=None):
    return ["eval", results or w["init"], "--dataset", dataset or w["bop"], "--no-vsd", *(["--json", json_out] if json_out else [])]


# ----------------------------------------------------------------------------------------------
# damaged files
# ----------------------------------------------------------------------------------------------


def json_variant(tmp: Path, source: Path, name: str, change: Callable) -> Path:
    """`source`'s JSON changed by `change` (which edits it in place or returns the new content)."""
    data = json.loads(Path(source).read_text())
    data = change(data) or data
    (tmp / name).parent.mkdir(parents=True, exist_ok=True)
    (tmp / name).write_text(json.dumps(data))  # NaN and Infinity as Python's JSON writes and reads them
    return tmp / name


def text_file(tmp: Path, name: str, content: str | bytes) -> Path:
    path = tmp / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def camera(tmp, **fields):
    return json_variant(tmp, EXAMPLE / "camera.json", "camera.json", lambda d: d.update(fields))


def scene_camera(tmp, change):
    return json_variant(tmp, EXAMPLE / "scene_camera.json", "scene_camera.json", change)


def set_k(index, value):
    def change(d):
        d["3"]["cam_K"][index] = value
    return change


def init_row(tmp, R=None, t=None, score=None, time=None, header="scene_id,im_id,obj_id,score,R,t,time", row=None):
    """init.csv with the ground-truth row of obj 1 changed."""
    fields = GT_ROW.split(",")
    if R is not None:
        fields[4] = " ".join(map(str, np.ravel(R)))
    if t is not None:
        fields[5] = " ".join(map(str, t))
    if score is not None:
        fields[3] = str(score)
    if time is not None:
        fields[6] = str(time)
    return text_file(tmp, "init.csv", f"{header}\n{row if row is not None else ','.join(fields)}\n")


GT_R = np.array([float(v) for v in GT_ROW.split(",")[4].split()]).reshape(3, 3)


def detections(tmp, change, source=None, name="detections.json"):
    return json_variant(tmp, source or EXAMPLE / "detections.json", name, lambda d: change(d[:1]) if change else d[:1])


def set_det(**fields):
    def change(dets):
        dets[0].update(fields)
        return dets
    return change


def images_with(tmp, name: str, content: bytes) -> Path:
    text_file(tmp, f"rgb/{name}", content)
    return tmp / "rgb"


def png(array) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def example_rgb():
    return cv2.imread(str(EXAMPLE / "rgb" / "000003.png"))


def example_depth():
    return cv2.imread(str(EXAMPLE / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)


def depth_with(tmp, content: bytes) -> Path:
    text_file(tmp, "depth/000003.png", content)
    return tmp / "depth"


def models_with(tmp, info=None, mapping=None, mesh=None) -> Path:
    """A mesh folder of obj 1 (its PLY linked) with a models_info.json, objects.json or mesh file given."""
    folder = tmp / "models"
    folder.mkdir()
    if mesh is None:
        (folder / "obj_000001.ply").symlink_to(EXAMPLE / "models" / "obj_000001.ply")
    else:
        (folder / "obj_000001.ply").write_bytes(mesh)
    if info is not None:
        (folder / "models_info.json").write_text(info)
    if mapping is not None:
        (folder / "objects.json").write_text(mapping)
    return folder


def bop_with(w, tmp, change: Callable[[Path], None]) -> Path:
    """A copy of the world's BOP dataset changed by `change(scene_folder)`."""
    root = tmp / "bop"
    shutil.copytree(w["bop"], root, symlinks=True)
    change(root / "test" / "000002")
    return root


def models_info_list(scene: Path) -> None:
    """The dataset's models/ made a folder of its own whose models_info.json is a list."""
    root = scene.parents[1]
    (root / "models").unlink()
    models_with(root, info="[]")


def symmetric(entry):
    return json.dumps({"1": dict(json.loads((EXAMPLE / "models" / "models_info.json").read_text())["1"], **entry)})


# ----------------------------------------------------------------------------------------------
# the table: (id, command line of the damaged input, words the one line must hold)
# ----------------------------------------------------------------------------------------------


@dataclass
class Case:
    id: str
    make: Callable  # (world, tmp) -> argv
    words: tuple


CASES = [
    # -- cameras: a camera that runs writes NaN or 1e50 translations
    Case("camera fx 0", lambda w, t: estimate(w, t, camera=camera(t, fx=0)), ("camera.json", "fx and fy must be positive")),
    Case("camera fx negative", lambda w, t: estimate(w, t, camera=camera(t, fx=-572.4)), ("fx and fy must be positive",)),
    Case("camera fx NaN", lambda w, t: estimate(w, t, camera=camera(t, fx=float("nan"))), ("camera.json", "non-finite")),
    Case("camera fy infinite", lambda w, t: estimate(w, t, camera=camera(t, fy=float("inf"))), ("non-finite",)),
    Case("camera cx NaN", lambda w, t: estimate(w, t, camera=camera(t, cx=float("nan"))), ("non-finite",)),
    Case("camera depth_scale 0", lambda w, t: estimate(w, t, camera=camera(t, depth_scale=0)), ("depth_scale must be a positive",)),
    Case("camera depth_scale negative", lambda w, t: estimate(w, t, camera=camera(t, depth_scale=-1)), ("depth_scale",)),
    Case("camera depth_scale NaN", lambda w, t: estimate(w, t, camera=camera(t, depth_scale=float("nan"))), ("depth_scale",)),
    Case("camera width 0", lambda w, t: estimate(w, t, camera=camera(t, width=0)), ("width and height must be positive",)),
    Case("camera height negative", lambda w, t: estimate(w, t, camera=camera(t, height=-480)), ("width and height",)),
    Case("camera fx a string", lambda w, t: estimate(w, t, camera=camera(t, fx="572")), ("'fx' must be a number",)),
    Case("camera without fy", lambda w, t: estimate(w, t, camera=json_variant(t, EXAMPLE / "camera.json", "camera.json",
                                                                           lambda d: {k: v for k, v in d.items() if k != "fy"})), ("missing key 'fy'",)),
    Case("camera without fx", lambda w, t: estimate(w, t, camera=json_variant(t, EXAMPLE / "camera.json", "camera.json",
                                                                           lambda d: {k: v for k, v in d.items() if k != "fx"})), ("missing key 'fx'",)),
    Case("camera a list", lambda w, t: estimate(w, t, camera=text_file(t, "camera.json", "[572.4, 573.5]")), ("not a camera file",)),
    Case("camera malformed", lambda w, t: estimate(w, t, camera=text_file(t, "camera.json", '{"fx": 572.4,')), ("malformed JSON", "line 1")),
    Case("camera empty", lambda w, t: estimate(w, t, camera=text_file(t, "camera.json", "")), ("camera.json", "malformed JSON")),
    Case("camera not text", lambda w, t: estimate(w, t, camera=text_file(t, "camera.json", b"\xff\xfe\x00\x81")), ("cannot read",)),
    Case("camera a folder", lambda w, t: estimate(w, t, camera=w["rgb"]), ("rgb", "is a folder, not a file")),
    Case("camera a device", lambda w, t: estimate(w, t, camera=Path(os.devnull)), ("/dev/null", "not a regular file")),
    Case("camera normalized", lambda w, t: estimate(w, t, camera=camera(t, fx=0.894, fy=1.195, cx=0.508, cy=0.504)),
         ("camera.json", "camera:", "fx=0.894", "not focal lengths in pixels of a 640x480 image")),
    Case("camera fx 1e300", lambda w, t: estimate(w, t, camera=camera(t, fx=1e300)), ("camera.json", "fx=1e+300", "not focal lengths")),
    Case("camera cx 1e308", lambda w, t: estimate(w, t, camera=camera(t, cx=1e308)), ("camera.json", "principal point", "outside the 640x480 image")),
    Case("scene_camera cam_K of 8", lambda w, t: estimate(w, t, camera=scene_camera(t, lambda d: d["3"].update(cam_K=d["3"]["cam_K"][:8]))),
         ("scene_camera.json", "image 3", "'cam_K' must be a list of 9")),
    Case("scene_camera K transposed", lambda w, t: estimate(w, t, camera=scene_camera(
        t, lambda d: d["3"].update(cam_K=list(np.reshape(d["3"]["cam_K"], (3, 3)).T.ravel())))), ("image 3", "row-major")),
    Case("scene_camera fx 0", lambda w, t: estimate(w, t, camera=scene_camera(t, set_k(0, 0.0))), ("image 3", "fx and fy")),
    Case("scene_camera fy NaN", lambda w, t: estimate(w, t, camera=scene_camera(t, set_k(4, float("nan")))), ("non-finite",)),
    Case("scene_camera depth_scale 0", lambda w, t: estimate(w, t, camera=scene_camera(t, lambda d: d["3"].update(depth_scale=0))),
         ("image 3", "depth_scale")),
    Case("scene_camera cx outside its image", lambda w, t: estimate(w, t, camera=scene_camera(t, set_k(2, 6400.0))),
         ("scene_camera.json", "image 000003.png", "principal point", "outside the 640x480 image")),
    Case("scene_camera fy in mm", lambda w, t: estimate(w, t, camera=scene_camera(t, set_k(4, 4.2))), ("image 000003.png", "fy=4.2")),
    Case("scene_camera without the image", lambda w, t: estimate(w, t, camera=scene_camera(t, lambda d: {"7": d["3"]})),
         ("scene_camera.json", "no cam_K for image id 3")),
    Case("dataset scene_camera fx 0", lambda w, t: bop_csv(w, t, bop=bop_with(w, t, lambda s: (s / "scene_camera.json").write_text(
        json.dumps({str(i): {"cam_K": [0, 0, 325, 0, 573, 242, 0, 0, 1], "depth_scale": 1} for i in (3, 4, 5)})))),
        ("scene_camera.json", "fx and fy")),

    # -- initial poses (refine --init, render --poses, eval)
    Case("init header wrong", lambda w, t: refine(w, t, init=init_row(t, header="scene,im,obj,score,R,t,time")),
         ("init.csv", "line 1", "header must be")),
    Case("init 6 fields", lambda w, t: refine(w, t, init=init_row(t, row=GT_ROW.rsplit(",", 1)[0])), ("line 2", "7 comma-separated")),
    Case("init R of 8", lambda w, t: refine(w, t, init=init_row(t, R=GT_R.ravel()[:8])), ("line 2", "R must have 9")),
    Case("init R zeros", lambda w, t: refine(w, t, init=init_row(t, R=np.zeros(9))), ("init.csv", "line 2", "not a rotation")),
    Case("init R all 2s", lambda w, t: refine(w, t, init=init_row(t, R=np.full(9, 2.0))), ("line 2", "not a rotation")),
    Case("init 2R", lambda w, t: refine(w, t, init=init_row(t, R=2 * GT_R)), ("line 2", "not a rotation")),
    Case("init reflection", lambda w, t: refine(w, t, init=init_row(t, R=-GT_R)), ("line 2", "det -1")),
    Case("init R NaN", lambda w, t: refine(w, t, init=init_row(t, R=np.r_[np.nan, GT_R.ravel()[1:]])), ("line 2", "non-finite")),
    Case("init t NaN", lambda w, t: refine(w, t, init=init_row(t, t=[np.nan, 0, 900])), ("line 2", "t holds a non-finite")),
    Case("init t infinite", lambda w, t: refine(w, t, init=init_row(t, t=[0, np.inf, 900])), ("line 2", "non-finite")),
    Case("init t z 0", lambda w, t: refine(w, t, init=init_row(t, t=[0, 0, 0])), ("line 2", "in front of the camera")),
    Case("init t behind", lambda w, t: refine(w, t, init=init_row(t, t=[10, 20, -900])), ("line 2", "z > 0")),
    Case("init t in metres", lambda w, t: refine(w, t, init=init_row(t, t=[0.16, -0.12, 1.13])),
         ("init.csv", "every pose's z is under 10 mm (the largest 1.13)", "multiply t by 1000")),
    Case("init score NaN", lambda w, t: refine(w, t, init=init_row(t, score="nan")), ("line 2", "finite")),
    Case("init time cut", lambda w, t: refine(w, t, init=init_row(t, time="1.5e")), ("line 2", "time '1.5e'")),
    Case("init obj without mesh", lambda w, t: refine(w, t, init=text_file(t, "init.csv", GT_ROW.replace("2,3,1,", "2,3,7,", 1) + "\n")),
         ("init.csv", "obj_id 7 has no mesh")),
    Case("init header only", lambda w, t: refine(w, t, init=init_row(t, row="")), ("init.csv", "holds no poses")),
    Case("init for other images", lambda w, t: refine(w, t, init=text_file(t, "init.csv", GT_ROW.replace("2,3,", "2,9,", 1) + "\n")),
         ("no pose is for any", "image ids 9")),
    Case("init not text", lambda w, t: refine(w, t, init=text_file(t, "init.csv", b"\x89PNG\r\n\x1a\n\xff")), ("init.csv", "cannot read")),
    Case("init missing", lambda w, t: refine(w, t, init=t / "none.csv"), ("none.csv", "not found")),
    Case("dataset init for a missing image", lambda w, t: refine_dataset(w, t, text_file(t, "init.csv", GT_ROW.replace("2,3,", "2,99,", 1) + "\n")),
         ("init.csv", "line 1", "image 99 is not in the dataset")),
    Case("dataset init for a missing scene", lambda w, t: refine_dataset(w, t, text_file(t, "init.csv", GT_ROW.replace("2,3,", "8,3,", 1) + "\n")),
         ("init.csv", "scene 8 image 3 is not in the dataset")),
    Case("render poses R zeros", lambda w, t: render(w, t, poses=init_row(t, R=np.zeros(9))), ("init.csv", "not a rotation")),
    Case("render poses behind", lambda w, t: render(w, t, poses=init_row(t, t=[0, 0, -500])), ("init.csv", "z > 0")),
    Case("render pose 2R", lambda w, t: render(w, t, pose="2 0 0 0 2 0 0 0 2 0 0 500"), ("--pose", "not a rotation")),
    Case("render pose NaN", lambda w, t: render(w, t, pose="1 0 0 0 1 0 0 0 1 nan 0 500"), ("--pose", "finite")),
    Case("render pose behind", lambda w, t: render(w, t, pose="1 0 0 0 1 0 0 0 1 0 0 -500"), ("--pose", "z > 0")),
    Case("eval empty results", lambda w, t: evaluate(w, t, results=text_file(t, "x_bop-test.csv", "scene_id,im_id,obj_id,score,R,t,time\n")),
         ("x_bop-test.csv", "holds no estimates")),
    Case("eval header wrong", lambda w, t: evaluate(w, t, results=init_row(t, header="scene_id;im_id;obj_id")), ("line 1", "header")),
    Case("eval R not a rotation", lambda w, t: evaluate(w, t, results=init_row(t, R=2 * GT_R)), ("line 2", "not a rotation")),

    # -- detections: they come from another program
    Case("detection score NaN", lambda w, t: estimate(w, t, detections=detections(t, set_det(score=float("nan")))),
         ("detections.json", "detection 0", "finite")),
    Case("detection score a percentage", lambda w, t: estimate(w, t, detections=detections(t, set_det(score=95))),
         ("detections.json", "detection 0", "score 95 is above 1", "scores must be in (0, 1]")),
    Case("box csv score above 1", lambda w, t: estimate(w, t, detections=text_file(t, "d.csv", "image,obj_id,x,y,w,h,score\n000003.png,1,1,1,5,5,1.5\n")),
         ("d.csv", "line 2", "score 1.5 is above 1", "scores must be in (0, 1]")),
    Case("detection mask of another size", lambda w, t: estimate(w, t, detections=detections(t, set_det(
        segmentation={"counts": [100, 20, 119880], "size": [300, 400]}))), ("detection 0", "mask is 400x300, image 640x480")),
    Case("detection mask runs too long", lambda w, t: estimate(w, t, detections=detections(t, set_det(
        segmentation={"counts": [100, 400000], "size": [480, 640]}))), ("detection 0", "more than")),
    Case("detection box w 0", lambda w, t: estimate(w, t, detections=detections(t, set_det(bbox=[10, 10, 0, 5]))), ("non-positive box",)),
    Case("detection box NaN", lambda w, t: estimate(w, t, detections=detections(t, set_det(bbox=[float("nan"), 10, 5, 5]))),
         ("detection 0", "finite")),
    Case("detection polygon", lambda w, t: estimate(w, t, detections=detections(t, set_det(segmentation=[[1, 2, 3, 4, 5, 6]]))),
         ("polygon",)),
    Case("detection category a string", lambda w, t: estimate(w, t, detections=detections(t, set_det(category_id="ape"))),
         ("'category_id' must be an integer",)),
    Case("detections an object", lambda w, t: estimate(w, t, detections=text_file(t, "d.json", '{"scene_id": 2}')), ("expected a JSON list",)),
    Case("detections empty", lambda w, t: estimate(w, t, detections=text_file(t, "d.json", "[]")), ("holds no detections",)),
    Case("detections of other images", lambda w, t: estimate(w, t, detections=text_file(t, "d.json", json.dumps(
        [{**e, "image_id": 98 + k} for k, e in enumerate(json.loads((EXAMPLE / "detections.json").read_text())[:2])]))),
         ("no detection matches", "image_ids 98, 99", "numbers 3", "the one whose name's number is its image_id")),
    Case("box csv header wrong", lambda w, t: estimate(w, t, detections=text_file(t, "d.csv", "img,obj,x,y,w,h\n000003.png,1,1,1,5,5\n")),
         ("d.csv", "line 1", "header")),
    Case("box csv other image", lambda w, t: estimate(w, t, detections=text_file(t, "d.csv", "image,obj_id,x,y,w,h\nfoo.png,1,1,1,5,5\n")),
         ("no detection matches", "foo.png")),
    Case("refine detections mask of another size", lambda w, t: refine(w, t, detections=detections(t, set_det(
        segmentation={"counts": [10, 5, 985], "size": [10, 100]}))), ("detection 0", "mask is 100x10")),
    Case("dataset detections of another dataset", lambda w, t: bop_csv(w, t, detections=detections(
        t, set_det(scene_id=7, image_id=120))), ("no detection is for any of the 3 target images", "scenes 7", "scenes 2")),
    Case("dataset mask of another size", lambda w, t: bop_csv(w, t, detections=detections(
        t, set_det(segmentation={"counts": [5, 5], "size": [2, 5]}))), ("detection 0", "mask is 5x2")),

    # -- images and depth: found before the run, not when their turn comes (one image of several: skipped, test_faults_runs.py)
    Case("image cut short", lambda w, t: estimate(w, t, images=images_with(t, "000003.png", (EXAMPLE / "rgb" / "000003.png").read_bytes()[:5000])),
         ("000003.png", "cut short")),
    Case("image header only", lambda w, t: estimate(w, t, images=images_with(t, "000003.png", (EXAMPLE / "rgb" / "000003.png").read_bytes()[:60])),
         ("000003.png", "cut short")),
    Case("jpeg cut short", lambda w, t: estimate(w, t, images=images_with(t, "000003.jpg", cv2.imencode(".jpg", example_rgb())[1].tobytes()[:20000])),
         ("000003.jpg", "cut short")),
    Case("image not an image", lambda w, t: estimate(w, t, images=images_with(t, "000003.png", b"hello, world")), ("000003.png", "cannot read image")),
    Case("image empty file", lambda w, t: estimate(w, t, images=images_with(t, "000003.png", b"")), ("000003.png", "cannot read image")),
    Case("image of another size", lambda w, t: estimate(w, t, images=images_with(t, "000003.png", png(example_rgb()[:240, :320]))),
         ("image is 320x240 but the camera (camera.json) is 640x480",)),
    Case("images folder empty", lambda w, t: estimate(w, t, images=(t / "none").mkdir() or t / "none"), ("folder holds no images",)),
    Case("images not an image file", lambda w, t: estimate(w, t, images=w["camera"]), ("camera.json", "not an image file")),
    Case("depth 8-bit", lambda w, t: estimate(w, t, depth=depth_with(t, png((example_depth() // 16).astype(np.uint8)))),
         ("depth", "000003.png", "'L' pixels")),
    Case("depth RGB", lambda w, t: estimate(w, t, depth=depth_with(t, png(example_rgb()))), ("depth", "'RGB' pixels")),
    Case("depth of another size", lambda w, t: estimate(w, t, depth=depth_with(t, png(example_depth()[:240, :320]))),
         ("depth image is 320x240 but its RGB image is 640x480",)),
    Case("depth cut short", lambda w, t: estimate(w, t, depth=depth_with(t, (EXAMPLE / "depth" / "000003.png").read_bytes()[:3000])),
         ("depth", "cut short")),
    Case("depth missing for the image", lambda w, t: estimate(w, t, depth=(t / "depth").mkdir() or t / "depth"),
         ("depth", "no depth image for 000003.png")),
    Case("depth folder missing", lambda w, t: estimate(w, t, depth=t / "nodepth"), ("nodepth", "depth folder not found")),
    Case("refine depth RGB", lambda w, t: refine(w, t, depth=depth_with(t, png(example_rgb()))), ("'RGB' pixels",)),

    # -- meshes and models_info.json
    Case("models_info a list", lambda w, t: estimate(w, t, meshes=models_with(t, info="[1, 2]")), ("models_info.json", "keyed by obj_id")),
    Case("models_info entry a number", lambda w, t: estimate(w, t, meshes=models_with(t, info='{"1": 102.1}')), ("object 1", "JSON object")),
    Case("models_info key not an id", lambda w, t: estimate(w, t, meshes=models_with(t, info='{"ape": {}}')), ("'ape' is not an integer",)),
    Case("symmetry of 3 numbers", lambda w, t: estimate(w, t, meshes=models_with(t, info=symmetric({"symmetries_discrete": [[0, 0, 1]]}))),
         ("object 1", "16 numbers")),
    Case("symmetry not a rotation", lambda w, t: estimate(w, t, meshes=models_with(t, info=symmetric({"symmetries_discrete": [[0] * 16]}))),
         ("symmetries_discrete 0", "not a rotation")),
    Case("symmetry last row", lambda w, t: estimate(w, t, meshes=models_with(t, info=symmetric(
        {"symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]]}))), ("rigid transform",)),
    Case("symmetry axis zero", lambda w, t: estimate(w, t, meshes=models_with(t, info=symmetric({"symmetries_continuous": [{"axis": [0, 0, 0]}]}))),
         ("non-zero 'axis'",)),
    Case("symmetries not a list", lambda w, t: estimate(w, t, meshes=models_with(t, info=symmetric({"symmetries_continuous": {"axis": [0, 0, 1]}}))),
         ("must be a list",)),
    Case("models_info malformed", lambda w, t: estimate(w, t, meshes=models_with(t, info='{"1": {')), ("models_info.json", "malformed JSON")),
    Case("objects.json a list", lambda w, t: estimate(w, t, meshes=models_with(t, mapping='["ape.ply"]')), ("objects.json", "expected an object")),
    Case("objects.json to a missing file", lambda w, t: estimate(w, t, meshes=models_with(t, mapping='{"1": "nothere.ply"}')),
         ("nothere.ply", "mesh file not found")),
    Case("objects.json to a folder", lambda w, t: estimate(w, t, meshes=models_with(t, mapping='{"1": "."}')),
         ("models", "is a folder, not a mesh file")),
    Case("mesh not a mesh", lambda w, t: estimate(w, t, meshes=models_with(t, mesh=b"ply\nformat nonsense\n")),
         ("obj_000001.ply", "cannot load mesh: the file is damaged, cut short or not a PLY file")),
    Case("mesh cut short", lambda w, t: estimate(w, t, meshes=models_with(t, mesh=(EXAMPLE / "models" / "obj_000001.ply").read_bytes()[:300_000])),
         ("obj_000001.ply", "the file is cut short: its header declares 5841 vertex entries, it holds")),
    Case("mesh cut short in its faces", lambda w, t: estimate(w, t, meshes=models_with(t, mesh=(EXAMPLE / "models" / "obj_000001.ply").read_bytes()[:500_000])),
         ("obj_000001.ply", "the file is cut short: its header declares 11678 face entries, it holds")),
    Case("dataset split missing", lambda w, t: bop_csv(w, t) + ["--split", "val"], ("val", "split folder 'val' not found")),
    Case("refine --split without --dataset", lambda w, t: refine(w, t) + ["--split", "val"], ("--split is for --dataset",)),
    Case("refine --no-depth without --dataset", lambda w, t: refine(w, t) + ["--no-depth"], ("--no-depth is for --dataset",)),
    Case("dataset refine with --camera", lambda w, t: refine_dataset(w, t, w["init"]) + ["--camera", w["camera"]],
         ("camera.json", "--camera is for IMAGES", "scene_camera.json")),
    Case("dataset refine with --depth", lambda w, t: refine_dataset(w, t, w["init"]) + ["--depth", w["bop"]],
         ("--depth is for IMAGES", "--no-depth")),
    Case("dataset refine split missing", lambda w, t: refine_dataset(w, t, w["init"]) + ["--split", "val"], ("split folder 'val' not found",)),
    Case("dataset scene folder unpadded", lambda w, t: bop_csv(w, t, bop=bop_with(w, t, lambda s: s.rename(s.parent / "2"))),
         ("test/000002", "scene 2's folder not found", "six digits")),
    Case("dataset refine scene folder unpadded", lambda w, t: refine_dataset(w, t, w["init"], bop=bop_with(w, t, lambda s: s.rename(s.parent / "2"))),
         ("scene 2's folder not found", "six digits")),
    Case("dataset models_info a list", lambda w, t: bop_csv(w, t, bop=bop_with(w, t, models_info_list)), ("models_info.json", "keyed by obj_id")),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_before_any_work(world, tmp_path, case):
    argv = case.make(world, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and not p.is_symlink()}
    assert_one_line_error(genflow_here(*argv), *case.words)
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "sub").exists() and not (tmp_path / "o.png").exists()
    assert {p: p.read_bytes() for p in before} == before  # every input as it was


# ----------------------------------------------------------------------------------------------
# outputs: checked before the work, never over an input
# ----------------------------------------------------------------------------------------------


def copy_of(w, tmp, name):
    """A copy of the world's file in `tmp` (the case may only damage copies)."""
    source = w[name]
    target = tmp / "in" / source.name
    if source.is_dir():
        shutil.copytree(source, target, symlinks=True)
    else:
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, target)
    return target


def a_file(tmp):
    return text_file(tmp, "a_file", "I am a file")


def textured_obj(tmp):
    """A mesh folder of obj 1 as an OBJ whose material file and texture lie beside it."""
    import trimesh

    folder = tmp / "in" / "texm"
    folder.mkdir(parents=True)
    box = trimesh.creation.box((60.0, 40.0, 30.0))
    lines = ["mtllib m.mtl", "usemtl skin", *(f"v {x} {y} {z}" for x, y, z in box.vertices), "vt 0 0", "vt 1 0", "vt 0 1",
             *(f"f {a + 1}/1 {b + 1}/2 {c + 1}/3" for a, b, c in box.faces)]
    (folder / "obj_000001.obj").write_text("\n".join(lines) + "\n")
    (folder / "m.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
    cv2.imwrite(str(folder / "skin.png"), np.full((8, 8, 3), 128, np.uint8))
    return folder


def symlink_to(tmp, target):
    (tmp / "link.csv").symlink_to(target)
    return tmp / "link.csv"


OUTPUT_CASES = [
    Case("estimate out = the image", lambda w, t: estimate(w, t, images=copy_of(w, t, "rgb"), out=t / "in" / "rgb" / "000003.png"),
         ("000003.png", "is an input image of this run", "never overwrites")),
    Case("estimate out = a single image given", lambda w, t: estimate(w, t, images=copy_of(w, t, "image"), out=t / "in" / "000003.png"),
         ("is an input image",)),
    Case("estimate out = the detections", lambda w, t: estimate(w, t, detections=copy_of(w, t, "detections"), out=t / "in" / "detections.json"),
         ("detections.json", "is an input file")),
    Case("estimate out = the camera", lambda w, t: estimate(w, t, camera=copy_of(w, t, "camera"), out=t / "in" / "camera.json"),
         ("camera.json", "is an input file")),
    Case("estimate out = a depth image", lambda w, t: estimate(w, t, depth=copy_of(w, t, "depth"), out=t / "in" / "depth" / "000003.png"),
         ("is a depth image",)),
    Case("estimate out = a mesh", lambda w, t: estimate(w, t, meshes=copy_of(w, t, "models"), out=t / "in" / "models" / "obj_000001.ply"),
         ("obj_000001.ply", "is an input file")),
    Case("estimate out = models_info", lambda w, t: estimate(w, t, meshes=copy_of(w, t, "models"), out=t / "in" / "models" / "models_info.json"),
         ("models_info.json", "is an input file")),
    Case("estimate out a link to the detections", lambda w, t: estimate(w, t, detections=copy_of(w, t, "detections"),
                                                                      out=symlink_to(t, t / "in" / "detections.json")), ("link.csv", "input file")),
    Case("estimate out by another path", lambda w, t: estimate(w, t, detections=copy_of(w, t, "detections"),
                                                             out=t / "in" / ".." / "in" / "detections.json"), ("is an input file",)),
    Case("estimate out a folder", lambda w, t: estimate(w, t, out=t), ("is a folder: give a file name",)),
    Case("estimate out in a file", lambda w, t: estimate(w, t, out=a_file(t) / "out.csv"), ("a_file", "is a file, not a folder")),
    Case("estimate out unwritable", lambda w, t: estimate(w, t, out=UNWRITABLE / "out.csv"), ("genflow-faults", "cannot make this folder")),
    Case("estimate out a device", lambda w, t: estimate(w, t, out=Path(os.devnull)), ("/dev/null", "not a regular file")),
    Case("estimate viz a file", lambda w, t: estimate(w, t, viz=a_file(t)), ("a_file", "is a file, not a folder")),
    Case("estimate viz unwritable", lambda w, t: estimate(w, t, viz=UNWRITABLE), ("genflow-faults", "cannot make this folder")),
    Case("estimate viz in a file", lambda w, t: estimate(w, t, viz=a_file(t) / "viz"), ("a part of its path is a file",)),
    Case("estimate viz = out", lambda w, t: estimate(w, t, viz=t / "out.csv"), ("out.csv", "is also --out")),
    Case("estimate viz = the images", lambda w, t: estimate(w, t, images=copy_of(w, t, "rgb"), viz=t / "in" / "rgb"),
         ("rgb", "a folder of this run's inputs")),
    Case("estimate viz = the meshes", lambda w, t: estimate(w, t, meshes=textured_obj(t), viz=t / "in" / "texm"),
         ("texm", "a folder of this run's inputs")),
    Case("estimate out = an OBJ's material", lambda w, t: estimate(w, t, meshes=textured_obj(t), out=t / "in" / "texm" / "m.mtl")
         + ["--format", "csv"], ("m.mtl", "is an input file")),
    Case("refine out = the init", lambda w, t: refine(w, t, init=copy_of(w, t, "init"), out=t / "in" / "init.csv"),
         ("init.csv", "is an input file", "never overwrites")),
    Case("refine out = the detections", lambda w, t: refine(w, t, detections=copy_of(w, t, "detections"), out=t / "in" / "detections.json"),
         ("is an input file",)),
    Case("refine viz unwritable", lambda w, t: refine(w, t, viz=UNWRITABLE / "viz"), ("cannot make this folder",)),
    Case("dataset refine out = its scene_gt", lambda w, t: refine_dataset(w, t, w["init"], bop=copy_of(w, t, "bop"),
                                                                         out=t / "in" / "bop" / "test" / "000002" / "scene_gt.json"),
         ("scene_gt.json", "is an input file")),
    Case("dataset refine viz in a scene folder", lambda w, t: refine_dataset(w, t, w["init"], bop=copy_of(w, t, "bop"))
         + ["--viz", t / "in" / "bop" / "test" / "000002" / "mask_visib"], ("mask_visib", "is inside", "000002")),
    Case("render out = an OBJ's texture", lambda w, t: render(w, t, meshes=textured_obj(t), out=t / "in" / "texm" / "skin.png"),
         ("skin.png", "is an input file")),
    Case("render out without a suffix", lambda w, t: render(w, t, out=t / "overlay"), ("overlay", "ending in .png")),
    Case("render out .txt", lambda w, t: render(w, t, out=t / "overlay.txt"), ("overlay.txt", ".png or .jpg")),
    Case("render out = the image", lambda w, t: render(w, t, image=copy_of(w, t, "image"), out=t / "in" / "000003.png"), ("is an input file",)),
    Case("render out a folder", lambda w, t: render(w, t, out=(t / "x.png").mkdir() or t / "x.png"), ("x.png", "is a folder")),
    Case("render out in a file", lambda w, t: render(w, t, out=a_file(t) / "o.png"), ("is a file, not a folder",)),
    Case("render out unwritable", lambda w, t: render(w, t, out=UNWRITABLE / "o.png"), ("cannot make this folder",)),
    Case("eval json = the results", lambda w, t: evaluate(w, t, results=copy_of(w, t, "init"), json_out=t / "in" / "init.csv"),
         ("init.csv", "is an input file")),
    Case("eval json = the targets", lambda w, t: evaluate(w, t, dataset=copy_of(w, t, "bop"), json_out=t / "in" / "bop" / "test_targets_bop19.json"),
         ("test_targets_bop19.json", "is an input file")),
    Case("eval json in a file", lambda w, t: evaluate(w, t, json_out=a_file(t) / "s.json"), ("is a file, not a folder",)),
    Case("eval json deeper in a file", lambda w, t: evaluate(w, t, json_out=a_file(t) / "x" / "s.json"), ("a part of its path is a file",)),
    Case("eval json a folder", lambda w, t: evaluate(w, t, json_out=t), ("is a folder",)),
    Case("eval json unwritable", lambda w, t: evaluate(w, t, json_out=UNWRITABLE / "s.json"), ("cannot make this folder",)),
    Case("bop-csv out-dir a file", lambda w, t: bop_csv(w, t, out_dir=a_file(t)), ("a_file", "is a file, not a folder")),
    Case("bop-csv out-dir unwritable", lambda w, t: bop_csv(w, t, out_dir=UNWRITABLE), ("cannot make this folder",)),
    Case("bop-csv csv a folder", lambda w, t: bop_csv(w, t, out_dir=(t / "sub" / "genflow_bop-test.csv").mkdir(parents=True) or t / "sub"),
         ("genflow_bop-test.csv", "is a folder")),
    Case("bop-csv out not a results file", lambda w, t: bop_csv(w, t, out_dir=text_file(t, "sub/genflow_bop-test.csv", "my notes\n").parent),
         ("genflow_bop-test.csv", "not a results CSV")),
]


@pytest.mark.parametrize("case", OUTPUT_CASES, ids=[c.id for c in OUTPUT_CASES])
def test_bad_output_is_one_line_before_any_work_and_no_input_is_touched(world, tmp_path, case):
    argv = case.make(world, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and not p.is_symlink()}
    assert_one_line_error(genflow_here(*argv), *case.words)
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and not p.is_symlink()}
    assert after == before  # nothing written, nothing overwritten



def test_pictures_may_go_in_a_folder_inside_the_images_folder(world, tmp_path):
    """`genflow estimate photo.png ... --viz viz` from the photo's own folder: only the image folder
    itself (listed for images) and a BOP scene (its masks named as pictures) are refused."""
    images = copy_of(world, tmp_path, "rgb")
    result = genflow_here(*estimate(world, tmp_path, images=images, viz=images / "viz"))
    assert result.returncode == 0, result.stderr
    assert (images / "viz" / "000002_000003.png").is_file()


def test_a_rerun_may_write_beside_the_meshes_again(world, tmp_path):
    """The run's own outputs beside an OBJ are not among its inputs (its material and texture are)."""
    models = textured_obj(tmp_path)
    argv = estimate(world, tmp_path, meshes=models, out=models / "poses.csv", viz=models / "viz")
    for _ in range(2):
        result = genflow_here(*argv)
        assert result.returncode == 0, result.stderr
    assert (models / "viz" / "000002_000003.png").is_file() and (models / "skin.png").is_file()
