"""Detections made for a user's own images: a `file_name` in the BOP/CNOS JSON, CNOS's image_id 0
for the one input image, the message when nothing matches, and the file names of images without
numbers kept beside the results."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from genflow_cli.cli import app
from genflow_cli.errors import InputError
from genflow_cli.io.detections import load_detections, write_detections
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.pipeline import prepare_jobs

EX = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def _entries(**change) -> list[dict]:
    entries = json.loads((EX / "detections.json").read_text())[:2]
    return [{**e, **change} for e in entries]


def _folder(tmp_path: Path, *names: str) -> Path:
    folder = tmp_path / "rgb"
    folder.mkdir()
    for name in names:
        shutil.copy(EX / "rgb" / "000003.png", folder / name)
    return folder


def test_a_file_name_field_matches_its_image(tmp_path):
    images = _folder(tmp_path, "000003.png", "000004.png")
    dets = tmp_path / "d.json"
    dets.write_text(json.dumps(_entries(image_id=0, file_name="captures/000004.png")))
    jobs = prepare_jobs(images, EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert [len(j.detections) for j in jobs] == [0, 2]  # by its name, not by image_id 0
    assert load_detections(dets)[0].image == "000004.png"
    again = tmp_path / "again.json"
    write_detections(again, load_detections(dets))
    assert json.loads(again.read_text())[0]["file_name"] == "000004.png"  # kept when written


def test_a_box_csv_image_given_as_a_path_matches_as_a_file_name_does(tmp_path):
    images = _folder(tmp_path, "000003.png", "000004.png")
    dets = tmp_path / "d.csv"
    dets.write_text("image,obj_id,x,y,w,h\nrgb/000004.png,1,10,10,50,50\ncaptures/000003,1,10,10,50,50\n")
    jobs = prepare_jobs(images, EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert [[d.index for d in j.detections] for j in jobs] == [[1], [0]]  # by name, and by stem, as a JSON file_name


def test_cnos_image_id_0_is_taken_for_the_one_input_image(tmp_path, caplog):
    dets = tmp_path / "d.json"
    dets.write_text(json.dumps(_entries(image_id=0)))
    with caplog.at_level(logging.WARNING, logger="genflow"):
        jobs = prepare_jobs(_folder(tmp_path, "000003.png"), EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert len(jobs[0].detections) == 2
    assert "all are for one image (image_id 0): taken for it" in caplog.text


def test_an_image_without_a_number_takes_the_image_id_of_the_detections_taken_for_it(tmp_path):
    """Its rows then say the image the detector said (a numbered image keeps its own number)."""
    dets = tmp_path / "d.json"
    dets.write_text(json.dumps(_entries(image_id=3)))
    jobs = prepare_jobs(_folder(tmp_path, "000002_000003.png"), EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert [(len(j.detections), j.im_id) for j in jobs] == [(2, 3)]
    dets.write_text(json.dumps(_entries(image_id=0)))
    (tmp_path / "numbered").mkdir()
    jobs = prepare_jobs(_folder(tmp_path / "numbered", "000007.png"), EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert [(len(j.detections), j.im_id) for j in jobs] == [(2, 7)]


def test_no_match_says_how_images_are_matched(tmp_path):
    dets = tmp_path / "d.json"
    dets.write_text(json.dumps(_entries(image_id=99)))
    with pytest.raises(InputError, match="file name it gives, else the one whose name's number is its image_id"):
        prepare_jobs(_folder(tmp_path, "000003.png", "000004.png"), EX / "camera.json", dets, MeshLibrary(EX / "models"))


def test_images_without_numbers_keep_their_names_beside_the_results(tmp_path):
    images = _folder(tmp_path, "kitchen.png")
    dets = tmp_path / "d.csv"
    first = json.loads((EX / "detections.json").read_text())[0]
    x, y, w, h = first["bbox"]
    dets.write_text(f"image,obj_id,x,y,w,h,score\nkitchen.png,{first['category_id']},{x},{y},{w},{h},0.9\n")
    out = tmp_path / "poses.csv"
    result = CliRunner().invoke(app, ["estimate", str(images), "--meshes", str(EX / "models"), "--camera", str(EX / "camera.json"),
                                      "--detections", str(dets), "--out", str(out), "--hypotheses", "1", "--iterations", "1",
                                      "--coarse-search", "0", "--backend", "classical"])
    assert result.exit_code == 0, result.output
    names = json.loads((tmp_path / "poses.images.json").read_text())
    assert names == [{"scene_id": 0, "im_id": 0, "file_name": "kitchen.png"}]
    assert out.read_text().splitlines()[1].startswith("0,0,")


def test_an_image_without_a_number_gets_an_id_no_numbered_image_has(tmp_path):
    """Its place in the folder (2 here) would be 000002.png's id: two images' rows and pictures alike."""
    images = _folder(tmp_path, "000002.png", "000003.png", "my photo.png")
    dets = tmp_path / "d.json"
    dets.write_text(json.dumps(_entries(image_id=3)))
    jobs = prepare_jobs(images, EX / "camera.json", dets, MeshLibrary(EX / "models"))
    assert [(j.path.name, j.im_id) for j in jobs] == [("000002.png", 2), ("000003.png", 3), ("my photo.png", 4)]
