"""Running the `genflow` command as a user does, checking its one-line errors, and the small inputs
(and damaged ones) that the fault tests give it."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path
from unittest import mock

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def genflow(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "genflow_cli", *map(str, args)], capture_output=True, text=True)


def assert_one_line_error(result: subprocess.CompletedProcess, *words: str) -> None:
    """Exit code 2, no traceback, one line on stderr that holds every word."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def damage_png_pixels(path) -> None:
    """Garble the compressed pixels of a PNG but keep its chunks' checksums right: the file looks
    whole (size and structure check out), and only decoding it fails, as when its turn comes."""
    data = bytearray(open(path, "rb").read())
    at = 8
    while data[at + 4:at + 8] != b"IDAT":
        at += 12 + struct.unpack(">I", data[at:at + 4])[0]
    n = struct.unpack(">I", data[at:at + 4])[0]
    data[at + 8 + n // 2:at + 8 + n // 2 + 64] = bytes(range(64))
    data[at + 8 + n:at + 12 + n] = struct.pack(">I", zlib.crc32(bytes(data[at + 4:at + 8 + n])))
    open(path, "wb").write(bytes(data))


def genflow_here(*args) -> subprocess.CompletedProcess:
    """`genflow` run in this process, as `main()` runs it (exit code, stdout, stderr with the log):
    a second or less where a subprocess pays 5 s to import torch; a traceback fails the test."""
    from genflow_cli.cli import main

    out, err = io.StringIO(), io.StringIO()
    handler = logging.StreamHandler(err)
    logger = logging.getLogger("genflow")
    logger.addHandler(handler)
    argv = ["genflow", *map(str, args)]
    try:
        with mock.patch("sys.argv", argv), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        logger.removeHandler(handler)
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def small_world(root):
    """The example cut down to its first object (the ape, obj_id 1) in `root`, as a user's folders
    and as a three-image BOP dataset (images 3, 4, 5 of scene 2 are copies of the example's image).
    Returns {name: path}: rgb, image, depth, camera, models, detections, init, bop."""
    root = Path(root)
    (root / "models").mkdir(parents=True)
    shutil.copy(EXAMPLE / "models" / "obj_000001.ply", root / "models")
    info = json.loads((EXAMPLE / "models" / "models_info.json").read_text())
    (root / "models" / "models_info.json").write_text(json.dumps({"1": info["1"]}))
    for folder in ("rgb", "depth"):
        (root / folder).mkdir()
        shutil.copy(EXAMPLE / folder / "000003.png", root / folder)
    shutil.copy(EXAMPLE / "camera.json", root)
    detection = json.loads((EXAMPLE / "detections.json").read_text())[0]
    assert detection["category_id"] == 1
    (root / "detections.json").write_text(json.dumps([detection]))
    lines = (EXAMPLE / "poses_gt.csv").read_text().splitlines()
    (root / "init.csv").write_text("\n".join(lines[:2]) + "\n")

    bop = root / "bop"
    scene = bop / "test" / "000002"
    for folder in ("rgb", "depth"):
        (scene / folder).mkdir(parents=True)
        for im_id in (3, 4, 5):
            shutil.copy(EXAMPLE / folder / "000003.png", scene / folder / f"{im_id:06d}.png")
    shutil.copy(EXAMPLE / "camera.json", bop)
    (bop / "models").symlink_to(root / "models")
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        first = json.loads((EXAMPLE / name).read_text())["3"]
        first = first[:1] if isinstance(first, list) else first
        (scene / name).write_text(json.dumps({str(i): first for i in (3, 4, 5)}))
    (bop / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 2, "im_id": i, "obj_id": 1, "inst_count": 1} for i in (3, 4, 5)]))
    (bop / "detections.json").write_text(json.dumps([dict(detection, image_id=i) for i in (3, 4, 5)]))
    return {"rgb": root / "rgb", "image": root / "rgb" / "000003.png", "depth": root / "depth", "camera": root / "camera.json",
            "models": root / "models", "detections": root / "detections.json", "init": root / "init.csv", "bop": bop}


def synth_with_detections(root: Path, images: int, weak_copies: bool = False) -> Path:
    """`genflow synth` of two procedural objects in one scene of `images` images, and a detections.json
    from their visible masks (score 0.9); with `weak_copies`, each image's first object also gets a
    second, weaker detection (score 0.2)."""
    import cv2

    from genflow_cli.io.bop import BopDataset
    from genflow_cli.io.detections import Detection, write_detections

    result = genflow("synth", root, "--procedural", "2", "--scenes", "1", "--images-per-scene", str(images),
                     "--objects-per-scene", "2", "--distractors", "0", "--seed", "7")
    assert result.returncode == 0, result.stderr
    bop = BopDataset(root)
    detections = []
    for im_id in bop.im_ids(0):
        for k, gt in enumerate(bop.gt(0, im_id)):
            mask = cv2.imread(str(bop.scene_dir(0) / "mask_visib" / f"{im_id:06d}_{k:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
            detections.append(Detection.from_mask(mask, gt.obj_id, 0, im_id, score=0.9))
            if weak_copies and k == 0:
                detections.append(Detection.from_mask(mask, gt.obj_id, 0, im_id, score=0.2))
    write_detections(root / "detections.json", detections)
    return root


def serial_bop_csv(dataset: Path, out: Path, *options) -> list:
    """The rows of a serial `bop-csv` run (one process, one torch thread, as each worker of a
    `--workers` or `--ray` run has) on a dataset made by `synth_with_detections`."""
    import os

    from genflow_cli.io.results import read_results

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "genflow_cli", "bop-csv", dataset, "--detections", dataset / "detections.json",
                             "--out-dir", out, *options, "--workers", "1"], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    return read_results(next(out.glob("*.csv")))


def exact_poses(rows) -> dict:
    """Per (image, object) the exact pose and score written (time aside)."""
    return {(r.scene_id, r.im_id, r.obj_id): (r.score, r.R.tobytes(), r.t.tobytes()) for r in rows}
