"""Keypoint front-end and match verification: dense descriptor sampling, ORB matching, RANSAC PnP.

Exact hand-built cases pin the conventions (cell centres, mutual + ratio logic, the
current-from-reference direction of ``relative``); real TUM / 3DMatch pairs and a known-pose
warp of a real photo check the accuracy the front-end actually delivers.
"""

import cv2
import numpy as np
import pytest
import torch
from realdata import real_data
from realpairs import PAIR_IDS, load_pair
from scipy.spatial.transform import Rotation

from hero_slam_core.config import FeatureConfig
from hero_slam_core.datasets.base import Frame, read_color
from hero_slam_core.errors import ConfigError
from hero_slam_core.features import make_front_end, verification
from hero_slam_core.features.base import (
    DenseDescriptors,
    FrameFeatures,
    luminance,
    to_gray_uint8,
)
from hero_slam_core.features.orb import (
    OrbFrontEnd,
    mutual_ratio_matches,
    normalised_patch_descriptors,
)
from hero_slam_core.features.verification import (
    Correspondences,
    keypoint_depths,
    reprojection_errors,
    verify_matches,
)
from hero_slam_core.frames import DeviceFrame
from hero_slam_core.geometry import PinholeCamera

FR3 = PinholeCamera(535.4, 539.2, 320.1, 247.6, 640, 480)  # tum_fr3_photos intrinsics (undistorted)


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation degrees) of truth^-1 @ estimate."""
    delta = np.linalg.inv(truth) @ estimate
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude()))


def rigid(rotvec_deg, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    out[:3, 3] = translation
    return out


def features(keypoints: np.ndarray, size=(640, 480)) -> FrameFeatures:
    n = len(keypoints)
    return FrameFeatures(np.asarray(keypoints, np.float32).reshape(-1, 2), np.zeros((n, 32), np.uint8),
                         np.ones(n, np.float32), size)


# ------------------------------------------------------------------------ DenseDescriptors


def test_dense_sample_stride_1_is_exact_at_pixels_and_bilinear_between():
    values = torch.arange(2 * 3 * 4, dtype=torch.float64).reshape(2, 3, 4)  # C=2, Hd=3, Wd=4
    dense = DenseDescriptors(values, stride=1)
    xy = torch.tensor([[0.0, 0.0], [3.0, 2.0], [2.0, 1.0], [1.5, 0.0], [0.0, 0.5], [2.25, 1.75]], dtype=torch.float64)
    out = dense.sample(xy)
    assert out.shape == (6, 2)
    expected = [values[:, 0, 0], values[:, 2, 3], values[:, 1, 2],
                (values[:, 0, 1] + values[:, 0, 2]) / 2, (values[:, 0, 0] + values[:, 1, 0]) / 2,
                # bilinear: 0.25 of (x=2 -> 3) and 0.75 of (y=1 -> 2)
                0.75 * 0.25 * values[:, 1, 2] + 0.25 * 0.25 * values[:, 1, 3]
                + 0.75 * 0.75 * values[:, 2, 2] + 0.25 * 0.75 * values[:, 2, 3]]
    assert torch.allclose(out, torch.stack(expected), atol=1e-12)


def test_dense_sample_stride_8_holds_values_at_cell_centres():
    rng = np.random.default_rng(0)
    values = torch.from_numpy(rng.normal(size=(3, 5, 7)))  # non-square: an x/y swap shows
    dense = DenseDescriptors(values, stride=8)
    ky, kx = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
    centres = torch.from_numpy(np.stack([8 * kx.ravel() + 3.5, 8 * ky.ravel() + 3.5], axis=1))
    assert torch.allclose(dense.sample(centres), values.reshape(3, -1).T, atol=1e-12)
    # Halfway between the centres of cells (2, 1) and (3, 1) (x = 19.5 and 27.5): the mean.
    mid = dense.sample(torch.tensor([[23.5, 11.5]], dtype=torch.float64))[0]
    assert torch.allclose(mid, (values[:, 1, 2] + values[:, 1, 3]) / 2, atol=1e-12)
    # A quarter of the way from cell (0, 0) to (0, 1) in y.
    quarter = dense.sample(torch.tensor([[3.5, 5.5]], dtype=torch.float64))[0]
    assert torch.allclose(quarter, 0.75 * values[:, 0, 0] + 0.25 * values[:, 1, 0], atol=1e-12)
    # The pixel (0, 0) lies before the first centre: border padding holds the first cell's value.
    assert torch.allclose(dense.sample(torch.zeros(1, 2, dtype=torch.float64))[0], values[:, 0, 0], atol=1e-12)


def test_dense_sample_gradient_matches_finite_difference():
    rng = np.random.default_rng(1)
    dense = DenseDescriptors(torch.from_numpy(rng.normal(size=(4, 6, 9))), stride=4)
    # Points strictly inside cells' interpolation patches (away from the kinks at centres).
    xy = torch.tensor([[9.3, 6.2], [20.8, 13.1], [27.0, 17.7]], dtype=torch.float64, requires_grad=True)
    weights = torch.from_numpy(rng.normal(size=(3, 4)))
    (dense.sample(xy) * weights).sum().backward()
    h = 1e-6
    numeric = torch.zeros_like(xy)
    with torch.no_grad():
        for i in range(3):
            for j in range(2):
                plus, minus = xy.detach().clone(), xy.detach().clone()
                plus[i, j] += h
                minus[i, j] -= h
                numeric[i, j] = ((dense.sample(plus) - dense.sample(minus)) * weights).sum() / (2 * h)
    assert torch.allclose(xy.grad, numeric, atol=1e-6)
    assert xy.grad.abs().min() > 1e-3  # the gradient is really there


def test_to_gray_uint8_uses_itu601_weights_and_clips():
    color = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5], [2.0, 2.0, 2.0],
                       [0.2, 0.4, 0.6]]], dtype=np.float32)
    gray = to_gray_uint8(color)
    assert gray.dtype == np.uint8 and gray.shape == (1, 6)
    # 0.299*255=76.2, 0.587*255=149.7, 0.114*255=29.1, (0.0598+0.2348+0.0684)*255=92.6
    assert gray.tolist() == [[76, 150, 29, 128, 255, 93]]


def test_a_luminance_worked_out_once_serves_the_detector_and_the_grey_planes():
    """Slam.prepare converts a frame's colour to grey once: ORB's input rounded from it and the
    photometric residuals' planes built from it (with and without the blur) equal what each
    gives converting the colour itself."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3)).astype(np.uint8), (0, 0), 2.0)
    color = (texture.astype(np.float32) * 4 % 256 / 255).astype(np.float32)  # 8-bit levels, as a camera's
    frame = Frame(0, 0.0, color, np.ones((120, 160), np.float32), PinholeCamera(100.0, 100.0, 80.0, 60.0, 160, 120))
    grey = luminance(frame.color)
    assert np.array_equal(to_gray_uint8(frame.color, grey), to_gray_uint8(frame.color))
    orb = OrbFrontEnd(max_keypoints=300)
    shared, own = orb.detect(frame.color, grey), orb.detect(frame.color)
    assert np.array_equal(shared.keypoints, own.keypoints) and np.array_equal(shared.descriptors, own.descriptors)
    for blur in (0.0, 0.7):
        given = DeviceFrame.from_frame(frame, torch.device("cpu"), grey_blur_px=blur, grey=grey)
        converted = DeviceFrame.from_frame(frame, torch.device("cpu"), grey_blur_px=blur)
        assert torch.equal(given.intensity_with_gradients, converted.intensity_with_gradients), blur
        assert given.host_grey is None  # used once; recomputed planes convert the colour again
        given.release_lookups()
        assert torch.equal(given.intensity_with_gradients, converted.intensity_with_gradients), blur
    assert float(grey.std()) > 0.05  # a real image, not a flat one


