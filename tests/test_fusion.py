"""Bayesian semantic fusion, the simulated segmenter and the fused cost map."""

import math

import pytest
import torch

from semloco import keys
from semloco.envs.catalogue import SEMANTIC_CLASSES, semantic_class_costs
from semloco.geometry import heading_to_world, map_cell_centres
from semloco.perception import (
    SemanticFusion,
    SimulatedSegmenter,
    bayes_update,
    bayes_update_log,
    confusion_matrix,
    expected_cost,
    random_obstacles,
    sample_map_layers,
)

C = len(SEMANTIC_CLASSES)


# --------------------------------------------------------------------------- bayes_update
def test_bayes_update_matches_hand_computed_three_class_example():
    # prior (0.5, 0.3, 0.2) x likelihood (0.2, 0.6, 0.2) = (0.10, 0.18, 0.04), sum 0.32.
    post = bayes_update(torch.tensor([0.5, 0.3, 0.2]), torch.tensor([0.2, 0.6, 0.2]))
    assert post.tolist() == pytest.approx([0.3125, 0.5625, 0.125], abs=1e-6)
    # A second observation: (0.3125, 0.5625, 0.125) x (0.1, 0.1, 0.8) = (0.03125, 0.05625, 0.1).
    post = bayes_update(post, torch.tensor([0.1, 0.1, 0.8]))
    assert post.tolist() == pytest.approx([0.03125 / 0.1875, 0.05625 / 0.1875, 0.1 / 0.1875], abs=1e-6)


def test_bayes_update_stays_normalised_over_100_random_updates():
    g = torch.Generator().manual_seed(0)
    belief = torch.full((64, C), 1.0 / C)
    for _ in range(100):
        likelihood = torch.rand(64, C, generator=g) ** 4  # peaky, some near zero
        likelihood[torch.rand(64, C, generator=g) < 0.1] = 0.0  # and exact zeros
        belief = bayes_update(belief, likelihood)
        assert torch.isfinite(belief).all()
        assert (belief >= 0).all()
        assert torch.allclose(belief.sum(-1), torch.ones(64), atol=1e-5)


def test_bayes_update_degenerate_inputs_never_give_nan():
    prior = torch.tensor([0.5, 0.3, 0.2])
    # No class is possible: the observation carries no information, the prior stays.
    assert bayes_update(prior, torch.zeros(3)).tolist() == pytest.approx(prior.tolist())
    # An all-zero prior counts as uniform.
    assert bayes_update(torch.zeros(3), torch.tensor([1.0, 1.0, 2.0])).tolist() == pytest.approx([0.25, 0.25, 0.5])
    assert bayes_update(torch.zeros(3), torch.zeros(3)).tolist() == pytest.approx([1 / 3] * 3)
    # Tiny and denormal values, unnormalised inputs, broadcasting.
    post = bayes_update(torch.tensor([1e-45, 1.0, 0.0]), torch.tensor([[1.0, 1e-40, 0.0], [3.0, 3.0, 3.0]]))
    assert torch.isfinite(post).all() and torch.allclose(post.sum(-1), torch.ones(2))
    assert post[1].tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)
    # The log-space version tolerates -inf everywhere.
    log_post = bayes_update_log(torch.full((3,), -math.inf), torch.full((3,), -math.inf))
    assert torch.isfinite(log_post).all()


def test_bayes_update_rejects_bad_input():
    with pytest.raises(ValueError, match="class dim"):
        bayes_update(torch.ones(3), torch.ones(4))
    with pytest.raises(ValueError, match="likelihood"):
        bayes_update(torch.ones(3), torch.tensor([0.5, -0.1, 0.6]))
    with pytest.raises(ValueError, match="prior"):
        bayes_update(torch.tensor([0.5, float("nan"), 0.5]), torch.ones(3))


def test_expected_cost():
    probs = torch.tensor([[0.5, 0.25, 0.25], [0.0, 0.0, 1.0]])
    cost = torch.tensor([0.0, 0.4, 1.0])
    assert expected_cost(probs, cost).tolist() == pytest.approx([0.35, 1.0])
    with pytest.raises(ValueError, match="probs"):
        expected_cost(probs, torch.ones(4))
    with pytest.raises(ValueError, match="class_cost"):
        expected_cost(probs, torch.ones(3, 1))


