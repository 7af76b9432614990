"""`--device`: auto takes what this machine has, a device it lacks is one line and exit 2."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from genflow_cli.cli import app
from genflow_cli.device import resolve_device
from genflow_cli.errors import InputError

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def test_cpu_and_auto():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@no_cuda
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "cuda:7"])
def test_cuda_without_cuda_is_an_input_error(name):
    with pytest.raises(InputError, match="sees no CUDA device"):
        resolve_device(name)


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "metal"])
def test_unknown_device_is_an_input_error(name):
    with pytest.raises(InputError):
        resolve_device(name)


@no_cuda
@pytest.mark.parametrize("command", ["estimate", "refine", "bop-csv"])
def test_cli_refuses_cuda_before_any_work(command, tmp_path):
    ex = "examples/lmo"
    args = {
        "estimate": ["estimate", f"{ex}/rgb", "--meshes", f"{ex}/models", "--camera", f"{ex}/camera.json",
                     "--detections", f"{ex}/detections.json", "--out", str(tmp_path / "o.csv")],
        "refine": ["refine", f"{ex}/rgb", "--meshes", f"{ex}/models", "--camera", f"{ex}/camera.json",
                   "--init", f"{ex}/poses_init.csv", "--out", str(tmp_path / "o.csv")],
        "bop-csv": ["bop-csv", ex, "--detections", f"{ex}/detections.json", "--out-dir", str(tmp_path)],
    }[command]
    result = CliRunner().invoke(app, args + ["--device", "cuda"])
    assert isinstance(result.exception, InputError) and "sees no CUDA device" in str(result.exception)
    assert not (tmp_path / "o.csv").exists()
