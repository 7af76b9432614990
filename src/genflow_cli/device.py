"""The one device choice of a run (`--device auto|cpu|cuda|cuda:N`): where the networks run, and
which GPU the renderer draws on.

`auto` takes the first CUDA device when this torch sees one. On a GPU the renderer's EGL context is
opened on the EGL device of the same index (NVIDIA's EGL lists its GPUs in CUDA's order unless
CUDA_VISIBLE_DEVICES reorders them; GLCONTEXT_DEVICE_INDEX overrides it).
"""

from __future__ import annotations

import torch

from .errors import InputError
from .render import renderer

DEVICE_HELP = "Where the networks run: auto (CUDA when this torch sees it), cpu, cuda or cuda:N."


def resolve_device(name: str) -> torch.device:
    """The torch device for a `--device` value (a one-line error for one this machine lacks); a
    CUDA device also becomes the renderer's EGL device, if the renderer is not made yet."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise InputError(None, f"--device {name}: this torch sees no CUDA device (a CUDA build of torch and an NVIDIA "
                                   "driver are needed; `make setup TORCH=torch` installs PyPI's CUDA build)")
        index = 0 if name == "cuda" else name.split(":", 1)[1]
        if not str(index).isdigit() or int(index) >= torch.cuda.device_count():
            raise InputError(None, f"--device {name}: this machine has CUDA devices 0 to {torch.cuda.device_count() - 1}")
        renderer.prefer_egl_device(int(index))
        return torch.device(f"cuda:{index}")
    raise InputError(None, f"--device {name}: use auto, cpu, cuda or cuda:N")