# ------------------------------------------------------------------------ mutual + ratio


def test_mutual_ratio_keeps_clear_mutual_matches_only():
    # Each a's two nearest b's (best first) and their distances; each b's nearest a.
    nearest = np.array([[0, 1], [1, 2], [0, 2], [3, 0], [2, 3]])
    distances = np.array([
        [10, 40],  # a0 -> b0: clear and mutual: kept
        [20, 22],  # a1 -> b1: ambiguous, 20 > 0.8 * 22: dropped by the ratio test
        [12, 50],  # a2 -> b0: clear, but b0's nearest is a0: not mutual, dropped
        [5, 60],  # a3 -> b3: kept
        [8, 10],  # a4 -> b2: 8 == 0.8 * 10, at the threshold: kept
    ])
    backward = np.array([0, 1, 4, 3])
    pairs = mutual_ratio_matches(distances, nearest, backward, ratio=0.8)
    assert pairs.dtype == np.int64
    assert pairs.tolist() == [[0, 0], [3, 3], [4, 2]]
    # A looser ratio lets the ambiguous a1 -> b1 through.
    assert mutual_ratio_matches(distances, nearest, backward, ratio=0.95).tolist() == [[0, 0], [1, 1], [3, 3], [4, 2]]


def test_mutual_ratio_without_matches_is_an_empty_pair_array():
    out = mutual_ratio_matches(np.array([[10, 11]]), np.array([[0, 1]]), np.array([0, 0]), ratio=0.8)
    assert out.shape == (0, 2) and out.dtype == np.int64
    empty = np.zeros((0, 2), np.int32)
    assert mutual_ratio_matches(empty, empty, np.zeros(0, np.int32), 0.8).shape == (0, 2)


