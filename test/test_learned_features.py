"""SuperPoint + LightGlue front-end with randomly initialised weights written to disk.

Trained weights are not available to the tests, so they check what holds for any weights:
output contracts, NMS/border/top-k post-processing, agreement of sparse and dense
descriptors, validity and symmetry of matches, the checkpoint layout, and weight-file errors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hero_slam_core.errors import ConfigError
from hero_slam_core.features.base import DenseDescriptors, FrameFeatures, to_gray_uint8
from hero_slam_core.features.learned import SuperPointLightGlue
from hero_slam_core.features.lightglue import (
    CrossBlock,
    FourierPositionEncoding,
    LightGlue,
    SelfBlock,
    log_assignment,
    mutual_matches,
    normalize_keypoints,
)
from hero_slam_core.features.superpoint import (
    SuperPoint,
    non_maximum_suppression,
    sample_descriptors,
)

WIDTH, HEIGHT = 160, 120


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    superpoint, lightglue = root / "superpoint_v1.pth", root / "superpoint_lightglue.pth"
    torch.save(SuperPoint().state_dict(), superpoint)
    torch.save(LightGlue().state_dict(), lightglue)
    return superpoint, lightglue


def front_end(weights: tuple[Path, Path], **kwargs: object) -> SuperPointLightGlue:
    return SuperPointLightGlue(*weights, **kwargs)


@pytest.fixture(scope="module")
def matcher(weights: tuple[Path, Path]) -> SuperPointLightGlue:
    """The front-end with default settings, shared by tests that do not change them."""
    return front_end(weights)


def image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((HEIGHT, WIDTH, 3), dtype=np.float32)


def gray_tensor(color: np.ndarray) -> torch.Tensor:
    """The network input the front-end builds from ``color``."""
    return torch.from_numpy(to_gray_uint8(color)).float()[None, None] / 255.0


def _pairs(rows: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in rows}


def test_detect_outputs(weights):
    features = front_end(weights, max_keypoints=64).detect(image(0))
    n = len(features)
    assert n == 64  # random weights give far more candidates than that
    assert features.keypoints.shape == (n, 2) and features.keypoints.dtype == np.float32
    assert isinstance(features.descriptors, torch.Tensor)
    assert features.descriptors.shape == (n, 256) and features.descriptors.dtype == torch.float32
    assert torch.allclose(features.descriptors.norm(dim=1), torch.ones(n), atol=1e-5)
    assert features.scores.shape == (n,)
    assert np.all(np.diff(features.scores) <= 0) and np.all(features.scores > 0.005)
    assert features.image_size == (WIDTH, HEIGHT)
    assert features.dense.stride == 8
    assert features.dense.values.shape == (256, HEIGHT // 8, WIDTH // 8)
    assert torch.allclose(features.dense.values.norm(dim=0), torch.ones(HEIGHT // 8, WIDTH // 8), atol=1e-5)


def test_max_keypoints_keeps_the_strongest(weights):
    everything = front_end(weights, max_keypoints=None).detect(image(1))
    top = front_end(weights, max_keypoints=30).detect(image(1))
    assert len(everything) > 30 and len(top) == 30
    np.testing.assert_array_equal(top.keypoints, everything.keypoints[:30])
    np.testing.assert_allclose(top.scores, np.sort(everything.scores)[::-1][:30])


def _closest_max_norm_distance(keypoints: np.ndarray) -> float:
    gaps = np.abs(keypoints[:, None] - keypoints[None]).max(axis=2)
    np.fill_diagonal(gaps, np.inf)
    return float(gaps.min())


@pytest.mark.parametrize("radius", [2, 4, 6])
def test_nms_separates_keypoints_by_more_than_the_radius(weights, radius):
    keypoints = front_end(weights, max_keypoints=None, nms_radius=radius).detect(image(2)).keypoints
    assert len(keypoints) > 10
    assert _closest_max_norm_distance(keypoints) > radius


def test_without_nms_neighbouring_pixels_are_kept(weights):
    keypoints = front_end(weights, max_keypoints=None, nms_radius=0).detect(image(2)).keypoints
    present = {(int(x), int(y)) for x, y in keypoints}
    assert any((x + 1, y) in present for x, y in present)


def test_nms_revives_points_outranked_only_by_suppressed_ones():
    heatmap = torch.zeros(9, 20)
    heatmap[4, 2], heatmap[4, 5], heatmap[4, 8], heatmap[4, 15] = 0.9, 0.8, 0.7, 0.6
    kept = non_maximum_suppression(heatmap, radius=4)
    # 0.8 falls to 0.9; 0.7 was only outranked by 0.8, so greedy NMS keeps it.
    assert torch.nonzero(kept).tolist() == [[4, 2], [4, 8], [4, 15]]


def test_keypoints_avoid_the_border(weights):
    superpoint = SuperPoint(max_keypoints=None, remove_borders=0)
    superpoint.load_state_dict(torch.load(weights[0], weights_only=True))
    with torch.inference_mode():
        unbounded = superpoint(gray_tensor(image(3))).keypoints.numpy()
    near_border = (unbounded < 4).any(axis=1) | (unbounded >= [WIDTH - 4, HEIGHT - 4]).any(axis=1)
    assert near_border.any()  # otherwise the check below would prove nothing

    keypoints = front_end(weights, max_keypoints=None).detect(image(3)).keypoints
    assert np.all(keypoints >= 4) and np.all(keypoints < [WIDTH - 4, HEIGHT - 4])
    assert _pairs(keypoints) == _pairs(unbounded[~near_border])  # nothing else is lost


def test_dense_map_at_keypoints_gives_keypoint_descriptors(matcher):
    features = matcher.detect(image(4))
    xy = torch.from_numpy(features.keypoints)
    sampled = F.normalize(features.dense.sample(xy), dim=1)
    torch.testing.assert_close(sampled, features.descriptors, atol=1e-5, rtol=0)


def test_descriptors_at_cell_centres_are_the_cell_values():
    torch.manual_seed(3)
    values = F.normalize(torch.randn(8, 3, 4), dim=0)
    dense = DenseDescriptors(values=values, stride=8)
    cells = torch.tensor([[0, 0], [3, 2], [1, 1], [2, 0]])
    centres = cells.float() * 8 + 3.5
    torch.testing.assert_close(sample_descriptors(dense, centres), values[:, cells[:, 1], cells[:, 0]].T)
    halfway = sample_descriptors(dense, torch.tensor([[7.5, 3.5]]))
    torch.testing.assert_close(halfway[0], F.normalize(values[:, 0, 0] + values[:, 0, 1], dim=0))


def test_dense_map_supports_a_descriptor_loss(matcher):
    dense = matcher.detect(image(5)).dense
    xy = torch.tensor([[40.3, 30.7], [81.2, 55.9]], requires_grad=True)
    dense.sample(xy).sum().backward()
    assert xy.grad is not None and torch.isfinite(xy.grad).all() and xy.grad.abs().sum() > 0


@pytest.fixture(scope="module")
def quiet_glue(weights: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """LightGlue weights whose layers only nudge the descriptors and whose final head compares
    them directly: with these, correct matches are known without trained weights."""
    state = torch.load(weights[1], weights_only=True)
    for key in state:
        if ".ffn.3." in key:
            state[key] *= 0.01
    state["log_assignment.8.final_proj.weight"] = torch.eye(256) * 16.0
    state["log_assignment.8.final_proj.bias"] = torch.zeros(256)
    state["log_assignment.8.matchability.weight"] = torch.zeros(1, 256)
    state["log_assignment.8.matchability.bias"] = torch.full((1,), 6.0)
    path = tmp_path_factory.mktemp("quiet") / "superpoint_lightglue.pth"
    torch.save(state, path)
    return path


def synthetic_pair(
    seed: int, shared: int = 80, extra: int = 20
) -> tuple[FrameFeatures, FrameFeatures, set[tuple[int, int]]]:
    """Two keypoint sets sharing ``shared`` points (shifted, reordered, descriptors noisier
    the later they come) plus ``extra`` unrelated points each, and the true pairs."""
    g = torch.Generator().manual_seed(seed)
    n, size = shared + extra, torch.tensor([WIDTH - 10.0, HEIGHT - 10.0])
    keypoints0 = torch.rand(n, 2, generator=g) * size + 5
    descriptors0 = F.normalize(torch.randn(n, 256, generator=g), dim=1)
    source = torch.randperm(n, generator=g)[:shared]
    noise = torch.linspace(0.02, 0.25, shared)[:, None] * torch.randn(shared, 256, generator=g)
    keypoints1 = torch.cat([keypoints0[source] + torch.tensor([3.0, 2.0]), torch.rand(extra, 2, generator=g) * size])
    descriptors1 = torch.cat([descriptors0[source] + noise, torch.randn(extra, 256, generator=g)])

    def frame(keypoints: torch.Tensor, descriptors: torch.Tensor) -> FrameFeatures:
        return FrameFeatures(keypoints.numpy(), F.normalize(descriptors, dim=1), np.ones(n), (WIDTH, HEIGHT))

    truth = {(int(i), j) for j, i in enumerate(source)}
    return frame(keypoints0, descriptors0), frame(keypoints1, descriptors1), truth


def test_detected_features_match_into_valid_mutual_pairs(weights):
    matcher = front_end(weights, max_keypoints=100, match_threshold=0.0)
    first, second = matcher.detect(image(6)), matcher.detect(image(7))
    matches = matcher.match(first, second)
    assert matches.dtype == np.int64 and matches.ndim == 2 and matches.shape[1] == 2
    assert len(matches) > 0  # random weights give few mutual pairs, but always one
    assert np.all((matches >= 0) & (matches < [len(first), len(second)]))
    assert len(np.unique(matches[:, 0])) == len(matches) and len(np.unique(matches[:, 1])) == len(matches)
    rows = np.unique(matches[:, 0])[::2]  # matches may start from these first keypoints only
    assert np.array_equal(matcher.match(first, second, rows), matches[np.isin(matches[:, 0], rows)])


def test_matching_finds_the_true_pairs_and_only_those(weights, quiet_glue):
    first, second, truth = synthetic_pair(0)
    matches = _pairs(SuperPointLightGlue(weights[0], quiet_glue).match(first, second))
    assert matches <= truth  # no unrelated point and no wrong partner is matched
    assert len(matches) >= 0.75 * len(truth)


def test_match_threshold_drops_the_less_probable_pairs(weights, quiet_glue):
    first, second, _ = synthetic_pair(1)
    loose = SuperPointLightGlue(weights[0], quiet_glue, match_threshold=0.0)
    with torch.inference_mode():
        pairs, probability = loose.lightglue(
            torch.from_numpy(first.keypoints), first.descriptors, first.image_size,
            torch.from_numpy(second.keypoints), second.descriptors, second.image_size,
        )
    threshold = float(probability.median())
    expected = _pairs(pairs[probability > threshold].numpy())
    strict = _pairs(SuperPointLightGlue(weights[0], quiet_glue, match_threshold=threshold).match(first, second))
    assert 0 < len(strict) < len(pairs) and strict == expected


def _assignment(matcher: SuperPointLightGlue, first: FrameFeatures, second: FrameFeatures) -> torch.Tensor:
    with torch.inference_mode():
        return matcher.lightglue.assignment(
            torch.from_numpy(first.keypoints), first.descriptors, first.image_size,
            torch.from_numpy(second.keypoints), second.descriptors, second.image_size,
        )[0]


def test_swapping_the_images_transposes_the_assignment(matcher):
    first, second, _ = synthetic_pair(2, shared=50, extra=30)
    forward, backward = _assignment(matcher, first, second), _assignment(matcher, second, first)
    torch.testing.assert_close(backward.T, forward, atol=1e-4, rtol=1e-4)


def test_reordering_keypoints_reorders_the_assignment(matcher):
    first, second, _ = synthetic_pair(3, shared=50, extra=30)
    order = torch.from_numpy(np.random.default_rng(0).permutation(len(second)))
    shuffled = FrameFeatures(
        second.keypoints[order.numpy()], second.descriptors[order], second.scores, second.image_size
    )
    original, reordered = _assignment(matcher, first, second), _assignment(matcher, first, shuffled)
    torch.testing.assert_close(reordered[:, :-1], original[:, :-1][:, order], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(reordered[:, -1], original[:, -1], atol=1e-4, rtol=1e-4)


def test_no_keypoints_give_no_matches(matcher):
    first, _, _ = synthetic_pair(4)
    empty = FrameFeatures(np.zeros((0, 2), np.float32), torch.zeros(0, 256), np.zeros(0), (WIDTH, HEIGHT))
    assert matcher.match(empty, first).shape == (0, 2)
    assert matcher.match(first, empty).shape == (0, 2)


def test_log_assignment_recovers_a_clear_permutation():
    order = torch.tensor([3, 0, 4, 1, 5, 2])
    sim = torch.randn(1, 6, 6) * 0.1
    sim[0, torch.arange(6), order] += 12.0
    z0, z1 = torch.full((1, 6, 1), 8.0), torch.full((1, 6, 1), 8.0)
    matches, probability = mutual_matches(log_assignment(sim, z0, z1), 0.1)
    assert matches.tolist() == [[i, int(j)] for i, j in enumerate(order)]
    assert torch.all(probability > 0.99)

    z0[0, 2] = -8.0  # point 2 of the first image is declared unmatchable: its dustbin wins
    scores = log_assignment(sim, z0, z1)
    assert scores[0, 2, -1] > scores[0, 2, :-1].max()
    matches, _ = mutual_matches(scores, 0.1)
    assert 2 not in matches[:, 0].tolist() and len(matches) == 5
    assert len(mutual_matches(scores, 0.0)[0]) == 6  # still the mutual best, below threshold


def test_keypoints_are_normalised_by_half_the_longer_side():
    corners = torch.tensor([[0.0, 0.0], [640.0, 480.0], [320.0, 240.0]])
    expected = torch.tensor([[-1.0, -0.75], [1.0, 0.75], [0.0, 0.0]])
    torch.testing.assert_close(normalize_keypoints(corners, (640, 480)), expected)


def _rotary(x: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Reference rotary encoding: channel pairs (2i, 2i+1) as complex numbers turned by phase_i."""
    turned = torch.complex(x[..., 0::2], x[..., 1::2]) * torch.polar(torch.ones_like(phase), phase)
    return torch.stack([turned.real, turned.imag], dim=-1).flatten(-2)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, dim: int) -> torch.Tensor:
    return (q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])).softmax(dim=dim) @ v


