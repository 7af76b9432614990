"""Detections: BOP'22/CNOS JSON with RLE masks (both encodings), the plain box CSV, errors, exact
repeats dropped, unfit detections reported."""

from __future__ import annotations

import gzip
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_util

from genflow_cli.errors import InputError
from genflow_cli.io.detections import (
    Detection,
    filter_detections,
    group_by_image,
    load_detections,
    mask_to_rle,
    match_images,
    rle_to_mask,
    usable_detections,
    write_detections,
)

# 4 rows x 3 columns. Column-major pixel order: col 0 = 0 1 0 0, col 1 = 1 1 0 0, col 2 = 0 0 1 1,
# i.e. 0 | 1 | 0 0 | 1 1 | 0 0 0 0 | 1 1  ->  runs (starting with zeros) 1, 1, 2, 2, 4, 2.
MASK_4x3 = np.array([[0, 1, 0], [1, 1, 0], [0, 0, 1], [0, 0, 1]], bool)
RLE_4x3 = {"counts": [1, 1, 2, 2, 4, 2], "size": [4, 3]}


def coco_string(mask: np.ndarray) -> dict:
    rle = mask_util.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"counts": rle["counts"].decode("ascii"), "size": [int(v) for v in rle["size"]]}


def entry(**kw) -> dict:
    e = {"scene_id": 2, "image_id": 3, "category_id": 1, "score": 0.9, "bbox": [1, 0, 2, 4],
         "segmentation": RLE_4x3, "time": 0.5}
    e.update(kw)
    return e


@pytest.fixture
def cnos_file(tmp_path: Path) -> Path:
    path = tmp_path / "cnos_lmo-test.json"
    path.write_text(json.dumps([
        entry(),
        entry(category_id=5, score=0.95, segmentation=coco_string(MASK_4x3)),
        entry(image_id=61, category_id=6, score=0.3, segmentation={}, bbox=[10.5, 20.25, 30, 40]),
    ]))
    return path


# ---------------------------------------------------------------------------------------------
# RLE
# ---------------------------------------------------------------------------------------------


def test_hand_made_column_major_rle():
    assert mask_to_rle(MASK_4x3) == RLE_4x3
    np.testing.assert_array_equal(rle_to_mask(RLE_4x3), MASK_4x3)


def test_rle_starting_with_a_set_pixel_has_leading_zero():
    m = np.zeros((2, 2), bool)
    m[0, 0] = True
    assert mask_to_rle(m) == {"counts": [0, 1, 3], "size": [2, 2]}
    np.testing.assert_array_equal(rle_to_mask({"counts": [0, 1, 3], "size": [2, 2]}), m)
    assert mask_to_rle(np.zeros((3, 5), bool))["counts"] == [15]
    assert mask_to_rle(np.ones((3, 5), bool))["counts"] == [0, 15]


def test_compressed_and_uncompressed_give_the_same_mask():
    s = coco_string(MASK_4x3)
    assert isinstance(s["counts"], str)
    np.testing.assert_array_equal(rle_to_mask(s), MASK_4x3)
    np.testing.assert_array_equal(rle_to_mask(s), rle_to_mask(RLE_4x3))
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = rng.random((int(rng.integers(1, 60)), int(rng.integers(1, 60)))) > rng.random()
        np.testing.assert_array_equal(rle_to_mask(mask_to_rle(m)), m)
        np.testing.assert_array_equal(rle_to_mask(coco_string(m)), m)
        # our uncompressed encoding is what pycocotools compresses to the same string
        assert mask_util.frPyObjects(mask_to_rle(m), *m.shape)["counts"].decode() == coco_string(m)["counts"]


def test_short_runs_are_padded_with_background_and_bad_rles_rejected():
    expected = np.zeros((4, 3), bool)
    expected[1, 0] = True  # column-major pixel 1; the 10 pixels after the runs are background
    np.testing.assert_array_equal(rle_to_mask({"counts": [1, 1], "size": [4, 3]}), expected)
    np.testing.assert_array_equal(rle_to_mask({"counts": [1], "size": [4, 3]}), np.zeros((4, 3), bool))
    with pytest.raises(ValueError, match="more than"):
        rle_to_mask({"counts": [5, 10], "size": [4, 3]})
    with pytest.raises(ValueError, match="negative"):
        rle_to_mask({"counts": [3, -1, 10], "size": [4, 3]})
    with pytest.raises(ValueError, match="covers"):
        rle_to_mask({"counts": coco_string(MASK_4x3)["counts"], "size": [5, 3]})
    with pytest.raises(ValueError, match="size"):
        rle_to_mask({"counts": [12], "size": [0, 12]})


