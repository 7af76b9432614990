"""BOP dataset files and the BOP results CSV: formats as the BOP toolkit reads and writes them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from genflow_cli.errors import InputError
from genflow_cli.io.bop import (
    BopDataset,
    CameraInfo,
    GtInfo,
    GtInstance,
    ModelInfo,
    Target,
    read_camera,
    read_models_info,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    read_targets,
    targets_from_gt,
)
from genflow_cli.io.bop_write import (
    write_camera,
    write_models_info,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_targets,
)
from genflow_cli.io.results import (
    PoseEstimate,
    check_consistent_times,
    format_result_line,
    parse_results_filename,
    read_results,
    results_filename,
    write_results,
)
from genflow_cli.io.streaming import ResultsWriter, ResumableWriter

SHARED = Path(__file__).resolve().parents[2] / "shared"
LMO = SHARED / "data" / "lmo-dev"
needs_lmo = pytest.mark.skipif(not (LMO / "camera.json").is_file(), reason="shared lmo-dev data not present")

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
SMALL_K = np.diag([0.1, 0.1, 1.0]) @ K  # the 64x48 images' sensor (camera.json refuses K outside its image)


def rot(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def estimates() -> list[PoseEstimate]:
    out = []
    for i in range(6):
        R = rot(i).astype(np.float32) if i % 2 else rot(i)  # float32-derived values: long reprs
        t = np.array([1e-7, -113.74032768, 1112.83112737 + i])
        out.append(PoseEstimate(2, 3 + i // 3, 1 + i, [1, 0.25, 1e-12][i % 3], R, t, [0.123456789, -1][i // 3]))
    return out


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """A two-scene BOP dataset written with our writers: scene 1 RGB png + jpg, depth, masks;
    scene 5 gray tif."""
    root = tmp_path / "ds"
    write_camera(root / "camera.json", CameraInfo(SMALL_K, 0.1, 64, 48))
    s1 = root / "test" / "000001"
    write_scene_camera(s1 / "scene_camera.json", {0: CameraInfo(K, 0.1), 4: CameraInfo(np.diag([2.0, 2.0, 1.0]) @ K, 1.0)})
    write_scene_gt(
        s1 / "scene_gt.json",
        {0: [GtInstance(1, rot(1), [10.0, 20.0, 700.0]), GtInstance(3, rot(2), [0.5, -1.0, 900.0])], 4: [GtInstance(1, rot(3), [0, 0, 800])]},
    )
    write_scene_gt_info(
        s1 / "scene_gt_info.json",
        {
            0: [GtInfo((1, 2, 30, 20), (1, 2, 10, 20), 0.5, 600, 590, 300), GtInfo((0, 0, 5, 5), (0, 0, 1, 1), 0.04, 25, 25, 1)],
            4: [GtInfo((3, 4, 10, 10), (3, 4, 10, 10), 1.0, 100, None, 100)],
        },
    )
    (s1 / "rgb").mkdir()
    (s1 / "depth").mkdir()
    (s1 / "mask_visib").mkdir()
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # red
    Image.fromarray(rgb).save(s1 / "rgb" / "000000.png")
    Image.fromarray(rgb).save(s1 / "rgb" / "000004.jpg", quality=95)
    depth = np.full((48, 64), 7000, np.uint16)
    depth[0, 0] = 0
    cv2.imwrite(str(s1 / "depth" / "000000.png"), depth)
    mask = np.zeros((48, 64), np.uint8)
    mask[2:22, 1:11] = 255
    cv2.imwrite(str(s1 / "mask_visib" / "000000_000001.png"), mask)
    s5 = root / "test" / "000005"
    write_scene_camera(s5 / "scene_camera.json", {7: CameraInfo(K, 1.0)})
    (s5 / "gray").mkdir()
    cv2.imwrite(str(s5 / "gray" / "000007.tif"), np.full((48, 64), 99, np.uint8))
    write_models_info(
        root / "models" / "models_info.json",
        {
            1: ModelInfo(102.09865754580173, [-37.9, -38.8, -45.9], [75.8, 77.6, 91.8]),
            3: ModelInfo(50.0, [-1, -2, -3], [2, 4, 6], np.eye(4)[None], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]),
        },
    )
    write_targets(root / "test_targets_bop19.json", [Target(1, 0, 1, 1), Target(1, 0, 3, 1), Target(5, 7, 2, 2)])
    write_targets(root / "test_targets_bop24.json", [Target(1, 0), Target(5, 7)])
    return root


# ---------------------------------------------------------------------------------------------
# Results CSV
# ---------------------------------------------------------------------------------------------


def test_results_round_trip_is_exact(tmp_path):
    ests = estimates()
    path = tmp_path / "genflow_lmo-test.csv"
    write_results(path, ests)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(lines) == 1 + len(ests)
    back = read_results(path)
    assert back == ests  # bit-exact floats: written as the shortest round-trip repr
    assert back[0].R.shape == (3, 3) and back[0].t.shape == (3,)
    # row layout as the toolkit writes it: ints, str(float), space-separated R and t, -1 for no time
    first = lines[1].split(",")
    assert first[:4] == ["2", "3", "1", "1.0"]
    assert first[4].split() == [str(float(v)) for v in ests[0].R.ravel()]
    assert first[5] == "1e-07 -113.74032768 1112.83112737"
    assert lines[4].endswith(",-1")


def test_reads_csv_as_the_toolkit_writes_it(tmp_path):
    # bop_toolkit inout.save_bop_results: header, str() of each value, no final newline,
    # int scores/times kept as written, "-1" when time is unknown.
    text = (
        "scene_id,im_id,obj_id,score,R,t,time\n"
        "2,96,6,0.9998466968536377,0.6993810534477234 -0.6788662075996399 -0.22362226247787476 "
        "-0.32196521759033203 -0.01989848166704178 -0.9465423226356506 0.6381258368492126 "
        "0.733992338180542 -0.23248788714408875,340.72003173828125 89.8849105834961 1295.476318359375,"
        "37.42189549255371\n"
        "2,3,1,1,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,1e-05 -2 1112.83112737,-1"
    )
    path = tmp_path / "m_lmo-test.csv"
    path.write_text(text)
    a, b = read_results(path)
    assert (a.scene_id, a.im_id, a.obj_id) == (2, 96, 6)
    assert a.score == 0.9998466968536377 and a.time == 37.42189549255371
    assert a.R[2, 1] == 0.733992338180542 and a.t[2] == 1295.476318359375
    assert b.score == 1.0 and b.time == -1.0
    np.testing.assert_array_equal(b.R, np.eye(3))
    np.testing.assert_array_equal(b.t, [1e-05, -2.0, 1112.83112737])
    # header is optional for the toolkit too
    path.write_text("\n".join(text.splitlines()[1:]) + "\n")
    assert [e.im_id for e in read_results(path)] == [96, 3]


@pytest.mark.parametrize(
    "bad, what",
    [
        ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1", "7 comma-separated"),
        ("2,3,1,0.5,1 0 0 0 1 0 0 0,0 0 1,-1", "R must have 9"),
        ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0,-1", "t must have 3"),
        ("2,x,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1,-1", "im_id 'x' is not an integer"),
        ("2,3,1.5,0.5,1 0 0 0 1 0 0 0 1,0 0 1,-1", "obj_id"),
        ("2,3,1,high,1 0 0 0 1 0 0 0 1,0 0 1,-1", "score 'high'"),
        ("2,3,1,0.5,1 0 0 0 1 0 0 0 a,0 0 1,-1", "space-separated numbers"),
        ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1,", "time"),
    ],
)
def test_bad_csv_line_names_line_number(tmp_path, bad, what):
    path = tmp_path / "m_lmo-test.csv"
    good = format_result_line(estimates()[0])
    path.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n{good}\n{bad}\n{good}\n")
    with pytest.raises(InputError) as exc:
        read_results(path)
    assert exc.value.path == path
    assert "line 3" in exc.value.message and what in exc.value.message


def test_missing_results_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_results(tmp_path / "nope.csv")


def by_image(ests):
    """The estimates as commits: [((scene_id, im_id), rows), ...] in order."""
    out = {}
    for e in ests:
        out.setdefault((e.scene_id, e.im_id), []).append(e)
    return list(out.items())


def test_a_new_file_appears_whole_and_a_rerun_resumes(tmp_path):
    ests = estimates()
    path = tmp_path / "genflow_lmo-test.csv"
    path.write_text("the previous run's file\n")
    with ResultsWriter(path) as w:
        for key, rows in by_image(ests):
            w.commit(rows, key)
            # committed image by image beside the file, which stays as it was until the end
            assert path.read_text() == "the previous run's file\n"
            assert len(read_results(w.partial)) == len(rows) * w.images
    assert read_results(path) == ests and not list(tmp_path.glob("*.partial"))

    resumable = tmp_path / "resumed" / "genflow_lmo-test.csv"
    resumable.parent.mkdir()
    with ResumableWriter(resumable) as w:
        key, rows = by_image(ests)[0]
        w.commit(rows, key)
    with ResumableWriter(resumable) as w:
        assert w.done == {(2, 3)}
        key, rows = by_image(ests)[1]
        w.commit(rows, key)
    assert read_results(resumable) == ests
    assert resumable.read_text().count("scene_id,im_id") == 1  # header written once


def test_resume_on_toolkit_file_without_journal_redoes_its_last_image(tmp_path):
    ests = estimates()
    path = tmp_path / "m_lmo-test.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(format_result_line(e) for e in ests))
    with ResumableWriter(path) as w:
        assert w.done == {(2, 3)}  # image 4 may have been cut short: its rows are dropped and it is done again
        w.commit(ests[3:], (2, 4))
    assert read_results(path) == ests


def test_resume_drops_an_image_cut_short_by_a_crash(tmp_path):
    ests = estimates()
    path = tmp_path / "m_lmo-test.csv"
    with ResumableWriter(path) as w:
        w.commit(ests[:3], (2, 3))
    with path.open("a") as f:  # a crash after two whole rows of image 4 and part of its third
        f.write("".join(format_result_line(e) + "\n" for e in ests[3:5]) + format_result_line(ests[5])[:25])
    with pytest.raises(InputError, match="line 7"):
        read_results(path)
    with ResumableWriter(path) as w:
        assert w.done == {(2, 3)}
        w.commit(ests[3:], (2, 4))
    assert read_results(path) == ests


def test_time_must_be_the_same_for_one_image(tmp_path):
    e = estimates()[0]
    other = PoseEstimate(e.scene_id, e.im_id, 9, 0.3, e.R, e.t, e.time + 1.0)
    with pytest.raises(InputError, match="different times"):
        write_results(tmp_path / "m_lmo-test.csv", [e, other])
    with pytest.raises(InputError, match="different times"):
        check_consistent_times([e, other], "x.csv")
    check_consistent_times([e, PoseEstimate(2, 3, 9, 0.3, e.R, e.t, -1)])  # -1 = unknown, fine


def test_results_filename():
    assert results_filename("genflow", "lmo", "test") == "genflow_lmo-test.csv"
    assert results_filename("gen-flow2", "tless", "test", "primesense") == "gen-flow2_tless-test-primesense.csv"
    with pytest.raises(InputError, match="underscores"):
        results_filename("gen_flow", "lmo", "test")
    with pytest.raises(InputError):
        results_filename("", "lmo", "test")
    with pytest.raises(InputError):
        results_filename("genflow", "lm_o", "test")
    assert parse_results_filename("/x/gen-flow_ycbv-test.csv") == ("gen-flow", "ycbv", "test", None)
    assert parse_results_filename("a_tless-test-primesense_1234.csv") == ("a", "tless", "test", "primesense")
    with pytest.raises(InputError):
        parse_results_filename("results.csv")


# ---------------------------------------------------------------------------------------------
# Dataset files: format, round trips, errors
# ---------------------------------------------------------------------------------------------


def test_writers_use_the_toolkit_json_layout(tmp_path):
    path = tmp_path / "scene_gt.json"
    write_scene_gt(path, {10: [GtInstance(2, np.eye(3), [0, 0, 1e-7])], 2: []})
    # bop_toolkit save_json: keys sorted numerically, one per line, compact sorted values, no final \n
    assert path.read_text() == (
        "{\n"
        '  "2": [],\n'
        '  "10": [{"cam_R_m2c": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], '
        '"cam_t_m2c": [0.0, 0.0, 1e-07], "obj_id": 2}]\n'
        "}"
    )
    write_targets(tmp_path / "t.json", [Target(1, 2, 3, 4), Target(1, 5)])
    assert (tmp_path / "t.json").read_text() == (
        '[\n  {"im_id": 2, "inst_count": 4, "obj_id": 3, "scene_id": 1},\n  {"im_id": 5, "scene_id": 1}\n]'
    )
    write_camera(tmp_path / "camera.json", CameraInfo(K, 0.1, 640, 480))
    assert json.loads((tmp_path / "camera.json").read_text()) == {
        "cx": 325.2611, "cy": 242.04899, "depth_scale": 0.1, "fx": 572.4114, "fy": 573.57043, "height": 480, "width": 640
    }


def test_dataset_round_trip(dataset):
    ds = BopDataset(dataset)
    assert ds.scene_ids() == [1, 5]
    assert ds.im_ids(1) == [0, 4] and ds.im_ids(5) == [7]
    cam = ds.image_camera(1, 0)
    np.testing.assert_array_equal(cam.K, K)
    assert (cam.depth_scale, cam.width, cam.height) == (0.1, 64, 48)  # size from camera.json
    assert ds.camera() == CameraInfo(SMALL_K, 0.1, 64, 48)
    gt = ds.gt(1, 0)
    assert [g.obj_id for g in gt] == [1, 3]
    np.testing.assert_array_equal(gt[0].R, rot(1))
    np.testing.assert_array_equal(gt[1].t, [0.5, -1.0, 900.0])
    info = ds.scene_gt_info(1)
    assert info[0][1] == GtInfo((0, 0, 5, 5), (0, 0, 1, 1), 0.04, 25, 25, 1)
    assert info[4][0].px_count_valid is None
    mi = ds.models_info()
    assert mi[1].diameter == 102.09865754580173
    np.testing.assert_array_equal(mi[3].symmetries_discrete, np.eye(4)[None])
    assert mi[3].symmetries_continuous == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert ds.model_path(3) == dataset / "models" / "obj_000003.ply"
    assert ds.targets() == [Target(1, 0, 1, 1), Target(1, 0, 3, 1), Target(5, 7, 2, 2)]
    assert ds.targets("bop24") == [Target(1, 0), Target(5, 7)]
    assert targets_from_gt(1, ds.scene_gt(1), info, 0.1) == [Target(1, 0, 1, 1), Target(1, 4, 1, 1)]


def test_images_depth_masks(dataset):
    ds = BopDataset(dataset)
    assert ds.image_path(1, 0).name == "000000.png"
    assert ds.image_path(1, 4).name == "000004.jpg"
    assert ds.image_path(5, 7).name == "000007.tif"  # gray fallback
    im = ds.load_image(1, 0)
    assert im.shape == (48, 64, 3) and im.dtype == np.uint8 and tuple(im[0, 0]) == (200, 0, 0)  # RGB order
    gray = ds.load_image(5, 7)
    assert gray.shape == (48, 64, 3) and (gray == 99).all()  # grey -> three equal channels
    depth = ds.load_depth(1, 0)
    assert depth.dtype == np.float32 and depth[1, 1] == pytest.approx(700.0) and depth[0, 0] == 0  # 7000 x 0.1 mm
    assert ds.has_depth(1, 0) and not ds.has_depth(1, 4)
    m = ds.load_mask(1, 0, 1, visib=True)
    assert m.dtype == bool and m.sum() == 200 and m[2, 1] and not m[22, 1]
    assert ds.mask_path(1, 0, 1) == dataset / "test" / "000001" / "mask" / "000000_000001.png"
    with pytest.raises(InputError, match="image 000009 not found"):
        ds.image_path(1, 9)
    with pytest.raises(InputError, match="depth image 000004 not found"):
        ds.load_depth(1, 4)
    with pytest.raises(InputError, match="mask not found"):
        ds.load_mask(1, 0, 0)


def test_dataset_errors(tmp_path, dataset):
    with pytest.raises(InputError, match="not found"):
        BopDataset(tmp_path / "missing")
    with pytest.raises(InputError, match="split folder 'val' not found"):
        BopDataset(dataset, split="val").scene_ids()
    with pytest.raises(InputError, match="file not found"):
        BopDataset(dataset).scene_gt(5)
    with pytest.raises(InputError, match="no entry for image 3"):
        BopDataset(dataset).gt(1, 3)


def test_a_dataset_or_split_that_is_no_folder_name_is_refused(dataset):
    with pytest.raises(InputError, match="is a file, not a BOP dataset folder"):
        BopDataset(dataset / "camera.json")
    with pytest.raises(InputError, match="the split name is empty"):
        BopDataset(dataset, split="")
    for split, split_type in (("../other/test", None), (".", None), ("..", None), ("test", "a/b"), ("a\\b", None)):
        with pytest.raises(InputError, match="is not a folder name"):
            BopDataset(dataset, split, split_type)


@pytest.mark.parametrize(
    "reader, content, what",
    [
        (read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}]}', "image 0, annotation 0: missing key 'cam_t_m2c'"),
        (read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}', "'cam_R_m2c' must be a list of 9 numbers"),
        (read_scene_gt, '{"first": []}', "key 'first' is not an integer im_id"),
        (read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [NaN, 0, 900]}]}',
         "image 0, annotation 0: t holds a non-finite number"),
        (read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [2, 0, 0, 0, 2, 0, 0, 0, 2], "cam_t_m2c": [0, 0, 900]}]}',
         "image 0, annotation 0: R is not a rotation"),
        (read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1e300]}]}',
         "image 0, annotation 0: t (0 0 1e+300) lies beyond 1e+07 mm"),
        (read_scene_gt, '[1, 2]', "expected a JSON object"),
        (read_scene_camera, '{"3": {"depth_scale": 1.0}}', "image 3: missing key 'cam_K'"),
        (read_scene_camera, '{"3": {"cam_model": {"projection_params": []}}}', "non-pinhole"),
        (read_scene_gt_info, '{"1": [{"bbox_obj": [0, 0, 1, 1], "bbox_visib": [0, 0, 1, 1]}]}', "missing key 'visib_fract'"),
        (read_camera, '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 640}', "missing key 'height'"),
        (read_models_info, '{"1": {"diameter": 10, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1}}', "object 1: missing key 'size_z'"),
        (read_models_info, '{"1": {"diameter": -5, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}}',
         "object 1: 'diameter' must be positive (mm), got -5"),
        (read_models_info, '{"1": {"diameter": NaN, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}}',
         "object 1: 'diameter' must be a finite number"),
        (read_targets, '[{"scene_id": 1, "im_id": 2, "obj_id": 3}]', "target 0: missing key 'inst_count'"),
        (read_targets, '[{"scene_id": 1, "im_id": "2"}]', "'im_id' must be an integer"),
        (read_targets, '{"scene_id": 1}', "expected a JSON list"),
        (read_scene_gt, '{"0": [\n  {"obj_id": 1,}\n]}', "malformed JSON at line 2"),
    ],
)
def test_bad_dataset_files(tmp_path, reader, content, what):
    path = tmp_path / "f.json"
    path.write_text(content)
    with pytest.raises(InputError) as exc:
        reader(path)
    assert exc.value.path == path and what in exc.value.message


# ---------------------------------------------------------------------------------------------
# Real data
# ---------------------------------------------------------------------------------------------


@needs_lmo
def test_lmo_dev_known_values():
    ds = BopDataset(LMO)
    cam = ds.camera()
    assert (cam.width, cam.height, cam.depth_scale) == (640, 480, 1.0)
    np.testing.assert_array_equal(cam.K, K)
    assert ds.scene_ids() == [2]
    im_ids = ds.im_ids(2)
    assert len(im_ids) == 20 and im_ids[:3] == [3, 61, 102] and im_ids[-1] == 1144
    np.testing.assert_array_equal(ds.image_camera(2, 61).K, K)
    gt = ds.gt(2, 3)
    assert [g.obj_id for g in gt] == [1, 5, 6, 8, 9, 10, 11, 12]
    np.testing.assert_array_equal(gt[0].R[0], [0.87547542, 0.47867615, -0.06858282])
    np.testing.assert_array_equal(gt[0].t, [161.68945982, -113.74032768, 1112.83112737])
    # LM(-O) ground-truth rotations are orthonormal only to ~3e-4 (as published), kept as stored
    np.testing.assert_allclose(gt[0].R @ gt[0].R.T, np.eye(3), atol=1e-3)
    info = ds.scene_gt_info(2)[3][0]
    assert info.bbox_obj == (388, 164, 35, 47) and info.px_count_all == 1206
    assert info.visib_fract == pytest.approx(0.23880597014925373)
    targets = ds.targets()
    assert len(targets) == 149 and targets[0] == Target(2, 3, 1, 1)
    assert len({(t.scene_id, t.im_id) for t in targets}) == 20
    assert targets_from_gt(2, ds.scene_gt(2), ds.scene_gt_info(2), 0.1) == targets
    mi = ds.models_info()
    assert sorted(mi) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert mi[1].diameter == pytest.approx(102.0986575458)
    assert len(mi[10].symmetries_discrete) == 1 and len(mi[1].symmetries_discrete) == 0
    im = ds.load_image(2, 3)
    assert im.shape == (480, 640, 3) and im.dtype == np.uint8
    depth = ds.load_depth(2, 3)
    raw = np.asarray(Image.open(ds.depth_path(2, 3)))
    assert depth.shape == (480, 640) and raw.dtype == np.uint16
    np.testing.assert_array_equal(depth, raw.astype(np.float32))  # depth_scale 1.0: mm as stored
    # depth at the projection of object 5's origin is close to its translation z (~965 mm)
    t = gt[1].t
    u, v = (K @ t)[:2] / t[2]
    assert abs(depth[int(round(v)), int(round(u))] - t[2]) < 60


@needs_lmo
def test_lmo_dev_rewrite_reads_back_identical(tmp_path):
    ds = BopDataset(LMO)
    write_scene_gt(tmp_path / "scene_gt.json", ds.scene_gt(2))
    write_scene_gt_info(tmp_path / "scene_gt_info.json", ds.scene_gt_info(2))
    write_scene_camera(tmp_path / "scene_camera.json", ds.scene_camera(2))
    write_models_info(tmp_path / "models_info.json", ds.models_info())
    assert read_scene_gt(tmp_path / "scene_gt.json") == ds.scene_gt(2)
    assert read_scene_gt_info(tmp_path / "scene_gt_info.json") == ds.scene_gt_info(2)
    assert read_scene_camera(tmp_path / "scene_camera.json") == ds.scene_camera(2)
    assert read_models_info(tmp_path / "models_info.json") == ds.models_info()
    # same JSON content as the original files
    orig = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())
    assert json.loads((tmp_path / "scene_gt.json").read_text()) == orig
