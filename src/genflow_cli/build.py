"""The stages for a configuration (config.py): the one place that knows which class a name stands for.

    PipelineConfig ─► make_scorer ─► make_coarse ────┐
                   ─► make_backend ─► Refiner ───────┴► PoseEstimator   (`genflow estimate`)
                                      └► with_starts ─► MultiStartRefiner (`genflow refine`)

The CLI and the Python API build through here, so the two give the same poses for the same options.
`make_refiner` and `build_pose_estimator` take a PipelineConfig, or the CLI's options as keywords
(`PipelineConfig.from_options`).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from .coarse.estimator import CoarseEstimator
from .coarse.learned import LearnedScorer
from .coarse.scorer import ClassicalScorer
from .coarse.split import SplitScorer
from .config import PipelineConfig, StartsConfig
from .device import resolve_device
from .errors import InputError
from .estimate import PoseEstimator
from .refine.classical import ClassicalBackend
from .refine.depth import DepthRefiner
from .refine.genflow_backend import GenFlowBackend
from .refine.oracle import OracleBackend
from .refine.refiner import Refiner
from .refine.starts import MultiStartRefiner
from .stages import FlowBackend, PoseRefiner, Scorer


def _config(config: PipelineConfig | None, options: dict) -> PipelineConfig:
    if config is not None and options:
        raise TypeError("give a PipelineConfig or options, not both")
    return config if config is not None else PipelineConfig.from_options(**options)


def make_scorer(config: PipelineConfig, device: torch.device) -> Scorer:
    """The coarse scorer: weights-free, the learned coarse model (its checkpoint, else the shipped
    one), or (auto) the weights-free one for masked detections and the model for boxes."""
    if config.scorer == "classical":
        return ClassicalScorer()
    learned = LearnedScorer(config.coarse_checkpoint, device)
    return learned if config.scorer == "learned" else SplitScorer(masked=ClassicalScorer(), boxed=learned)


def make_coarse(config: PipelineConfig, device: torch.device) -> CoarseEstimator:
    """The coarse stage with the config's scorer; with auto, a box alone also gets half its
    hypotheses from the weights-free scorer's own search (`CoarseEstimator.box_second`)."""
    second = ClassicalScorer() if config.scorer == "auto" else None
    return CoarseEstimator(make_scorer(config, device), config.coarse, second)


def make_backend(config: PipelineConfig, device: torch.device) -> FlowBackend:
    """The refiner's flow backend: GenFlow (its checkpoint, else the shipped one), classical or oracle."""
    if config.backend == "genflow":
        return GenFlowBackend(config.checkpoint, device)
    return ClassicalBackend() if config.backend == "classical" else OracleBackend()


def with_starts(refiner: Refiner, starts: StartsConfig) -> PoseRefiner:
    """`refiner`, refining each pose from `starts.count` starts around it when more than one."""
    return refiner if starts.count == 1 else MultiStartRefiner(refiner, starts)


def _loop(config: PipelineConfig, device: torch.device) -> Refiner:
    """The loop at the crop its backend asks for (a network's training crop), else the config's."""
    backend = make_backend(config, device)
    refine = replace(config.refine, crop_size=getattr(backend, "crop_size", config.refine.crop_size),
                     mask_band_px=getattr(backend, "mask_band_px", config.refine.mask_band_px))
    return Refiner(backend, refine, DepthRefiner(config.refine.depth))


def make_refiner(config: PipelineConfig | None = None, **options) -> PoseRefiner:
    """The refiner of `genflow refine`: the loop with depth alignment, from the config's starts."""
    config = _config(config, options)
    return with_starts(_loop(config, resolve_device(config.device)), config.refine.starts)


def check_checkpoints(config: PipelineConfig) -> None:
    """Read the checkpoint files `config` names (not the networks in them): a run whose workers
    build the pipeline refuses a missing or broken one here, as a worker would, before anything is
    written."""
    from .coarse.network import read_checkpoint as read_coarse
    from .refine.network import read_checkpoint as read_genflow

    if config.backend == "genflow" and config.checkpoint is not None:
        read_genflow(config.checkpoint)
    if config.coarse_checkpoint is not None:  # the config allows one only for a scorer that reads it
        read_coarse(config.coarse_checkpoint)


def build_pose_estimator(config: PipelineConfig | None = None, **options) -> PoseEstimator:
    """The pipeline of `genflow estimate`: coarse hypotheses, refinement, the best kept."""
    config = _config(config, options)
    if config.backend == "oracle":
        raise InputError(None, "the oracle backend is for `genflow refine --dataset` only")
    device = resolve_device(config.device)
    # one start per hypothesis: the n hypotheses are the estimate's starts
    return PoseEstimator(make_coarse(config, device), _loop(config, device), config.selection)