# --------------------------------------------------------------------------- segmenter
def test_confusion_matrix():
    m = confusion_matrix(4, 0.7)
    assert torch.allclose(m.sum(1), torch.ones(4))
    assert m.diagonal().tolist() == pytest.approx([0.7] * 4)
    assert m[0, 1].item() == pytest.approx(0.1)


@pytest.mark.parametrize("general", [False, True])
def test_segmenter_confuses_at_the_configured_rate(general):
    confusion = confusion_matrix(C, 0.7)
    seg = SimulatedSegmenter(confusion) if general else SimulatedSegmenter.with_accuracy(0.7, C)
    true = torch.randint(0, C, (200_000,), generator=torch.Generator().manual_seed(0))
    pred, lik = seg(true, torch.Generator().manual_seed(1))
    assert pred.dtype == torch.long and pred.shape == true.shape and lik.shape == (200_000, C)
    assert (pred == true).float().mean().item() == pytest.approx(0.7, abs=0.005)
    wrong = pred[(true == 3) & (pred != 3)]
    freq = torch.bincount(wrong, minlength=C).float() / wrong.numel()
    assert freq[3] == 0 and torch.allclose(freq[torch.arange(C) != 3], torch.full((C - 1,), 1 / (C - 1)), atol=0.01)
    # Each point's likelihood is the confusion column of its prediction: P(pred | c) over c.
    assert torch.equal(lik, confusion[:, pred].t())
    assert torch.allclose(seg.log_likelihood_class_major(pred).exp(), lik.t())


def test_segmenter_samples_a_general_confusion_matrix():
    confusion = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.5, 0.3], [0.0, 0.0, 1.0]])
    seg = SimulatedSegmenter(confusion)
    true = torch.ones(100_000, dtype=torch.long)
    pred = seg.predict(true, torch.Generator().manual_seed(0))
    freq = torch.bincount(pred, minlength=3).float() / pred.numel()
    assert freq.tolist() == pytest.approx([0.2, 0.5, 0.3], abs=0.01)
    with pytest.raises(ValueError, match="sum to 1"):
        SimulatedSegmenter(torch.tensor([[0.5, 0.2], [0.5, 0.5]]))


# --------------------------------------------------------------------------- SemanticFusion
def test_fusion_applies_bayes_rule_per_cell():
    cost = torch.tensor([0.0, 0.4, 1.0])
    fusion = SemanticFusion(1, cost, prior=torch.tensor([0.5, 0.3, 0.2]), min_probability=1e-9)
    point = torch.tensor([[[0.012, -0.037]]])
    fusion.update(point, torch.tensor([[[0.2, 0.6, 0.2]]]))
    assert fusion.probabilities(point)[0, 0].tolist() == pytest.approx([0.3125, 0.5625, 0.125], abs=1e-6)
    # Two points in the same cell (0.05 m grid) in one frame multiply, like two frames.
    two = torch.tensor([[[0.011, -0.031], [0.049, -0.001]]])
    fusion.update(two, torch.tensor([[[0.1, 0.1, 0.8], [1.0, 1.0, 1.0]]]))
    expected = [0.03125 / 0.1875, 0.05625 / 0.1875, 0.1 / 0.1875]
    assert fusion.probabilities(point)[0, 0].tolist() == pytest.approx(expected, abs=1e-6)
    assert fusion.cost(point)[0, 0].item() == pytest.approx(0.4 * expected[1] + expected[2], abs=1e-6)
    # A neighbouring cell is still unknown: the prior.
    assert fusion.probabilities(torch.tensor([[[0.051, -0.031]]]))[0, 0].tolist() == pytest.approx([0.5, 0.3, 0.2])