# ---------------------------------------------------------------------------------------------
# BOP / CNOS JSON
# ---------------------------------------------------------------------------------------------


def test_load_cnos_json(cnos_file):
    dets = load_detections(cnos_file)
    assert len(dets) == 3
    a, b, c = dets
    assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time, a.image) == (2, 3, 1, 0.9, 0.5, None)
    assert a.bbox == (1.0, 0.0, 2.0, 4.0) and all(isinstance(v, float) for v in a.bbox)
    np.testing.assert_array_equal(a.mask(), MASK_4x3)
    np.testing.assert_array_equal(b.mask(), MASK_4x3)
    assert a.mask().dtype == bool
    assert c.mask() is None and not c.has_mask() and c.bbox == (10.5, 20.25, 30.0, 40.0)
    groups = group_by_image(dets)
    assert list(groups) == [(2, 3), (2, 61)]
    assert [d.obj_id for d in groups[(2, 3)]] == [5, 1]  # best score first
    assert [d.obj_id for d in group_by_image(dets, sort_by_score=False)[(2, 3)]] == [1, 5]
    assert [d.obj_id for d in filter_detections(dets, min_score=0.5, obj_ids=[1, 6])] == [1]


def test_masks_decode_lazily(tmp_path):
    # A broken RLE does not stop loading; it fails (as InputError naming the entry) when decoded.
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry(), entry(segmentation={"counts": [100, 5], "size": [4, 3]})]))
    dets = load_detections(path)
    assert dets[1].rle == {"counts": [100, 5], "size": [4, 3]}
    with pytest.raises(InputError) as exc:
        dets[1].mask()
    assert exc.value.path == path and "detection 1" in exc.value.message


def test_a_mask_of_another_size_than_the_image_is_an_input_error(tmp_path):
    path = tmp_path / "d.json"
    write_detections(path, [Detection.from_mask(MASK_4x3, 1, 2, 3)])
    det = load_detections(path)[0]
    np.testing.assert_array_equal(det.mask((4, 3)), MASK_4x3)
    with pytest.raises(InputError) as exc:
        det.mask((480, 640))
    assert exc.value.path == path and "mask is 3x4, image 640x480" in exc.value.message


def test_bbox_from_mask_when_missing(tmp_path):
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry(bbox=[]), {k: v for k, v in entry(score=0.8).items() if k not in ("bbox", "time")}]))
    a, b = load_detections(path)
    assert a.bbox == b.bbox == (0.0, 0.0, 3.0, 4.0)  # extent of MASK_4x3
    assert b.time == -1.0


def test_write_detections_round_trip_and_gzip(tmp_path):
    m = np.zeros((48, 64), bool)
    m[10:20, 5:9] = True
    d = Detection.from_mask(m, obj_id=7, scene_id=1, im_id=4, score=0.7, time=0.2)
    assert d.bbox == (5.0, 10.0, 4.0, 10.0)
    path = tmp_path / "gt_lmo-test.json"
    write_detections(path, [d])
    raw = json.loads(path.read_text())
    assert raw == [{"bbox": [5.0, 10.0, 4.0, 10.0], "category_id": 7, "image_id": 4, "scene_id": 1, "score": 0.7,
                    "segmentation": {"counts": [250, 10, 38, 10, 38, 10, 38, 10, 2668], "size": [48, 64]}, "time": 0.2}]
    (back,) = load_detections(path)
    assert back == d
    np.testing.assert_array_equal(back.mask(), m)
    gz = tmp_path / "gt_lmo-test.json.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    assert load_detections(gz) == [d]