def test_orb_matching_agrees_with_opencv_brute_force_knn():
    """The array matcher keeps exactly the mutual ratio-test pairs OpenCV's BFMatcher finds
    (its backward search runs only from the candidates the forward ratio test passed)."""
    rng = np.random.default_rng(3)
    first = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    second = first[rng.permutation(300)[:250]].copy()
    flips = rng.integers(0, 32, (250, 3))
    for row, cols in enumerate(flips):  # a few bits of noise on each copied descriptor
        second[row, cols] ^= np.uint8(1 << int(row % 8))
    # Unrelated descriptors too: b's that no a picks are left out of the backward search.
    second = np.concatenate([rng.integers(0, 256, (150, 32), dtype=np.uint8), second])
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    forward = matcher.knnMatch(first, second, k=2)
    best_back = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(second, first, k=1)}
    expected = sorted(
        (f[0].queryIdx, f[0].trainIdx) for f in forward
        if f[0].distance <= 0.8 * f[1].distance and best_back[f[0].trainIdx] == f[0].queryIdx
    )
    front = OrbFrontEnd()
    feats = [FrameFeatures(np.zeros((len(d), 2), np.float32), d, np.zeros(len(d), np.float32), (640, 480))
             for d in (first, second)]
    got = front.match(*feats)
    assert len(expected) > 200 and sorted(map(tuple, got.tolist())) == expected


# ------------------------------------------------------------------------ patch descriptors


@pytest.fixture(scope="module")
def photo_gray():
    path = sorted(real_data("tum_fr3_photos").glob("*.png"))[0]
    return to_gray_uint8(read_color(path))


def test_patch_descriptors_shape_zero_mean_and_near_unit_norm(photo_gray):
    dense = normalised_patch_descriptors(photo_gray, 2, torch.device("cpu"))
    assert dense.stride == 2 and dense.values.shape == (9, 240, 320) and dense.values.dtype == torch.float32
    values = dense.values.numpy()
    assert np.abs(values.mean(axis=0)).max() < 1e-3  # float32 rounding of the 9-channel mean
    norm = np.linalg.norm(values, axis=0)
    assert norm.max() <= 1.0 + 1e-5
    assert np.median(norm) > 0.85  # the 1e-3 regulariser only damps flat regions (measured median 0.95)


