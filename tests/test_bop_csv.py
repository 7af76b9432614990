"""`genflow bop-csv` on a small generated BOP dataset: file name, BOP'19 instance filtering, BOP'24
mode, resume, and an image cut short (found before the run) or one that does not decode (when its
turn comes) skipped while the rest is written."""

from __future__ import annotations

import shutil

import pytest

from cli_helpers import assert_one_line_error, damage_png_pixels, genflow, synth_with_detections
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results

FAST = ["--hypotheses", "1", "--iterations", "1", "--coarse-search", "0"]  # these tests are about the files


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two images of two procedural objects, and detections from their visible masks plus, for each
    image, a second weaker detection of the first object (a BOP'19 run keeps one of the two)."""
    return synth_with_detections(tmp_path_factory.mktemp("bop") / "synthset", 2, weak_copies=True)


def test_bop19_submission_keeps_inst_count_estimates_per_object(dataset, tmp_path):
    result = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, *FAST)
    assert result.returncode == 0, result.stderr
    out = tmp_path / "genflow_synthset-test.csv"
    rows = read_results(out)
    targets = BopDataset(dataset).targets()
    assert sorted((r.im_id, r.obj_id) for r in rows) == sorted((t.im_id, t.obj_id) for t in targets)
    for im_id in {r.im_id for r in rows}:
        assert len({r.time for r in rows if r.im_id == im_id}) == 1

    before = out.read_bytes()
    again = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, *FAST)
    assert again.returncode == 0 and out.read_bytes() == before  # resumed: nothing left to do


def test_bop24_mode_keeps_every_detection_and_names_the_dataset(dataset, tmp_path):
    result = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path,
                     "--bop24", "--targets", dataset / "test_targets_bop19.json", "--dataset-name", "mine", *FAST)
    assert result.returncode == 0, result.stderr
    assert len(read_results(tmp_path / "genflow_mine-test.csv")) == 6


def test_an_image_cut_short_or_that_does_not_decode_is_skipped_and_the_rest_written(dataset, tmp_path):
    broken = tmp_path / "synthset"
    shutil.copytree(dataset, broken)
    image = next((broken / "test" / "000000" / "rgb").iterdir())
    whole = image.read_bytes()
    for name, damage, words in (
        ("cut", lambda: image.write_bytes(whole[:100]), "cut short"),  # header intact, the rest gone: found by the checks
        ("garbled", lambda: (image.write_bytes(whole), damage_png_pixels(image)), "decode"),  # looks whole: found when its turn comes
    ):
        damage()
        result = genflow("bop-csv", broken, "--detections", broken / "detections.json", "--out-dir", tmp_path / name, *FAST)
        assert result.returncode == 1, result.stderr
        said = " ".join(result.stderr.split())  # the log's lines are wrapped
        assert "skipped" in said and image.name in said and words in said
        assert len({r.im_id for r in read_results(tmp_path / name / "genflow_synthset-test.csv")}) == 1


def test_bad_method_name_is_one_line(dataset, tmp_path):
    assert_one_line_error(genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path,
                                  "--method", "gen_flow"), "underscores")
