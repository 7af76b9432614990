"""Network checkpoints on disk: {format_version, config, state_dict} plus whatever a trainer adds.

Shared by the refiner (refine/network.py) and the coarse model (coarse/network.py), so that both
validate a file the same way: every way a file can fail to be a checkpoint of the expected kind
(missing, not torch's, keys absent, another format, a config with keys the network does not know,
weights that do not fit) is an InputError naming the file.
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import torch
from torch import nn

from ..errors import InputError


def save_checkpoint(path: str | Path, format_version: int, config, net: nn.Module, **extra) -> None:
    """Write `net`'s weights with its config (a dataclass) and `extra` (step, optimizer, ...)."""
    torch.save({"format_version": format_version, "config": asdict(config), "state_dict": net.state_dict(), **extra}, path)


# what takes each of genflow's checkpoints: said when one is given where the other belongs (the two
# are easily swapped, and a list of unknown keys would not say which one the file is)
WHERE_CHECKPOINTS_GO = "a GenFlow refiner's goes to --checkpoint, a coarse model's to --coarse-checkpoint"


def read_checkpoint(path: str | Path, config_type: type, format_version: int, kind: str) -> dict:
    """The checkpoint dict, its format and config keys checked against `config_type`; `kind` names
    the network in messages ("GenFlow", "coarse model")."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"no such {kind} checkpoint")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a file that is not its own
        raise InputError(path, f"not a {kind} checkpoint ({type(e).__name__})") from None
    if not isinstance(checkpoint, dict) or not {"format_version", "config", "state_dict"} <= checkpoint.keys():
        raise InputError(path, f"not a {kind} checkpoint (needs format_version, config and state_dict)")
    config, known = checkpoint["config"], {f.name for f in fields(config_type)}
    if not isinstance(config, dict):
        raise InputError(path, "checkpoint config is not a dict")
    if not config.keys() <= known:
        raise InputError(path, f"not a {kind} checkpoint: its config has keys a {kind}'s has not "
                               f"({', '.join(sorted(set(config) - known))}); {WHERE_CHECKPOINTS_GO}")
    if checkpoint["format_version"] != format_version:
        raise InputError(path, f"checkpoint format {checkpoint['format_version']!r}, this genflow reads {format_version}")
    return checkpoint


def load_network(path: str | Path, network: type, config_type: type, format_version: int, kind: str,
                 device: str | torch.device = "cpu") -> nn.Module:
    """The network (`network(config)`) a checkpoint holds, on `device`, in eval mode; InputError when
    the file is not a checkpoint of that kind or its weights do not fit its config."""
    checkpoint = read_checkpoint(path, config_type, format_version, kind)
    net = network(config_type(**checkpoint["config"]))
    try:
        net.load_state_dict(checkpoint["state_dict"])
    except (RuntimeError, TypeError) as e:
        raise InputError(path, f"checkpoint weights do not fit its config: {str(e).splitlines()[0]}") from None
    return net.to(device).eval()