def brightness_change(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell mean |descriptor change| under gray * 0.5 + 40, and under a one-cell (2 px) shift."""
    darker = np.clip(gray.astype(np.float32) * 0.5 + 40 + 0.5, 0, 255).astype(np.uint8)
    first = normalised_patch_descriptors(gray, 2, torch.device("cpu")).values.numpy()
    second = normalised_patch_descriptors(darker, 2, torch.device("cpu")).values.numpy()
    return np.abs(first - second).mean(axis=0)[:, 1:], np.abs(first[:, :, 1:] - first[:, :, :-1]).mean(axis=0)


def test_patch_descriptors_change_less_with_brightness_than_with_position(photo_gray):
    changed, shifted = brightness_change(photo_gray)
    # Without the normalisation a +40 offset would move every descriptor; measured ratio 0.14
    # (float blur) to 0.41 (uint8 blur).
    assert np.median(changed) < 0.5 * np.median(shifted)


def test_patch_descriptors_are_invariant_to_affine_brightness(photo_gray):
    changed, shifted = brightness_change(photo_gray)
    # Float-blur measurements: median 0.021, 90th percentile 0.061 (uint8 rounding of the
    # halved input only), 99.6 % of cells closer to themselves than to their neighbour.
    assert np.median(changed) < 0.04 and np.percentile(changed, 90) < 0.1
    assert np.mean(changed < shifted) > 0.97


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_patch_descriptors_sampled_where_needed_equal_the_whole_map_sampled(photo_gray, stride):
    """The descriptors are computed at the cells a sample touches; interpolating the whole map
    (the grid_sample of DenseDescriptors) must give the same values and position gradients,
    inside the image, at its corners and outside it (border clamping)."""
    rng = np.random.default_rng(stride)
    lazy = normalised_patch_descriptors(photo_gray, stride, torch.device("cpu"))
    whole = DenseDescriptors(lazy.values, stride=stride)
    xy = np.concatenate([rng.uniform(-8, 648, (400, 1)), rng.uniform(-8, 488, (400, 1))], axis=1)
    xy = np.concatenate([xy, [[0, 0], [639, 479], [(stride - 1) / 2, (stride - 1) / 2]]])
    weights = torch.from_numpy(rng.normal(size=9).astype(np.float32))
    results = []
    for dense in (lazy, whole):
        at = torch.tensor(xy, dtype=torch.float32, requires_grad=True)
        sampled = dense.sample(at)
        (gradient,) = torch.autograd.grad((sampled * weights).sum(), at)
        results.append((sampled.detach(), gradient))
    (lazy_values, lazy_gradient), (whole_values, whole_gradient) = results
    assert lazy_values.shape == (len(xy), 9)
    # grid_sample's round trip through normalised coordinates moves a position by ~1e-5 px.
    assert torch.allclose(lazy_values, whole_values, atol=5e-5)
    # Exactly on the border (the last three) either one-sided slope is right; elsewhere they agree.
    assert torch.allclose(lazy_gradient[:-3], whole_gradient[:-3], atol=1e-4 * float(whole_gradient.abs().max()))
    assert float(whole_gradient.abs().max()) > 0.1  # the positions do move the descriptors


MIRROR_CHANNELS = [2, 1, 0, 5, 4, 3, 8, 7, 6]  # (dy, dx) -> (dy, 2 - dx)


def mirror_mismatch(gray: np.ndarray, stride: int) -> float:
    """Mean |descriptors(fliplr(image)) - fliplr(descriptors(image))| (channels mirrored too)."""
    plain = normalised_patch_descriptors(gray, stride, torch.device("cpu")).values.numpy()
    flipped = normalised_patch_descriptors(np.ascontiguousarray(gray[:, ::-1]), stride, torch.device("cpu")).values.numpy()
    return float(np.abs(flipped - plain[MIRROR_CHANNELS][:, :, ::-1]).mean())


def test_patch_descriptors_of_a_mirrored_image_are_mirrored_at_stride_1(photo_gray):
    assert mirror_mismatch(photo_gray, 1) < 1e-4  # measured 3e-6


@pytest.mark.parametrize("stride", [2, 4])
def test_patch_descriptors_follow_the_cell_centre_convention(photo_gray, stride):
    # Cell centres of a width divisible by the stride are symmetric about (W-1)/2, so under the
    # cell-centre convention the mirrored image's map is the mirrored map (as at stride 1).
    # Measured now: 0.091 (stride 2), 0.116 (stride 4), against 3e-6 at stride 1.
    assert mirror_mismatch(photo_gray, stride) < 0.01


# ------------------------------------------------------------------------ ORB front-end


@pytest.fixture(scope="module")
def orb():
    return OrbFrontEnd()


def test_orb_detect_outputs(photo_gray):
    color = np.repeat(photo_gray[..., None].astype(np.float32) / 255.0, 3, axis=2)
    feats = OrbFrontEnd(max_keypoints=300, dense_stride=4).detect(color)
    n = len(feats)
    assert 200 <= n <= 300
    assert feats.keypoints.shape == (n, 2) and feats.keypoints.dtype == np.float32
    assert feats.descriptors.shape == (n, 32) and feats.descriptors.dtype == np.uint8
    assert feats.scores.shape == (n,) and np.all(feats.scores > 0)
    assert feats.image_size == (640, 480)
    assert np.all((feats.keypoints >= 0) & (feats.keypoints <= [639, 479]))
    assert feats.dense.stride == 4 and feats.dense.values.shape == (9, 120, 160)


def test_orb_blank_image_has_no_keypoints_and_no_matches(orb):
    blank = orb.detect(np.full((120, 160, 3), 0.5, np.float32))
    assert len(blank) == 0 and blank.descriptors.shape == (0, 32) and blank.keypoints.shape == (0, 2)
    matches = orb.match(blank, blank)
    assert matches.shape == (0, 2) and matches.dtype == np.int64


def test_orb_matches_an_image_to_itself_one_to_one(orb, photo_gray):
    color = np.repeat(photo_gray[..., None].astype(np.float32) / 255.0, 3, axis=2)
    feats = orb.detect(color)
    matches = orb.match(feats, feats)
    assert len(matches) > 0.9 * len(feats)
    assert np.mean(matches[:, 0] == matches[:, 1]) > 0.98


@pytest.fixture(scope="module")
def pair_results(orb):
    """pair id -> (reference, current, features a, features b, matches, correspondences)."""
    out = {}

    def get(pair_id):
        if pair_id not in out:
            ref, cur = load_pair(pair_id)
            a, b = orb.detect(ref.color), orb.detect(cur.color)
            matches = orb.match(a, b)
            out[pair_id] = (ref, cur, a, b, matches, verify_matches(a, b, matches, keypoint_depths(a.keypoints, ref.depth), ref.camera))
        return out[pair_id]

    return get


@pytest.mark.parametrize("pair_id", PAIR_IDS)
def test_matches_from_some_keypoints_are_the_full_matching_s_from_them(orb, pair_results, pair_id):
    """Matching from a subset of the reference's keypoints (tracking: those with depth) gives
    exactly the full matching's pairs that start there: the mutual check still searches back
    over all of them, so a left-out keypoint still takes its nearest current keypoint away."""
    ref, _, a, b, matches, _ = pair_results(pair_id)
    rows = np.flatnonzero(keypoint_depths(a.keypoints, ref.depth) > 0)
    assert 0.3 * len(a) < len(rows) < len(a)  # real depth leaves some keypoints out
    subset = orb.match(a, b, rows)
    assert len(subset) > 20 and np.array_equal(subset, matches[np.isin(matches[:, 0], rows)])
    assert orb.match(a, b, rows[:0]).shape == (0, 2)


@pytest.mark.parametrize("pair_id", PAIR_IDS)
def test_orb_matches_real_pairs_one_to_one(pair_results, pair_id):
    _, _, a, b, matches, corr = pair_results(pair_id)
    assert len(matches) > 400  # measured 641-689 of 1000 keypoints
    assert len(np.unique(matches[:, 0])) == len(matches) and len(np.unique(matches[:, 1])) == len(matches)
    assert matches[:, 0].max() < len(a) and matches[:, 1].max() < len(b)
    assert corr.verified and corr.n_inliers > 300  # measured 427-490
    assert corr.n_inliers > 0.6 * len(corr.inliers)


@pytest.mark.parametrize("pair_id, max_m, max_deg", [
    # TUM fr1 (undistorted, registered): measured 7.0 mm / 0.27 deg and 1.7 mm / 0.33 deg against
    # true motions of 21.6 mm / 1.38 deg and 52.1 mm / 2.66 deg (so standing still fails).
    ("tum_case_1", 0.012, 0.5),
    ("tum_case_2", 0.012, 0.5),
    # 3DMatch / 7-Scenes raw: colour and depth are not registered, so lifting colour keypoints
    # with the depth is centimetres off (measured 9.2 mm / 0.39 deg, 22.2 mm / 0.63 deg); the
    # bound only catches gross failures (a wrong direction or a wrong-basin pose).
    ("3dmatch_0_1", 0.03, 1.0),
    ("3dmatch_0_2", 0.03, 1.0),
])
def test_verified_pose_of_real_pairs_matches_ground_truth(pair_results, pair_id, max_m, max_deg):
    ref, cur, _, _, _, corr = pair_results(pair_id)
    truth = np.linalg.inv(cur.gt_pose) @ ref.gt_pose  # current-from-reference
    metres, degrees = pose_error(corr.relative, truth)
    assert metres < max_m and degrees < max_deg
    # Its inliers reproject within the threshold (3 px times the keypoint's pyramid-level sigma),
    # and on the reference keypoints' own pixels.
    errors = reprojection_errors(corr.relative, corr.ref_points, corr.cur_pixels, ref.camera)
    tolerance = 3.0 * np.maximum(corr.cur_sigmas, 1.0)
    assert np.all(errors[corr.inliers] < tolerance[corr.inliers]) and np.all(errors[~corr.inliers] >= tolerance[~corr.inliers])
    _, _, a, b, _, _ = pair_results(pair_id)
    assert np.array_equal(corr.ref_pixels, a.keypoints[corr.ref_indices])
    assert np.array_equal(corr.cur_pixels, b.keypoints[corr.cur_indices])


def test_shuffled_matches_are_not_verified(pair_results):
    ref, _, a, b, matches, _ = pair_results("tum_case_1")
    rng = np.random.default_rng(0)
    shuffled = np.stack([matches[:, 0], rng.permutation(matches[:, 1])], axis=1)
    corr = verify_matches(a, b, shuffled, keypoint_depths(a.keypoints, ref.depth), ref.camera)
    assert not corr.verified and corr.relative is None and corr.n_inliers == 0
    assert len(corr.ref_points) > 400  # the matches were there, just inconsistent


def test_too_few_matches_are_not_verified(pair_results):
    ref, _, a, b, _, corr = pair_results("tum_case_1")
    good = np.stack([corr.ref_indices[corr.inliers], corr.cur_indices[corr.inliers]], axis=1)[:10]
    few = verify_matches(a, b, good, keypoint_depths(a.keypoints, ref.depth), ref.camera, min_inliers=15)
    assert not few.verified and few.n_inliers == 0 and len(few.inliers) == 10 and not few.inliers.any()
    assert verify_matches(a, b, good, keypoint_depths(a.keypoints, ref.depth), ref.camera, min_inliers=8).verified


@pytest.fixture(scope="module")
def exact_scene():
    """Reference keypoints on integer pixels of a smooth depth surface, their exact projections
    into a current camera 5-9 cm and 2-3 degrees away, and which of them were corrupted."""
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    depth = (2.0 + 0.3 * np.sin(u / 90.0) + 0.2 * np.cos(v / 70.0)).astype(np.float32)
    lattice = np.stack(np.meshgrid(np.arange(40, 600, 8), np.arange(40, 440, 8)), axis=-1).reshape(-1, 2)
    px = lattice[rng.choice(len(lattice), 120, replace=False)].astype(np.float64)  # >= 8 px apart
    z = depth[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64)
    points = np.stack([(px[:, 0] - FR3.cx) / FR3.fx * z, (px[:, 1] - FR3.cy) / FR3.fy * z, z], axis=1)
    truth = rigid([2.0, -3.0, 1.0], [0.05, -0.03, 0.08])
    moved = points @ truth[:3, :3].T + truth[:3, 3]
    cur = np.stack([FR3.fx * moved[:, 0] / moved[:, 2] + FR3.cx, FR3.fy * moved[:, 1] / moved[:, 2] + FR3.cy], 1)
    corrupt = np.zeros(len(px), bool)
    corrupt[rng.choice(len(px), 36, replace=False)] = True  # 30 % outliers, 20-60 px off
    angle = rng.uniform(0, 2 * np.pi, corrupt.sum())
    cur[corrupt] += rng.uniform(20, 60, corrupt.sum())[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    return features(px), features(cur), depth, truth, corrupt, points


def test_verify_recovers_exact_pose_and_outliers(exact_scene):
    ref, cur, depth, truth, corrupt, points = exact_scene
    matches = np.stack([np.arange(len(ref)), np.arange(len(cur))], axis=1)
    corr = verify_matches(ref, cur, matches, keypoint_depths(ref.keypoints, depth), FR3)
    assert corr.verified
    metres, degrees = pose_error(corr.relative, truth)
    assert metres < 1e-4 and degrees < 1e-3  # exact data: float32 rounding only
    assert np.array_equal(corr.inliers, ~corrupt) and corr.n_inliers == 84
    assert np.allclose(corr.ref_points, points, atol=1e-5)
    # The inverse transform (reference-from-current) would be far off: the direction is pinned.
    assert pose_error(np.linalg.inv(corr.relative), truth)[0] > 0.05


def test_verify_refines_to_the_least_squares_pose_under_pixel_noise(exact_scene):
    ref, cur, depth, truth, corrupt, _ = exact_scene
    noisy = features(cur.keypoints + np.random.default_rng(3).normal(0, 0.5, cur.keypoints.shape))
    matches = np.stack([np.arange(len(ref)), np.arange(len(cur))], axis=1)
    corr = verify_matches(ref, noisy, matches, keypoint_depths(ref.keypoints, depth), FR3)
    assert corr.verified and np.array_equal(corr.inliers, ~corrupt)
    inl = corr.inliers

    def sse(relative):
        return float((reprojection_errors(relative, corr.ref_points[inl], corr.cur_pixels[inl], FR3) ** 2).sum())

    # Levenberg-Marquardt on the inliers: no pose fits them better, not even the true one, and
    # the pose is a minimum: 0.1 mm or 0.006 degree steps along any axis all fit worse.
    best = sse(corr.relative)
    assert best <= sse(truth)
    for axis in range(6):
        for step in (-1e-4, 1e-4):
            delta = np.zeros(6)
            delta[axis] = step
            moved = rigid(np.degrees(delta[:3]), delta[3:]) @ corr.relative
            assert sse(moved) > best, (axis, step)
    metres, degrees = pose_error(corr.relative, truth)
    assert metres < 0.003 and degrees < 0.1


def test_verify_drops_matches_without_reference_depth(exact_scene):
    ref, cur, depth, truth, corrupt, _ = exact_scene
    holed = depth.copy()
    lost = np.arange(0, 120, 4)  # every fourth keypoint: a hole at its pixel's neighbour
    for i in lost:
        u, v = ref.keypoints[i].astype(int)
        holed[v + 1, u] = 0.0
    matches = np.stack([np.arange(120), np.arange(120)], axis=1)
    corr = verify_matches(ref, cur, matches, keypoint_depths(ref.keypoints, holed), FR3)
    kept = np.setdiff1d(np.arange(120), lost)
    assert np.array_equal(corr.ref_indices, kept) and np.array_equal(corr.cur_indices, kept)
    assert corr.verified and pose_error(corr.relative, truth)[0] < 1e-4
    assert corr.n_inliers == int((~corrupt[kept]).sum())


@pytest.mark.parametrize("count, min_inliers, verified", [
    (15, 15, True),  # exactly min_inliers consistent matches suffice
    (14, 15, False),
    (6, 1, True),  # six points are the least RANSAC PnP is given
    (5, 1, False),
])
def test_verify_needs_min_inliers_and_six_points(exact_scene, count, min_inliers, verified):
    ref, cur, depth, truth, corrupt, _ = exact_scene
    clean = np.flatnonzero(~corrupt)[:count]
    corr = verify_matches(ref, cur, np.stack([clean, clean], axis=1), keypoint_depths(ref.keypoints, depth), FR3,
                          min_inliers=min_inliers)
    assert corr.verified is verified
    assert corr.n_inliers == (count if verified else 0)
    if verified:
        assert pose_error(corr.relative, truth)[0] < 1e-3
    else:
        assert corr.relative is None and not corr.inliers.any()


def test_verify_counts_the_inliers_of_the_refined_pose_not_of_the_ransac_consensus(exact_scene):
    """20 exact matches and 30 from a coarse pyramid level (sigma 2) that sit 4 px off: RANSAC's
    3 px consensus holds only the exact ones, the refined pose tolerates the coarse ones (6 px)."""
    ref, cur, depth, truth, corrupt, _ = exact_scene
    clean = np.flatnonzero(~corrupt)[:50]
    rng = np.random.default_rng(5)
    angle = rng.uniform(0, 2 * np.pi, 30)
    shifted = cur.keypoints.copy()
    shifted[clean[20:]] += 4.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    sigmas = np.ones(len(shifted), np.float32)
    sigmas[clean[20:]] = 2.0
    coarse = FrameFeatures(shifted, cur.descriptors, cur.scores, cur.image_size, sigmas=sigmas)
    matches = np.stack([clean, clean], axis=1)
    corr = verify_matches(ref, coarse, matches, keypoint_depths(ref.keypoints, depth), FR3, min_inliers=30)
    assert corr.verified and corr.n_inliers == 50
    metres, degrees = pose_error(corr.relative, truth)
    assert metres < 0.04 and degrees < 1.0  # biased by the 4 px offsets (the motion: 10 cm)
    # The refined count is what min_inliers tests: 50 consistent matches do not pass 51.
    assert not verify_matches(ref, coarse, matches, keypoint_depths(ref.keypoints, depth), FR3, min_inliers=51).verified


def _correspondences_at(pixels: np.ndarray) -> Correspondences:
    n = len(pixels)
    return Correspondences(
        ref_pixels=pixels.astype(np.float32), cur_pixels=pixels.astype(np.float32),
        ref_points=np.ones((n, 3), np.float32), inliers=np.ones(n, bool), relative=np.eye(4),
        ref_indices=np.arange(n), cur_indices=np.arange(n), cur_sigmas=np.ones(n, np.float32),
        ref_keypoints=pixels.astype(np.float32),
    )


def test_inlier_spread_tells_a_crowded_cluster_from_a_covered_image():
    """sqrt(det) of the inliers' pixel covariance: an even 640x480 grid gives about
    640 * 480 / 12 = 25 600 px^2, a 20x20 px cluster about 400 / 12 = 33; outliers do not count."""
    grid = np.stack(np.meshgrid(np.arange(0.0, 640, 10), np.arange(0.0, 480, 10)), -1).reshape(-1, 2)
    assert _correspondences_at(grid).inlier_spread == pytest.approx(640 * 480 / 12, rel=0.01)
    cluster = np.stack(np.meshgrid(np.arange(300.0, 320), np.arange(200.0, 220)), -1).reshape(-1, 2)
    assert _correspondences_at(cluster).inlier_spread == pytest.approx(400 / 12, rel=0.02)
    mixed = _correspondences_at(np.concatenate([cluster, grid]))
    mixed.inliers[len(cluster):] = False  # the grid points are outliers
    assert mixed.inlier_spread == pytest.approx(400 / 12, rel=0.02)
    assert _correspondences_at(cluster[:2]).inlier_spread == 0.0


@pytest.mark.parametrize("pair_id", PAIR_IDS)
def test_verification_s_few_refinement_steps_give_opencv_s_default_pose(monkeypatch, pair_results, pair_id):
    """The refinement rounds stop after a few Levenberg-Marquardt steps: on the real pairs the
    pose and inliers are bit for bit those of OpenCV's default (20 steps); one step is not enough."""
    ref, _, a, b, matches, corr = pair_results(pair_id)
    depths = keypoint_depths(a.keypoints, ref.depth)
    default = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, float(np.finfo(np.float32).eps))
    monkeypatch.setattr(verification, "_REFINEMENT_CRITERIA", default)
    reference = verify_matches(a, b, matches, depths, ref.camera)
    assert corr.verified and np.array_equal(corr.relative, reference.relative)
    assert np.array_equal(corr.inliers, reference.inliers)
    monkeypatch.setattr(verification, "_REFINEMENT_CRITERIA", (default[0], 1, default[2]))
    assert not np.array_equal(verify_matches(a, b, matches, depths, ref.camera).relative, reference.relative)