def test_self_block_reads_the_published_qkv_layout():
    torch.manual_seed(1)
    block, posenc = SelfBlock(256, 4), FourierPositionEncoding(64)
    x, positions = torch.randn(1, 7, 256), torch.rand(1, 7, 2) * 2 - 1
    weight, bias = block.Wqkv.weight, block.Wqkv.bias
    # Rows of Wqkv run (head, channel, q/k/v) with q/k/v fastest.
    q, k, v = ((x @ weight[t::3].T + bias[t::3]).view(7, 4, 64).transpose(0, 1) for t in range(3))
    phase = (positions @ posenc.Wr.weight.T)[0]
    context = _attend(_rotary(q, phase), _rotary(k, phase), v, dim=-1)
    message = block.out_proj(context.transpose(0, 1).reshape(1, 7, 256))
    expected = x + block.ffn(torch.cat([x, message], dim=-1))
    with torch.no_grad():
        torch.testing.assert_close(block(x, posenc(positions)), expected, atol=1e-5, rtol=1e-4)


def test_cross_block_attends_each_way_with_shared_logits():
    torch.manual_seed(2)
    block = CrossBlock(256, 4)
    x0, x1 = torch.randn(1, 5, 256), torch.randn(1, 8, 256)

    def heads(x: torch.Tensor, layer: torch.nn.Linear) -> torch.Tensor:
        return layer(x)[0].view(len(x[0]), 4, 64).transpose(0, 1)

    qk0, qk1, v0, v1 = heads(x0, block.to_qk), heads(x1, block.to_qk), heads(x0, block.to_v), heads(x1, block.to_v)
    m0 = block.to_out(_attend(qk0, qk1, v1, dim=-1).transpose(0, 1).reshape(1, 5, 256))
    m1 = block.to_out(_attend(qk1, qk0, v0, dim=-1).transpose(0, 1).reshape(1, 8, 256))
    with torch.no_grad():
        out0, out1 = block(x0, x1)
        torch.testing.assert_close(out0, x0 + block.ffn(torch.cat([x0, m0], -1)), atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(out1, x1 + block.ffn(torch.cat([x1, m1], -1)), atol=1e-5, rtol=1e-4)


def test_newer_lightglue_key_layout_loads_the_same_model(weights, matcher, tmp_path):
    state = torch.load(weights[1], weights_only=True)
    nested = {}
    for key, value in state.items():
        block, _, rest = key.partition(".")
        if block in ("self_attn", "cross_attn"):
            layer, _, rest = rest.partition(".")
            key = f"transformers.{layer}.{block}.{rest}"
        nested[key] = value
    nested["confidence_thresholds"] = torch.rand(9)
    torch.save(nested, tmp_path / "nested.pth")

    first, second, _ = synthetic_pair(5, shared=40, extra=10)
    published = _assignment(matcher, first, second)
    newer = _assignment(SuperPointLightGlue(weights[0], tmp_path / "nested.pth"), first, second)
    assert torch.equal(newer, published)


def test_missing_weight_file_names_path_and_source(weights, tmp_path):
    absent = tmp_path / "nowhere" / "superpoint_v1.pth"
    with pytest.raises(ConfigError, match="magicleap/SuperPointPretrainedNetwork") as error:
        SuperPointLightGlue(absent, weights[1])
    assert str(absent) in str(error.value)
    with pytest.raises(ConfigError, match="cvg/LightGlue") as error:
        SuperPointLightGlue(weights[0], tmp_path / "superpoint_lightglue.pth")
    assert str(tmp_path / "superpoint_lightglue.pth") in str(error.value)


def _rewrite(source: Path, target: Path, edit) -> Path:
    state = torch.load(source, weights_only=True)
    edit(state)
    torch.save(state, target)
    return target


def test_truncated_weights_name_the_missing_keys(weights, tmp_path):
    def drop_last_layers(state: dict) -> None:
        for key in [k for k in state if k.startswith(("self_attn.8.", "cross_attn.8."))]:
            del state[key]

    bad = _rewrite(weights[1], tmp_path / "lightglue.pth", drop_last_layers)
    with pytest.raises(ConfigError, match=r"missing keys: self_attn\.8\.Wqkv\.weight") as error:
        SuperPointLightGlue(weights[0], bad)
    assert str(bad) in str(error.value) and "cvg/LightGlue" in str(error.value)


def test_foreign_weights_name_unexpected_keys_and_shapes(weights, tmp_path):
    def mismatch(state: dict) -> None:
        state["conv1a.weight"] = torch.zeros(64, 3, 3, 3)  # an RGB network
        state["extra.weight"] = torch.zeros(1)

    bad = _rewrite(weights[0], tmp_path / "superpoint.pth", mismatch)
    with pytest.raises(ConfigError) as error:
        SuperPointLightGlue(bad, weights[1])
    message = str(error.value)
    assert "unexpected keys: extra.weight" in message
    assert "conv1a.weight (64, 3, 3, 3) (expected (64, 1, 3, 3))" in message


def test_unreadable_weight_file_is_a_config_error(weights, tmp_path):
    cut = tmp_path / "superpoint_v1.pth"
    cut.write_bytes(weights[0].read_bytes()[:1000])
    with pytest.raises(ConfigError, match="cannot read weight file"):
        SuperPointLightGlue(cut, weights[1])


def test_slam_runs_hybrid_tracking_with_the_learned_front_end(weights, tmp_path):
    """The configured weight files flow from the YAML keys through make_front_end into Slam;
    with random weights the matches do not verify, so the field's rendering losses carry the
    frames (hybrid) and the verification reports zero inliers rather than failing."""
    from hero_slam_core.config import config_path, load_config
    from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
    from hero_slam_core.slam import Slam

    superpoint, lightglue = weights
    cfg = load_config([config_path("synthetic"), config_path("cpu")], {
        "features": {"front_end": "superpoint_lightglue", "superpoint_weights": str(superpoint),
                     "lightglue_weights": str(lightglue), "max_keypoints": 128},
        "mapping": {"first_frame_iterations": 5},
    })
    room = SyntheticSequence(generate_sequence(tmp_path / "room", n_frames=3, width=160, height=120, seed=1))
    slam = Slam(cfg, room.camera, bounds=room.scene_bounds)
    assert isinstance(slam.association.front_end, SuperPointLightGlue)
    results = [slam.process(room[i], initial_pose=room[i].gt_pose if i == 0 else None) for i in range(3)]
    assert [r.state for r in results][0] == "init"
    assert all(isinstance(r.inliers, int) for r in results[1:])
    assert all(r.state in ("ok", "weak") for r in results[1:])


def test_missing_weight_file_is_reported_when_slam_is_built(tmp_path):
    from hero_slam_core.config import config_path, load_config
    from hero_slam_core.geometry import PinholeCamera
    from hero_slam_core.slam import Slam

    cfg = load_config([config_path("synthetic")], {"device": "cpu", "features": {
        "front_end": "superpoint_lightglue", "superpoint_weights": str(tmp_path / "nope.pth"),
        "lightglue_weights": str(tmp_path / "nope2.pth")}})
    with pytest.raises(ConfigError, match="nope.pth"):
        Slam(cfg, PinholeCamera(100, 100, 50, 40, 100, 80))
