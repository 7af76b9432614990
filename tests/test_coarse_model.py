"""The learned coarse model: network, ImageNet start, training samples, learning, checkpoints, the
scorer inside CoarseEstimator, `genflow train coarse` and `--scorer learned`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from cli_helpers import assert_one_line_error, genflow, genflow_here
from genflow_cli.build import make_coarse, make_scorer
from genflow_cli.coarse.estimator import CoarseEstimator
from genflow_cli.coarse.learned import LearnedScorer
from genflow_cli.coarse.network import CoarseNet, CoarseNetConfig, load_checkpoint, read_checkpoint, save_checkpoint
from genflow_cli.config import PipelineConfig, SearchConfig
from genflow_cli.errors import InputError
from genflow_cli.features.encoder import images_to_tensor
from genflow_cli.geometry.se3 import rotation_error_deg
from genflow_cli.stages import CoarseView, Renders
from genflow_cli.synth.coarse_samples import NEGATIVE_MIN_ROT_DEG
from genflow_cli.train.coarse_data import CoarseValidationSet

TINY = CoarseNetConfig(blocks=3, input_size=64, hidden=32)
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"
TRAIN = ["--steps", "2", "--batch", "1", "--hypotheses", "2", "--objects", "2", "--workers", "0", "--val-every", "2",
         "--val-size", "1", "--blocks", "3", "--input-size", "64"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Convolutions this small gain nothing from a second thread, and on a busy machine a starved
    one stalls the other (measured 20x slower steps with two)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data() -> CoarseValidationSet:
    """Two synthetic detections with 8 labelled hypotheses each, at 64 px."""
    return CoarseValidationSet.make(size=2, crop_size=64, seed=0, hypotheses=8, objects=2)


def pairs(batch):
    H = batch["renders"].shape[1]
    return (images_to_tensor(batch["rgb"]).repeat_interleave(H, 0), images_to_tensor(batch["renders"].flatten(0, 1)),
            batch["labels"].flatten())


def test_one_logit_per_hypothesis_in_chunks_as_in_one_batch(data):
    torch.manual_seed(0)
    net = CoarseNet(TINY).eval()
    batch = data.batches[0]
    view = CoarseView(batch["rgb"][0].numpy())
    renders = Renders(batch["renders"][0].numpy(), np.zeros((8, 64, 64), bool))
    whole = LearnedScorer(net, chunk=8).logits(view, renders)
    chunked = LearnedScorer(net, chunk=3).logits(view, renders)
    assert whole.shape == (8,)
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-5)
    scores = LearnedScorer(net).score(view, renders)
    assert np.all((scores > 0) & (scores < 1)) and np.array_equal(np.argsort(scores), np.argsort(whole))


def test_stacked_stem_keeps_imagenet_on_a_render_that_matches():
    """With ImageNet weights and the render equal to the crop, the backbone computes what ImageNet's
    Lite0 does on the crop alone: the weights are really loaded, the stem's halves split ImageNet's."""
    from genflow_cli.features.encoder import IMAGENET_MEAN, IMAGENET_STD, EfficientNetLite0, load_imagenet_weights

    net = CoarseNet(CoarseNetConfig(input_size=64), imagenet=True).eval()
    lite0 = load_imagenet_weights(EfficientNetLite0()).eval()
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ours = net.features(x, x)
        normalised = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        theirs = lite0.head(lite0.blocks(lite0.stem(normalised))).mean((2, 3))
        other = net.features(x, torch.zeros_like(x))
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-4)
    assert (other - theirs).abs().max() > 0.1  # and the render does count


def test_samples_label_the_refiners_noise_positive_and_far_or_shifted_poses_negative(data):
    objects = data.sampler.generator.objects
    for b in data.batches:
        for poses, gt, labels, index in zip(b["poses"].numpy(), b["pose_gt"].numpy(), b["labels"].numpy(), b["obj_index"]):
            rot = rotation_error_deg(poses[:, :3, :3], gt[:3, :3])
            trans = np.linalg.norm(poses[:, :3, 3] - gt[:3, 3], axis=1)
            assert labels.tolist() == [1.0] * 4 + [0.0] * 4
            assert np.all(rot[:4] < 90)
            far = rot[4:] >= NEGATIVE_MIN_ROT_DEG
            shifted = trans[4:] >= 0.2 * min(objects[index].diameter, gt[2, 3])
            assert np.all(far | shifted), (rot, trans)
    assert b["renders"].shape == (2, 8, 64, 64, 3) and b["rgb"].shape == (2, 64, 64, 3)


def test_one_batch_overfits(data):
    torch.manual_seed(0)
    net = CoarseNet(replace(TINY, blocks=5), imagenet=True).train()
    observed, rendered, labels = pairs(data.batches[0])
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        loss = F.binary_cross_entropy_with_logits(net(observed, rendered), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert min(losses[-5:]) < losses[0] / 10, (losses[0], losses[-5:])


def test_checkpoint_round_trip_and_bad_files(tmp_path, data):
    torch.manual_seed(0)
    net = CoarseNet(TINY).eval()
    save_checkpoint(tmp_path / "c.pt", net, step=3)
    loaded = load_checkpoint(tmp_path / "c.pt")
    assert loaded.config == TINY and read_checkpoint(tmp_path / "c.pt")["step"] == 3
    observed, rendered, _ = pairs(data.batches[0])
    with torch.no_grad():
        torch.testing.assert_close(loaded(observed, rendered), net(observed, rendered), rtol=0, atol=0)
    with pytest.raises(InputError, match="no such coarse model checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    checkpoint = torch.load(tmp_path / "c.pt", weights_only=True)
    torch.save({**checkpoint, "config": {**checkpoint["config"], "hidden": 8}}, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not fit"):
        load_checkpoint(tmp_path / "mismatch.pt")


def test_a_refiner_checkpoint_is_sent_where_it_goes(tmp_path):
    """The two kinds of checkpoint are easily given to each other's option: the error says where it goes."""
    from genflow_cli.refine.network import PRESETS, GenFlowNet, save_checkpoint as save_refiner

    save_refiner(tmp_path / "g.pt", GenFlowNet(PRESETS["small"]))
    for read in (load_checkpoint, read_checkpoint):
        with pytest.raises(InputError, match="not a coarse model checkpoint: .*a GenFlow refiner's goes to --checkpoint") as info:
            read(tmp_path / "g.pt")
        assert info.value.path == tmp_path / "g.pt"
    assert_one_line_error(genflow_here("train", "coarse", "--out", tmp_path / "c.pt", "--from", tmp_path / "g.pt", *TRAIN),
                          "g.pt: not a coarse model checkpoint", "--checkpoint")