def test_verify_with_no_matches():
    corr = verify_matches(features(np.zeros((0, 2))), features(np.zeros((0, 2))), np.zeros((0, 2), np.int64),
                          np.zeros(0, np.float32), FR3)
    assert not corr.verified and corr.n_inliers == 0 and corr.ref_points.shape == (0, 3)


def test_verify_recovers_known_pose_of_a_warped_real_photo():
    """A real photo as the texture of a fronto-parallel plane 2 m away, seen again after a known
    3-5 cm / 1.5 degree motion: the second view is the plane homography warp of the first."""
    photos = sorted(real_data("tum_fr3_photos").glob("*.png"))
    truth = rigid([0.8, -1.2, 0.5], [0.03, -0.02, 0.04])
    normal, distance = np.array([0.0, 0.0, 1.0]), 2.0
    homography = FR3.K @ (truth[:3, :3] + np.outer(truth[:3, 3], normal) / distance) @ np.linalg.inv(FR3.K)
    depth = np.full((480, 640), distance, np.float32)
    # One pyramid level: ORB's coarse levels localise keypoints to 0.6-1.8 px (measured), which on
    # a single plane (rotation and translation nearly interchangeable) costs 5-8 mm median and
    # up to 5 cm with the default 8 levels; level 0 alone is what the 2 mm figure is about.
    orb = OrbFrontEnd(levels=1)
    translations, rotations = [], []
    for path in photos:
        image = read_color(path)
        warped = cv2.warpPerspective(image, homography, (640, 480), flags=cv2.INTER_LINEAR)
        a, b = orb.detect(image), orb.detect(warped)
        matches = orb.match(a, b)
        corr = verify_matches(a, b, matches, keypoint_depths(a.keypoints, depth), FR3)
        assert corr.verified and corr.n_inliers > 0.9 * len(matches) > 400
        metres, degrees = pose_error(corr.relative, truth)
        translations.append(metres)
        rotations.append(degrees)
    # Measured over the 17 photos: 0.3-5.3 mm, 0.00-0.15 deg; median 1.7 mm, 0.05 deg (over four
    # motions of this size: at most 5.9 mm / 0.16 deg, medians 1.8-1.9 mm / 0.05 deg).
    assert max(translations) < 0.008 and max(rotations) < 0.25
    assert np.median(translations) < 0.0025 and np.median(rotations) < 0.08