@pytest.mark.parametrize(
    "content, what",
    [
        ("[]", "no detections"),
        ('[{"scene_id": 2, "image_id": 3}', "malformed JSON at line 1, column"),
        ('{"scene_id": 2}', "expected a JSON list"),
        (json.dumps([entry(), {k: v for k, v in entry().items() if k != "category_id"}]), "detection 1: missing key 'category_id'"),
        (json.dumps([entry(bbox=[0, 0, 0, 5])]), "detection 0: non-positive box size"),
        (json.dumps([entry(bbox=[0, 0, 5, -2])]), "non-positive box size"),
        (json.dumps([entry(bbox=[0, 0, 5])]), "'bbox' must be [x, y, w, h]"),
        (json.dumps([entry(image_id=3.0)]), "'image_id' must be an integer"),
        (json.dumps([entry(score="high")]), "'score' must be a finite number"),
        (json.dumps([entry(segmentation={"counts": [1, 2]})]), "RLE object with 'counts' and 'size'"),
        (json.dumps([entry(segmentation=[[1, 2, 3, 4, 5, 6]])]), "polygon"),
        (json.dumps([entry(bbox=[], segmentation={})]), "neither 'bbox' nor 'segmentation'"),
    ],
)
def test_bad_json_detections(tmp_path, content, what):
    path = tmp_path / "d.json"
    path.write_text(content)
    with pytest.raises(InputError) as exc:
        load_detections(path)
    assert exc.value.path == path and what in exc.value.message


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_detections(tmp_path / "nope.json")
    with pytest.raises(InputError, match="file not found"):
        load_detections(tmp_path / "nope.csv")


# ---------------------------------------------------------------------------------------------
# Box CSV
# ---------------------------------------------------------------------------------------------


def test_box_csv(tmp_path):
    path = tmp_path / "boxes.csv"
    path.write_text("image,obj_id,x,y,w,h,score\n000003.png,1,388,164,35,47,0.9\n\nmug,5,1.5,2.5,10,20,\n")
    a, b = load_detections(path)
    assert (a.image, a.obj_id, a.bbox, a.score) == ("000003.png", 1, (388.0, 164.0, 35.0, 47.0), 0.9)
    assert (b.image, b.obj_id, b.bbox, b.score) == ("mug", 5, (1.5, 2.5, 10.0, 20.0), 1.0)  # empty score -> 1
    assert a.scene_id is None and a.im_id is None and a.mask() is None and a.time == -1.0
    assert list(group_by_image([a, b])) == ["000003.png", "mug"]
    # score column optional, columns in any order, sniffed by content without a .csv suffix
    other = tmp_path / "boxes.txt"
    other.write_text("obj_id,image,h,w,y,x\n2,a.jpg,4,3,2,1\n")
    (c,) = load_detections(other)
    assert (c.image, c.obj_id, c.bbox, c.score) == ("a.jpg", 2, (1.0, 2.0, 3.0, 4.0), 1.0)


def test_match_images_by_name_or_stem(tmp_path):
    imgs = [tmp_path / "000003.png", tmp_path / "mug.jpg", tmp_path / "x.png", tmp_path / "x.jpg"]
    path = tmp_path / "boxes.csv"
    path.write_text("image,obj_id,x,y,w,h\n000003.png,1,0,0,5,5\nmug,5,0,0,5,5\n000003,2,1,1,5,5\nx.jpg,1,0,0,1,1\n")
    dets = load_detections(path)
    matched, unmatched = match_images(dets, imgs)
    assert unmatched == []
    assert {p.name: [d.obj_id for d in ds] for p, ds in matched.items()} == {"000003.png": [1, 2], "mug.jpg": [5], "x.jpg": [1]}
    path.write_text("image,obj_id,x,y,w,h\nmug,5,0,0,5,5\nx,1,0,0,1,1\n")
    with pytest.raises(InputError, match="line 3: 'x' is ambiguous"):
        match_images(load_detections(path), imgs)
    path.write_text("image,obj_id,x,y,w,h\nmug,5,0,0,5,5\ncup,1,0,0,1,1\n")
    matched, unmatched = match_images(load_detections(path), imgs)
    assert [d.obj_id for d in matched[tmp_path / "mug.jpg"]] == [5]
    assert [(d.image, d.obj_id) for d in unmatched] == [("cup", 1)]


def test_match_images_bop_by_image_id(tmp_path):
    imgs = [tmp_path / "000003.png", tmp_path / "000010.jpg", tmp_path / "photo.png"]
    dets = [Detection(2, 3, 1, (0, 0, 5, 5)), Detection(2, 10, 5, (0, 0, 5, 5)), Detection(2, 4, 1, (0, 0, 5, 5))]
    matched, unmatched = match_images(dets, imgs)
    assert {p.name: [d.obj_id for d in ds] for p, ds in matched.items()} == {"000003.png": [1], "000010.jpg": [5]}
    assert [d.im_id for d in unmatched] == [4]