def test_estimator_crops_and_renders_at_the_scorers_size(data):
    seen = []

    class Recording:
        crop_size = 48

        def score(self, view, renders):
            seen.append((view.rgb.shape, renders.rgb.shape[1:], len(renders.rgb)))
            return np.zeros(len(renders.rgb))

    d = data.detections[0]
    model = data.sampler.generator.objects[d.obj_index]
    hyps = CoarseEstimator(scorer=Recording()).hypotheses(d.rgb, d.K, model, d.bbox)
    assert {(v, r) for v, r, _ in seen} == {((48, 48, 3), (48, 48, 3))}
    assert len(seen) == 2 + SearchConfig().rounds and [n for *_, n in seen[:2]] == [104, 104]  # the 2M, then the search
    assert len(hyps.poses) == sum(n for *_, n in seen)


def test_scorer_choice_and_its_errors(monkeypatch, tmp_path):
    import genflow_cli.coarse.learned as learned

    def make(**options):
        return make_scorer(PipelineConfig.from_options(**options), torch.device("cpu"))

    assert make(scorer="classical").__class__.__name__ == "ClassicalScorer"
    assert make(scorer="learned").__class__.__name__ == "LearnedScorer"  # the shipped one
    auto = make()  # the default
    assert (type(auto.masked).__name__, type(auto.boxed).__name__) == ("ClassicalScorer", "LearnedScorer")
    assert auto.crop_size == auto.boxed.crop_size
    monkeypatch.setattr(learned, "DEFAULT_CHECKPOINT", tmp_path / "coarse.pt")
    for scorer in ("learned", "auto"):
        with pytest.raises(InputError, match="no trained coarse model is installed.*--scorer classical"):
            make(scorer=scorer)
    with pytest.raises(InputError, match="unknown scorer"):
        make(scorer="magic")
    with pytest.raises(InputError, match="is for --scorer learned or auto"):
        make(scorer="classical", coarse_checkpoint=tmp_path / "c.pt")


def test_auto_alone_gives_a_box_the_weights_free_scorers_share_of_hypotheses():
    def second(**options):
        return make_coarse(PipelineConfig.from_options(**options), torch.device("cpu")).box_second

    assert type(second()).__name__ == "ClassicalScorer"  # auto, the default
    assert second(scorer="classical") is None and second(scorer="learned") is None


def test_auto_scores_a_masked_detection_classically_and_a_box_with_the_model(data):
    """The split is by detection: the same renders get the weights-free scores with a mask and the
    model's without one, and a CoarseEstimator crops at the model's size for both."""
    from genflow_cli.coarse.scorer import ClassicalScorer
    from genflow_cli.coarse.split import SplitScorer

    torch.manual_seed(0)
    model = LearnedScorer(CoarseNet(TINY))
    split = SplitScorer(masked=ClassicalScorer(), boxed=model)
    batch = data.batches[0]
    rgb, rendered = batch["rgb"][0].numpy(), batch["renders"][0].numpy()
    renders = Renders(rendered, rendered.any(-1))
    mask = np.zeros((64, 64), bool)
    mask[16:48, 16:48] = True
    np.testing.assert_array_equal(split.score(CoarseView(rgb, mask), renders), ClassicalScorer().score(CoarseView(rgb, mask), renders))
    np.testing.assert_array_equal(split.score(CoarseView(rgb), renders), model.score(CoarseView(rgb), renders))
    assert not np.allclose(split.score(CoarseView(rgb, mask), renders), split.score(CoarseView(rgb), renders))
    assert CoarseEstimator(split).crop_size == 64
    with pytest.raises(ValueError, match="different crops"):
        SplitScorer(masked=LearnedScorer(CoarseNet(replace(TINY, input_size=96))), boxed=model)


