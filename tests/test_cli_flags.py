"""What --help and -v look like to a user: flags without value hints, -v after the subcommand."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from genflow_cli.cli import app, verbose_first

EX = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def test_verbose_after_the_subcommand_moves_in_front():
    assert verbose_first(["render", "x.png", "-v"]) == ["-v", "render", "x.png"]
    assert verbose_first(["render", "--verbose", "x.png"]) == ["--verbose", "render", "x.png"]
    assert verbose_first(["-v", "render"]) == ["-v", "render"]
    assert verbose_first(["render", "x.png"]) == ["render", "x.png"]


def test_render_takes_verbose_after_its_arguments(tmp_path):
    out = tmp_path / "o.png"
    done = subprocess.run([sys.executable, "-m", "genflow_cli", "render", str(EX / "rgb" / "000003.png"), "--meshes", str(EX / "models"),
                           "--camera", str(EX / "camera.json"), "--poses", str(EX / "poses_gt.csv"), "--out", str(out), "-v"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > 1000 and "STREAM" not in done.stderr  # no image library chatter


def test_boolean_options_show_as_flags():
    text = CliRunner().invoke(app, ["refine", "--help"], env={"COLUMNS": "200"}).output
    line = next(l for l in text.splitlines() if "--no-depth" in l)
    assert "<bool>" not in line and "ignore the dataset's depth" in line
