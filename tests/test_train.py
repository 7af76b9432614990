"""Refiner training: validation scores, the command (checkpoints, resume, errors), DDP with gloo."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from cli_helpers import assert_one_line_error, genflow, genflow_here
from genflow_cli.coarse.learned import DEFAULT_CHECKPOINT as SHIPPED_COARSE
from genflow_cli.refine.genflow_backend import DEFAULT_CHECKPOINT as SHIPPED, GenFlowBackend
from genflow_cli.refine.network import load_checkpoint, read_checkpoint
from genflow_cli.train.data import ValidationSet
from genflow_cli.train.refiner import TrainConfig, learning_rate, pose_weight
from genflow_cli.train.validation import pose_scores

TINY = ["--steps", "2", "--batch", "1", "--objects", "2", "--workers", "0", "--val-every", "2", "--val-size", "2"]


@pytest.fixture(scope="module")
def validation_set() -> ValidationSet:
    return ValidationSet.make(size=6, crop_size=64, seed=0, batch=4, objects=2)


def test_validation_scores_truth_as_perfect_and_the_initial_noise_as_not(validation_set):
    batches = validation_set.batches
    truth = np.concatenate([b["pose_gt"].numpy() for b in batches])
    initial = np.concatenate([b["pose_init"].numpy() for b in batches])
    perfect = pose_scores(truth, batches)
    assert perfect["ar_mspd"] == perfect["ar_mssd"] == 1.0
    assert perfect["rot_deg"] < 1e-3 and perfect["trans_mm"] < 1e-6
    noisy = pose_scores(initial, batches)
    assert noisy["ar_mssd"] < 0.8 and noisy["rot_deg"] > 3.0


def test_validation_objects_are_not_training_objects(validation_set):
    from genflow_cli.synth.samples import SampleGenerator

    train = SampleGenerator(n_procedural=2, seed=0).objects
    held_out = validation_set.generator.objects
    assert all(not np.array_equal(a.vertices, b.vertices) for a in train for b in held_out)


def test_schedules_warm_up_decay_and_ramp_the_pose_term_in():
    c = TrainConfig(steps=1000, lr=1e-3, warmup=100, decay_fraction=0.2, pose_start=200, pose_weight=10.0)
    assert learning_rate(c, 0) == pytest.approx(1e-5)
    assert learning_rate(c, 500) == pytest.approx(1e-3)
    assert learning_rate(c, 999) == pytest.approx(1e-4, rel=0.05)
    assert pose_weight(c, 100) == 0.0 and pose_weight(c, 300) == pytest.approx(5.0) and pose_weight(c, 900) == 10.0


def test_train_command_writes_a_loadable_checkpoint_and_resumes(tmp_path):
    out = tmp_path / "g.pt"
    result = genflow("train", "refiner", "--out", out, *TINY)
    assert result.returncode == 0, result.stderr
    first = read_checkpoint(out)
    assert first["step"] == 2 and set(first["validation"]) >= {"ar_mspd", "ar_mssd", "init_ar_mspd"}
    assert "optimizer" not in first and "optimizer" in read_checkpoint(tmp_path / "g.train.pt")
    net = load_checkpoint(out)
    assert net.config.crop_size == 128  # the small preset

    result = genflow("train", "refiner", "--out", out, "--resume", *TINY[2:], "--steps", "3")
    assert result.returncode == 0, result.stderr
    second = read_checkpoint(out)
    assert second["step"] == 3
    changed = [not torch.equal(first["state_dict"][k], second["state_dict"][k]) for k in first["state_dict"]]
    assert any(changed)
    steps = [json.loads(line)["step"] for line in (tmp_path / "g.log.jsonl").read_text().splitlines()]
    assert steps[-1] == 3

    (tmp_path / "h.log.jsonl").write_text('{"step": 99}\n')  # an earlier run's log at the new run's name
    result = genflow("train", "refiner", "--out", tmp_path / "h.pt", "--from", out, *TINY[2:], "--steps", "1", "--mask-band", "3")
    assert result.returncode == 0, result.stderr
    logged = [json.loads(line)["step"] for line in (tmp_path / "h.log.jsonl").read_text().splitlines()]
    assert 99 not in logged and logged[-1] == 1  # a new run starts its own log
    started = read_checkpoint(tmp_path / "h.pt")
    assert started["step"] == 1 and started["steps_before"] == 3  # the network's training, all of it, is on record
    assert first["config"]["mask_band_px"] == 0 and started["config"]["mask_band_px"] == 3  # what the network was trained to see
    assert GenFlowBackend(tmp_path / "h.pt").mask_band_px == 3
    gap = max((second["state_dict"][k].float() - started["state_dict"][k].float()).abs().max() for k in second["state_dict"])
    assert 0 < gap < 1e-3  # one warm-up step away from the weights it started from, not a new network


def test_train_command_bad_input_is_one_line(tmp_path):
    assert_one_line_error(genflow("train", "refiner", "--out", tmp_path / "g.pt", "--resume"), "g.train.pt")
    assert_one_line_error(genflow("train", "refiner", "--out", tmp_path / "g.pt", "--preset", "huge"), "preset")
    assert_one_line_error(genflow("train", "refiner", "--out", tmp_path / "g.pt", "--steps", "0"), "--steps")
    assert_one_line_error(genflow("train", "refiner", "--out", tmp_path / "g.pt", "--mask-band", "-1"), "--mask-band")


def _files(folder) -> dict[str, bytes]:
    """Every file under `folder` with its bytes (a link as where it points): to show a run left them as they were."""
    return {str(p.relative_to(folder)): os.readlink(p).encode() if p.is_symlink() else p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file() or p.is_symlink()}


def test_train_never_writes_over_the_checkpoint_it_starts_from(tmp_path):
    """NAME.pt, NAME.train.pt and NAME.log.jsonl are each refused, before any work, where they would be
    the --from checkpoint (by another spelling or a link too), or the one --resume goes on from."""
    shutil.copy(SHIPPED, tmp_path / "g.pt")
    shutil.copy(SHIPPED, tmp_path / "s.train.pt")
    (tmp_path / "l.log.jsonl").symlink_to(tmp_path / "g.pt")
    shutil.copy(SHIPPED, tmp_path / "r.train.pt")
    (tmp_path / "r.pt").symlink_to(tmp_path / "r.train.pt")
    before = _files(tmp_path)
    for out, start, named in ((tmp_path / "g.pt", tmp_path / "g.pt", "g.pt: is the --from checkpoint"),
                              (tmp_path / "." / "g.pt", tmp_path / "g.pt", "is the --from checkpoint"),
                              (tmp_path / "s.pt", tmp_path / "s.train.pt", "s.train.pt: is the --from checkpoint"),
                              (tmp_path / "l.pt", tmp_path / "g.pt", "l.log.jsonl: is the --from checkpoint")):
        assert_one_line_error(genflow_here("train", "refiner", "--from", start, "--out", out, *TINY), named)
    assert_one_line_error(genflow_here("train", "refiner", "--resume", "--out", tmp_path / "r.pt", *TINY),
                          "r.pt: is the --resume checkpoint")
    assert _files(tmp_path) == before


def test_an_out_the_run_could_not_write_is_refused_before_any_work(tmp_path):
    (tmp_path / "tr").mkdir()
    (tmp_path / "gt.csv").write_text("x\n")
    before = _files(tmp_path)
    for out, named in ((tmp_path / "tr", "tr: is a folder"), (tmp_path / "gt.csv" / "x.pt", "gt.csv: is a file, not a folder"),
                       (tmp_path / "gt.csv", "gt.csv: output needs a file name ending in .pt")):
        assert_one_line_error(genflow_here("train", "refiner", "--out", out, *TINY), named, "(--out)")
    (tmp_path / "n.log.jsonl").mkdir()
    assert_one_line_error(genflow_here("train", "refiner", "--out", tmp_path / "n.pt", *TINY),
                          "n.log.jsonl: is a folder", "beside --out")
    assert _files(tmp_path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["gt.csv", "n.log.jsonl", "tr"]


def test_a_run_from_a_checkpoint_refuses_a_preset_that_is_not_its_networks(tmp_path):
    """A resumed or --from run trains the checkpoint's network: a --preset it would ignore (and record)
    is refused; one that matches, or none, goes on."""
    shutil.copy(SHIPPED, tmp_path / "g.train.pt")  # the small preset's network
    assert_one_line_error(genflow_here("train", "refiner", "--out", tmp_path / "g.pt", "--resume", "--preset", "default", *TINY),
                          "g.train.pt: --preset default differs from the run's small: a resumed run keeps its network")
    assert_one_line_error(genflow_here("train", "refiner", "--out", tmp_path / "h.pt", "--from", SHIPPED, "--preset", "default", *TINY),
                          "--preset default differs from the --from checkpoint's small")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.train.pt"]


def test_a_coarse_checkpoint_given_to_the_refiner_trainer_is_sent_where_it_goes(tmp_path):
    assert_one_line_error(genflow_here("train", "refiner", "--out", tmp_path / "g.pt", "--from", SHIPPED_COARSE, *TINY),
                          "coarse.pt: not a GenFlow checkpoint", "a coarse model's to --coarse-checkpoint")
    assert not any(tmp_path.iterdir())


def test_a_checkpoint_that_fails_to_save_leaves_no_part_of_a_file(tmp_path):
    run = _run_of(torch.nn.Linear(3, 1), tmp_path)
    run.state_path, run.scores, run.steps_before, run.config = tmp_path / "n.train.pt", {}, 0, TrainConfig()

    def save_network(f, **extra):
        torch.save({"the first half": "of a checkpoint"}, f)
        raise KeyboardInterrupt  # Ctrl-C before the rest is written

    run.save_network = save_network
    with pytest.raises(KeyboardInterrupt):
        run._save()
    assert not any(tmp_path.iterdir())


DDP_WORKER = """
import sys, torch
from pathlib import Path
from genflow_cli.train.loop import Distributed
from genflow_cli.train.refiner import TrainConfig, _Run
from rich.console import Console
out = Path(sys.argv[1])
place = Distributed("cpu")
run = _Run(out / "g.pt", TrainConfig(steps=2, batch=1, objects=2, workers=0, val_every=2, val_size=2), False, place, Console(stderr=True))
initial = {k: v.clone() for k, v in run.net.state_dict().items()}
run.run()
assert any(not torch.equal(initial[k], v) for k, v in run.net.state_dict().items()), "no training happened"
torch.save(run.net.state_dict(), out / f"rank{place.rank}.pt")
place.close()
"""


def test_two_gloo_processes_under_torchrun_train_one_network(tmp_path):
    """Each rank draws its own samples; DDP averages the gradients, so both end with the same weights."""
    script = tmp_path / "worker.py"
    script.write_text(DDP_WORKER)
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             str(script), str(tmp_path)], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    assert all(torch.equal(ranks[0][k], ranks[1][k]) for k in ranks[0])
    assert read_checkpoint(tmp_path / "g.pt")["step"] == 2


def test_ranks_draw_different_samples():
    from genflow_cli.train.data import DataConfig, SampleStream

    config = DataConfig(batch=1, objects=2, crop_size=64)
    a, b = (next(iter(SampleStream(config, rank=r))) for r in (0, 1))
    assert not np.array_equal(a["pose_gt"].numpy(), b["pose_gt"].numpy())


def test_the_shipped_checkpoint_loads_and_was_validated_better_than_its_start():
    from genflow_cli.refine.genflow_backend import DEFAULT_CHECKPOINT, GenFlowBackend

    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size < 30e6
    checkpoint = read_checkpoint(DEFAULT_CHECKPOINT)
    scores = checkpoint["validation"]
    assert scores["ar_mspd"] > scores["init_ar_mspd"] + 0.2 and scores["rot_deg"] < scores["init_rot_deg"] / 2
    backend = GenFlowBackend()  # no argument: the shipped one
    assert backend.crop_size == checkpoint["config"]["crop_size"]


def _run_of(net: torch.nn.Module, tmp_path):
    """A training run reduced to what its optimizer step and its checkpoint guard use."""
    from genflow_cli.train.loop import TrainingRun

    run = TrainingRun.__new__(TrainingRun)
    run.net, run.optimizer, run.skipped, run.step, run.out = net, torch.optim.AdamW(net.parameters(), 1e-2), 0, 7, tmp_path / "n.pt"
    return run


def test_a_step_whose_gradient_is_not_finite_leaves_the_weights_as_they_were(tmp_path):
    net = torch.nn.Linear(3, 1)
    run = _run_of(net, tmp_path)
    before = [p.detach().clone() for p in net.parameters()]
    x = torch.tensor([[0.0, 1.0, 2.0]])
    run.optimize(torch.sqrt(net(x) * 0.0).sum())  # a finite loss (0) whose gradient is NaN (inf * 0)
    assert run.skipped == 1 and all(torch.equal(a, b) for a, b in zip(before, net.parameters()))
    run.optimize(torch.tensor(float("nan")) * net(x).sum())  # a loss that is not finite
    assert run.skipped == 2 and all(torch.equal(a, b) for a, b in zip(before, net.parameters()))
    run.optimize((net(x) ** 2).sum())
    assert run.skipped == 2 and not all(torch.equal(a, b) for a, b in zip(before, net.parameters()))


def test_weights_that_are_not_finite_are_never_saved(tmp_path):
    net = torch.nn.Linear(3, 1)
    run = _run_of(net, tmp_path)
    with torch.no_grad():
        net.weight[0, 0] = float("nan")
    with pytest.raises(RuntimeError, match="no longer finite"):
        run._save()
    assert not run.out.exists()