# ------------------------------------------------------------------------ depth and reprojection


def test_keypoint_depths_nearest_pixel_holes_and_steps():
    depth = np.full((40, 60), 1.5, np.float32)
    depth[:, 30:] = 2.5  # a step between columns 29 and 30
    depth[10, 10] = 0.0  # a hole
    depth[20, 6] = 1.52  # small variation (1.3 % of the depth): kept
    pixels = np.array([
        [5.6, 19.6],  # nearest pixel (6, 20): 1.52
        [10.0, 10.0],  # on the hole
        [11.0, 11.0],  # next to the hole (its 3x3 window has a zero)
        [12.0, 12.0],  # clear of the hole
        [29.0, 5.0],  # next to the step
        [30.4, 5.0],  # next to the step, other side
        [32.0, 5.0],  # two pixels past the step
    ], np.float32)
    z = keypoint_depths(pixels, depth)
    assert z.dtype == np.float32
    assert np.allclose(z, [1.52, 0.0, 0.0, 1.5, 0.0, 0.0, 2.5])
    # max_jump is relative to the keypoint's depth: a 1 m step passes with max_jump 0.7.
    assert np.allclose(keypoint_depths(pixels[4:6], depth, max_jump=0.7), [1.5, 2.5])


def test_reprojection_errors_hand_made_and_behind_the_camera():
    camera = PinholeCamera(500.0, 400.0, 320.0, 240.0, 640, 480)
    relative = rigid([0, 0, 0], [0.1, -0.2, 0.0])
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0005]])
    # (0.1, -0.2, 2) projects to (500 * 0.05 + 320, 400 * -0.1 + 240) = (345, 200).
    pixels = np.array([[345.0, 200.0], [342.0, 204.0], [345.0, 200.0], [320.0, 240.0]])
    errors = reprojection_errors(relative, points, pixels, camera)
    assert np.allclose(errors[:2], [0.0, 5.0])
    assert np.isinf(errors[2]) and np.isinf(errors[3])  # behind / at the camera
    # A rotation is applied before the translation: 90 degrees about y takes (0, 0, 2) to (2, 0, 0),
    # then + (0, 0, 2) puts it at (2, 0, 2): u = 500 + 320.
    turned = rigid([0, 90, 0], [0.0, 0.0, 2.0])
    assert np.allclose(reprojection_errors(turned, points[:1], np.array([[820.0, 240.0]]), camera), [0.0], atol=1e-9)