def test_fusion_is_world_fixed_and_reads_back_in_the_heading_frame():
    fusion = SemanticFusion(1, semantic_class_costs())
    pose = torch.tensor([[0.3, -0.2, 0.0]])
    world = heading_to_world(map_cell_centres().reshape(1, -1, 2), pose)
    label = torch.zeros(1, 720, dtype=torch.long)
    label[0, 5 * 24 + 7] = 4  # cell (5, 7) holds a tablet
    fusion.update(world, torch.nn.functional.one_hot(label, C).float())
    before = fusion.cost_map(pose)
    assert before[0, 5, 7].item() == pytest.approx(1.0, abs=1e-3)
    before[0, 5, 7] = 0.0
    assert before.max() < 1e-3  # floor everywhere else (up to the probability floor of 1e-4)
    # The robot steps 2 cells forward: the same world cell is now map cell (3, 7).
    after = fusion.cost_map(pose + torch.tensor([[0.1, 0.0, 0.0]]))
    assert after[0, 3, 7].item() == pytest.approx(1.0, abs=1e-3)
    # Cells never observed read the prior's expected cost.
    far = fusion.cost_map(pose + torch.tensor([[5.0, 0.0, 0.0]]))
    assert torch.allclose(far, semantic_class_costs().mean().expand_as(far))


def test_fusion_forgets_on_reset_and_can_change_its_mind():
    fusion = SemanticFusion(2, semantic_class_costs(), min_probability=1e-4)
    pts = torch.tensor([[[0.02, 0.02]], [[0.02, 0.02]]])
    seg = SimulatedSegmenter.with_accuracy(0.8, C)
    mug = torch.full((2, 1), 8)
    for _ in range(50):
        fusion.update(pts, seg.likelihood(mug))
    assert fusion.probabilities(pts)[:, 0, 8].min() > 0.99
    # The mug is carried away: floor observations flip the belief within a few frames.
    floor = torch.zeros(2, 1, dtype=torch.long)
    for _ in range(5):
        fusion.update(pts, seg.likelihood(floor))
    assert fusion.probabilities(pts)[:, 0, 0].min() > 0.99
    fusion.reset(torch.tensor([1]))
    probs = fusion.probabilities(pts)
    assert probs[0, 0, 0] > 0.99 and probs[1, 0].tolist() == pytest.approx([1 / C] * C)


def test_fusion_grid_too_small_for_the_window_is_rejected():
    with pytest.raises(ValueError, match="grid_size"):
        SemanticFusion(1, semantic_class_costs(), grid_size=30)
    with pytest.raises(ValueError, match="likelihood"):
        SemanticFusion(1, semantic_class_costs()).update(torch.zeros(1, 4, 2), torch.ones(1, 4, 3))


def fused_accuracy(frames, accuracy=0.7, n=32, seed=0):
    """Fraction of map cells whose fused argmax class is the true one, after ``frames`` frames."""
    g = torch.Generator().manual_seed(seed)
    obs = random_obstacles(n, 48, density=15.0, radius=1.0, generator=g)
    pose = torch.cat([0.2 * torch.randn(n, 2, generator=g), 2 * math.pi * torch.rand(n, 1, generator=g)], 1)
    seg = SimulatedSegmenter.with_accuracy(accuracy, C)
    fusion = SemanticFusion(n, semantic_class_costs())
    centres = map_cell_centres().reshape(1, -1, 2).expand(n, -1, -1)
    for _ in range(frames):
        layers = sample_map_layers(pose, obs[keys.OBSTACLE_AABB], obs[keys.OBSTACLE_HEIGHT],
                                   obs[keys.OBSTACLE_COST], obs[keys.OBSTACLE_VALID], obs[keys.OBSTACLE_LABEL])
        points = heading_to_world(centres, pose)
        _, likelihood = seg(layers.label.reshape(n, -1), g)
        probs = fusion.update(points, likelihood)
        pose = pose + torch.tensor([0.008, 0.0, 0.0])  # creeping forward at 0.4 m/s, 50 Hz
    return (probs.argmax(-1) == layers.label.reshape(n, -1)).float().mean().item()


def test_fusing_ten_frames_beats_one_frame():
    one, ten = fused_accuracy(1), fused_accuracy(10)
    assert one == pytest.approx(0.7, abs=0.02)  # a single frame is as good as the segmenter
    assert ten > 0.9 and ten > one + 0.15