@pytest.mark.parametrize(
    "content, what",
    [
        ("image,obj_id,x,y,w,h,score\n", "no detections"),
        ("", "no detections"),
        ("image,obj,x,y,w,h\na,1,0,0,1,1\n", "line 1: header must be"),
        ("image,obj_id,x,y,w,h,score,extra\n", "header must be"),
        ("image,obj_id,x,y,w,h\na,1,0,0,1,1\nb,1,0,0,1\n", "line 3: expected 6 fields"),
        ("image,obj_id,x,y,w,h\na,one,0,0,1,1\n", "line 2: obj_id 'one' is not an integer"),
        ("image,obj_id,x,y,w,h\na,1,0,zero,1,1\n", "line 2: y 'zero' is not a number"),
        ("image,obj_id,x,y,w,h\n\na,1,0,0,0,1\n", "line 3: non-positive box size"),
        ("image,obj_id,x,y,w,h\na,1,0,0,4,-1\n", "line 2: non-positive box size"),
        ("image,obj_id,x,y,w,h\n,1,0,0,4,1\n", "line 2: empty image name"),
        ("image,obj_id,x,y,w,h,score\na,1,0,0,4,1,best\n", "line 2: score 'best'"),
    ],
)
def test_bad_box_csv(tmp_path, content, what):
    path = tmp_path / "boxes.csv"
    path.write_text(content)
    with pytest.raises(InputError) as exc:
        load_detections(path)
    assert exc.value.path == path and what in exc.value.message


# ---------------------------------------------------------------------------------------------
# Repeats, unfit detections
# ---------------------------------------------------------------------------------------------


def test_exact_repeats_in_a_json_file_are_dropped_with_one_line(tmp_path, caplog):
    """A detector's or merging script's repeated detection became a second, identical pose, a row
    that `genflow eval` refuses; any difference (image, object, box, score, mask) keeps both."""
    path = tmp_path / "merged.json"
    different = [entry(image_id=4), entry(category_id=5), entry(bbox=[1, 0, 2, 3]), entry(score=0.8), entry(segmentation={}),
                 entry(segmentation=coco_string(MASK_4x3)), entry(file_name="000003.png")]
    path.write_text(json.dumps([entry(), *different, entry(), entry(time=0.7), different[3]]))
    with caplog.at_level(logging.WARNING, logger="genflow"):
        dets = load_detections(path)
    assert [d.index for d in dets] == list(range(8))  # the first of each kept, with its place in the file
    (line,) = caplog.messages
    assert line == f"{path}: 3 identical repeated detections dropped (detection 8 repeats detection 0, ...)"


def test_exact_repeats_in_a_box_csv_are_dropped_with_one_line(tmp_path, caplog):
    path = tmp_path / "boxes.csv"
    path.write_text("image,obj_id,x,y,w,h,score\na.png,1,0,0,5,5,0.9\na.png,1,0,0,5,5,0.8\nb.png,1,0,0,5,5,0.9\n\n"
                    "a.png,1,0,0,5,5,0.9\n")
    with caplog.at_level(logging.WARNING, logger="genflow"):
        dets = load_detections(path)
    assert [(d.image, d.score, d.index) for d in dets] == [("a.png", 0.9, 0), ("a.png", 0.8, 1), ("b.png", 0.9, 2)]
    assert caplog.messages == [f"{path}: 1 identical repeated detection dropped (line 6 repeats line 2)"]


def test_an_unfit_detection_is_named_by_its_file_place_or_its_index_in_code(tmp_path, caplog):
    """Detections made in code (source (None, "")) were reported as "None: detection (obj_id 5)"."""
    in_code = [Detection(None, None, 1, (0, 0, 5, 5)), Detection(None, None, 5, (0, 0, 5, 5), score=0.0)]
    path = tmp_path / "boxes.csv"
    path.write_text("image,obj_id,x,y,w,h\na.png,1,0,0,5,5\na.png,2,100,0,5,5\n")
    with caplog.at_level(logging.WARNING, logger="genflow"):
        assert usable_detections(in_code, 64, 48) == in_code[:1]
        assert [d.obj_id for d in usable_detections(load_detections(path), 64, 48)] == [1]
    code_line, file_line = caplog.messages
    assert code_line.startswith("detections[1] (obj_id 5): skipped: its score is 0")
    assert file_line.startswith(f"{path}: line 3 (obj_id 2): skipped: its box")