# ------------------------------------------------------------------------ make_front_end


def test_make_front_end_orb_takes_the_configured_settings():
    cfg = FeatureConfig(max_keypoints=321, orb_levels=3, orb_scale_factor=1.5, orb_fast_threshold=9,
                        ratio_test=0.7, dense_stride=4)
    front_end = make_front_end(cfg, torch.device("cpu"))
    assert isinstance(front_end, OrbFrontEnd)
    assert front_end.orb.getMaxFeatures() == 321 and front_end.orb.getNLevels() == 3
    assert front_end.orb.getScaleFactor() == pytest.approx(1.5) and front_end.orb.getFastThreshold() == 9
    assert front_end.ratio == 0.7 and front_end.dense_stride == 4 and front_end.device == torch.device("cpu")


def test_make_front_end_learned_needs_existing_weight_files(tmp_path):
    with pytest.raises(ConfigError, match="features.superpoint_weights"):
        make_front_end(FeatureConfig(front_end="superpoint_lightglue"), torch.device("cpu"))
    with pytest.raises(ConfigError, match="features.lightglue_weights"):
        make_front_end(FeatureConfig(front_end="superpoint_lightglue", superpoint_weights=str(tmp_path / "sp.pth")),
                       torch.device("cpu"))
    missing = tmp_path / "absent" / "superpoint_v1.pth"
    cfg = FeatureConfig(front_end="superpoint_lightglue", superpoint_weights=str(missing),
                        lightglue_weights=str(tmp_path / "lg.pth"))
    with pytest.raises(ConfigError, match="not found") as error:
        make_front_end(cfg, torch.device("cpu"))
    assert str(missing) in str(error.value)


def test_make_front_end_unknown_name_is_a_config_error():
    with pytest.raises(ConfigError, match="features.front_end 'sift'"):
        make_front_end(FeatureConfig(front_end="sift"), torch.device("cpu"))