def test_train_command_resumes_and_its_checkpoint_scores_in_estimate(tmp_path):
    out = tmp_path / "c.pt"
    result = genflow("train", "coarse", "--out", out, *TRAIN)
    assert result.returncode == 0, result.stderr
    first = read_checkpoint(out)
    assert first["step"] == 2 and {"top1", "top10", "pos_rank", "bce", "acc"} <= set(first["validation"])
    assert "optimizer" in read_checkpoint(tmp_path / "c.train.pt") and first["config"]["input_size"] == 64

    result = genflow("train", "coarse", "--out", out, "--resume", *TRAIN[2:-4], "--steps", "3")  # its network, not given again
    assert result.returncode == 0, result.stderr
    second = read_checkpoint(out)
    assert second["step"] == 3
    assert (second["train_config"]["blocks"], second["train_config"]["input_size"]) == (3, 64)  # the network trained
    assert any(not torch.equal(first["state_dict"][k], second["state_dict"][k]) for k in first["state_dict"])
    steps = [json.loads(line)["step"] for line in (tmp_path / "c.log.jsonl").read_text().splitlines()]
    assert steps[-1] == 3

    smaller = tmp_path / "s.pt"  # a checkpoint fine-tuned at another crop size keeps its network, takes the new size
    result = genflow("train", "coarse", "--out", smaller, "--from", out, *TRAIN[2:-4], "--steps", "1", "--input-size", "32")
    assert result.returncode == 0, result.stderr
    tuned = read_checkpoint(smaller)
    assert tuned["config"] == {**second["config"], "input_size": 32} and tuned["steps_before"] == 3
    assert (tuned["train_config"]["blocks"], tuned["train_config"]["input_size"]) == (3, 32)

    result = genflow("estimate", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--detections", EXAMPLE / "detections.json", "--out", tmp_path / "poses.csv", "--hypotheses", "1",
                     "--iterations", "1", "--backend", "classical", "--scorer", "learned", "--coarse-checkpoint", out,
                     "--coarse-search", "1")
    assert result.returncode == 0, result.stderr


def test_a_run_from_a_checkpoint_refuses_options_that_reshape_its_network(tmp_path):
    """A resumed run keeps its network and its crop size, a --from run its network: an option that says
    otherwise would be ignored (and recorded as if it applied), so it is refused before any work."""
    save_checkpoint(tmp_path / "c.train.pt", CoarseNet(TINY))
    for option, value, kept in (("--blocks", "4", 3), ("--input-size", "32", 64)):
        assert_one_line_error(genflow_here("train", "coarse", "--out", tmp_path / "c.pt", "--resume", *TRAIN[:-4], option, value),
                              f"c.train.pt: {option} {value} differs from the run's {kept}: a resumed run keeps its network")
    save_checkpoint(tmp_path / "f.pt", CoarseNet(TINY))
    assert_one_line_error(genflow_here("train", "coarse", "--out", tmp_path / "d.pt", "--from", tmp_path / "f.pt", *TRAIN[:-4], "--blocks", "4"),
                          "f.pt: --blocks 4 differs from the --from checkpoint's 3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.train.pt", "f.pt"]


def test_scorer_learned_with_a_missing_checkpoint_is_one_line(tmp_path):
    result = genflow("estimate", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--detections", EXAMPLE / "detections.json", "--out", tmp_path / "poses.csv", "--scorer", "learned",
                     "--coarse-checkpoint", tmp_path / "none.pt")
    assert_one_line_error(result, "none.pt", "no such coarse model checkpoint")


def test_the_shipped_model_ranks_the_truth_above_other_viewpoints():
    """On held-out synthetic detections (objects it never saw), the shipped model scores the true rotation at the
    box's translation above most random viewpoints at theirs: what the coarse stage asks of it."""
    from genflow_cli.coarse.learned import DEFAULT_CHECKPOINT

    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size < 30e6
    scorer = LearnedScorer()
    data = CoarseValidationSet.make(4, scorer.crop_size, seed=7, hypotheses=2)
    estimator, rng = CoarseEstimator(scorer), np.random.default_rng(0)
    beaten = []
    for d in data.detections:
        model = data.sampler.generator.objects[d.obj_index]
        rotations = np.concatenate([d.pose_gt[None, :3, :3], Rotation.random(48, random_state=rng).as_matrix()])
        poses = np.tile(np.eye(4), (len(rotations), 1, 1))
        poses[:, :3, :3], poses[:, :3, 3] = rotations, data.sampler.box_translations(d, rotations)
        scores = estimator.score_poses(*estimator.rendered(d.rgb, d.K, model, d.bbox, None, poses))
        beaten.append(np.mean(scores[0] > scores[1:]))
    assert np.mean(beaten) > 0.9, beaten  # the shipped model: 0.99; ImageNet weights alone: 0.32
