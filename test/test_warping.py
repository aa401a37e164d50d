"""HERO's warping losses: the gradient reaches the estimated pose and pulls it back to the truth.

The authors' public code evaluated this loss at the ground-truth pose (no gradient); here the
estimated pose is the variable, and these tests would fail if it were not.
"""

import threading

import cv2
import numpy as np
import pytest
import torch
from analytic_room import render_room
from realpairs import PAIR_IDS, load_pair

from hero_slam_core.config import (
    TrackingConfig,
    WarpingConfig,
    config_path,
    load_config,
)
from hero_slam_core.datasets.base import Frame
from hero_slam_core.errors import ConfigError
from hero_slam_core.features.orb import OrbFrontEnd
from hero_slam_core.features.verification import (
    Correspondences,
    keypoint_depths,
    verify_matches,
)
from hero_slam_core.field import SceneField
from hero_slam_core.frames import DeviceFrame
from hero_slam_core.geometry import (
    PinholeCamera,
    PinholeProjection,
    pose_from_params,
    se3_exp,
    update_pose,
)
from hero_slam_core.keyframes import KeyframeDatabase
from hero_slam_core.mapping.bounds import bounds_from_frames
from hero_slam_core.mapping.mapper import Mapper
from hero_slam_core.tracking.gauss_newton import Linearisation, refine_pose
from hero_slam_core.tracking.terms import RenderingTerm, TrackingContext
from hero_slam_core.tracking.tracker import Tracker
from hero_slam_core.tracking.warping import (
    _PATCH_AXIS,
    WarpingTerm,
    _steepest_in_cells,
    textured_depth_slope,
)

# About 4.7 cm and 2.1 degrees: ~20 px of image motion at TUM resolution.
PERTURB_ROT = torch.tensor([0.02, -0.03, 0.01])
PERTURB_TRANS = torch.tensor([0.03, 0.02, -0.03])


def pose_error(pose, truth) -> tuple[float, float]:
    """(translation cm, rotation degrees) of ``truth^-1 pose``."""
    e = np.linalg.inv(np.asarray(truth, dtype=np.float64)) @ np.asarray(pose, dtype=np.float64)
    angle = np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)))
    return 100 * float(np.linalg.norm(e[:3, 3])), float(angle)


_PREPARED = {}


def prepared(pair_id: str):
    """(reference, current) device frames, ORB correspondences and current features, cached."""
    if pair_id not in _PREPARED:
        ref, cur = load_pair(pair_id)
        front_end = OrbFrontEnd()
        f_ref, f_cur = front_end.detect(ref.color), front_end.detect(cur.color)
        corr = verify_matches(f_ref, f_cur, front_end.match(f_ref, f_cur), keypoint_depths(f_ref.keypoints, ref.depth),
                              ref.camera)
        _PREPARED[pair_id] = (ref, cur, corr, f_cur)
    return _PREPARED[pair_id]


def warping_context(pair_id: str):
    ref, cur, corr, f_cur = prepared(pair_id)
    context = TrackingContext(
        reference=DeviceFrame.from_frame(ref, torch.device("cpu")),
        reference_pose=torch.tensor(ref.gt_pose, dtype=torch.float32),
        correspondences=corr, features=f_cur,
    )
    return DeviceFrame.from_frame(cur, torch.device("cpu")), context, cur.gt_pose


def perturbed(truth, scale: float = 1.0) -> torch.Tensor:
    return update_pose(torch.tensor(truth, dtype=torch.float32), scale * PERTURB_ROT, scale * PERTURB_TRANS)


def track(terms, frame, context, start, iterations: int, lr: float):
    """Adam on the losses alone (no Levenberg-Marquardt start): what these tests examine is the gradient."""
    cfg = TrackingConfig(iterations=iterations, lr_rotation=lr, lr_translation=lr, gauss_newton_iterations=0)
    return Tracker(cfg, terms, threading.Lock()).track(frame, [start], context)


@pytest.mark.parametrize("pair_id", PAIR_IDS)
def test_warping_losses_alone_pull_a_perturbed_pose_back(pair_id):
    frame, context, truth = warping_context(pair_id)
    start = perturbed(truth)
    term = WarpingTerm(WarpingConfig())
    result = track([term], frame, context, start, iterations=60, lr=0.003)
    t0, r0 = pose_error(start, truth)
    t1, r1 = pose_error(result.pose, truth)
    assert set(result.terms) == {"kp", "feat", "w_rgb", "w_depth"}
    if pair_id.startswith("tum"):
        assert t1 < 1.0 and r1 < 1.0, (t1, r1)  # the real-pair target
    else:
        # 3DMatch (7-Scenes raw): colour and depth are not registered, so colour keypoints
        # lifted by depth carry a bias of about a centimetre; the pose still comes most of the way.
        assert t1 < 0.5 * t0 and r1 < 0.5 * r0, (t1, r1)


@pytest.mark.parametrize("loss", ["kp", "feat", "rgb", "depth"])
def test_each_warping_loss_has_a_gradient_toward_the_truth(loss):
    """At a small perturbation (~0.5 cm, 0.2 degrees: inside the photometric basin of 3x3
    patches) every loss alone is lower at the truth and its pose gradient is a descent
    direction toward it; for the smooth geometric losses autograd matches a finite difference."""
    frame, context, truth = warping_context("tum_case_2")
    term = WarpingTerm(WarpingConfig(losses=[loss]))
    assert term.prepare(frame, context)
    truth_t = torch.tensor(truth, dtype=torch.float32)
    delta = torch.cat([0.1 * PERTURB_ROT, 0.1 * PERTURB_TRANS])

    def loss_at(step: torch.Tensor) -> torch.Tensor:
        return sum(term.losses(update_pose(truth_t, step[:3], step[3:])).values())

    step = delta.clone().requires_grad_(True)
    value = loss_at(step)
    value.backward()
    toward_truth = -delta / delta.norm()
    directional = float(step.grad @ toward_truth)
    with torch.no_grad():
        assert float(loss_at(torch.zeros(6))) < float(value)
        assert directional < 0
        if loss in ("kp", "depth"):
            # kp is smooth; depth is bilinear in a measured (piecewise-linear) image, so its
            # secant over ~1 px only approximates the local derivative.
            eps, rel = (1e-3, 0.05) if loss == "kp" else (2e-3, 0.35)
            finite = (float(loss_at(delta + eps * toward_truth)) - float(loss_at(delta - eps * toward_truth))) / (2 * eps)
            assert directional == pytest.approx(finite, rel=rel)


@pytest.mark.slow
def test_rendering_loss_alone_is_the_baseline():
    """Co-SLAM's rendering loss on a field fitted to the reference frame, from the same start."""
    ref, cur, _, _ = prepared("tum_case_2")
    cfg = load_config([config_path("tum"), config_path("cpu")])
    cfg.mapping.first_frame_iterations = 60
    device = torch.device("cpu")
    bounds = bounds_from_frames([ref], [ref.gt_pose], 0.5, cfg.render.far)
    field = SceneField(cfg.field, torch.tensor(bounds, dtype=torch.float32))
    keyframes = KeyframeDatabase(cfg.keyframes, ref.camera, device)
    lock = threading.Lock()
    generator = torch.Generator().manual_seed(0)
    Mapper(cfg, field, keyframes, generator, lock).initialise(
        DeviceFrame.from_frame(ref, device), torch.tensor(ref.gt_pose, dtype=torch.float32)
    )
    term = RenderingTerm(lambda: field, cfg.render, cfg.loss, 1024, 20, generator)
    start = perturbed(cur.gt_pose)
    result = track([term], DeviceFrame.from_frame(cur, device), TrackingContext(), start, iterations=30, lr=0.01)
    t0, r0 = pose_error(start, cur.gt_pose)
    t1, r1 = pose_error(result.pose, cur.gt_pose)
    assert t1 < 0.5 * t0 and r1 < 0.75 * r0, (t1, r1)


# ------------------------------------------------------------ exact synthetic frames

CAM = PinholeCamera(120.0, 120.0, 80.0, 60.0, 160, 120)
REF_POSE = pose_from_params(torch.tensor([0.05, 0.3, -0.02, 0.2, -0.1, 0.3]))
CUR_POSE = pose_from_params(torch.tensor([0.07, 0.27, -0.03, 0.24, -0.08, 0.34]))


def room_frame(pose: torch.Tensor, index: int, blur: float = 0.0) -> Frame:
    """An exact render of the analytic room; ``blur`` (pixels) smooths the colour so that the
    image's central differences equal the slope of its bilinear interpolant."""
    color, depth = render_room(CAM, pose)
    color = color.numpy().astype(np.float32)
    if blur:
        color = cv2.GaussianBlur(color, (0, 0), blur)
    return Frame(index, float(index), color, depth.numpy().astype(np.float32), CAM, pose.numpy().astype(np.float64))


def room_patch_term(cfg: WarpingConfig, blur: float = 0.0):
    """The warping term prepared on exact renders of the analytic room (planar walls)."""
    ref, cur = room_frame(REF_POSE, 0, blur), room_frame(CUR_POSE, 1, blur)
    context = TrackingContext(
        reference=DeviceFrame.from_frame(ref, torch.device("cpu")), reference_pose=REF_POSE, features=None
    )
    term = WarpingTerm(cfg)
    assert term.prepare(DeviceFrame.from_frame(cur, torch.device("cpu")), context)
    return term, cur


def test_plane_induced_homography_is_exact_on_planar_walls():
    """On exact renders the warped patches match at the true pose (interpolation error only),
    and both patch losses grow away from it: the homography and the normals are right."""
    term, _ = room_patch_term(WarpingConfig(losses=["rgb", "depth"], patch_sizes=[3, 7]))
    at_truth = term.losses(CUR_POSE)
    away = term.losses(update_pose(CUR_POSE, torch.tensor([0.0, 0.01, 0.0]), torch.tensor([0.02, 0.0, 0.0])))
    assert float(at_truth["w_depth"]) < 1e-4
    assert float(at_truth["w_rgb"]) < 0.01
    assert float(away["w_depth"]) > 5 * float(at_truth["w_depth"])
    assert float(away["w_rgb"]) > 3 * float(at_truth["w_rgb"])


def test_patch_stride_spreads_the_samples_and_keeps_the_homography_exact():
    """A 3x3 patch at stride 3 samples the reference pixels 3 apart (spanning 7x7) around its
    centre, and on planar walls it still matches exactly at the true pose."""
    term, cur = room_patch_term(WarpingConfig(losses=["rgb", "depth"], patch_sizes=[3], patch_stride=3))
    patch = term._patches[0]
    projection = PinholeProjection(cur.camera, torch.device("cpu"))
    plane_points = patch["plane_points"]  # (3, N, P): reference pixels of the samples, below
    u, v = projection.pixels(projection.normalise(plane_points.reshape(3, -1))[0]).reshape(2, *plane_points.shape[1:])
    offsets = torch.stack([u - u[:, 4:5], v - v[:, 4:5]], dim=-1)  # sample 4 is the centre
    expected = torch.tensor([[du, dv] for dv in (-3.0, 0.0, 3.0) for du in (-3.0, 0.0, 3.0)])
    assert torch.allclose(offsets, expected.expand_as(offsets), atol=1e-3)
    at_truth = term.losses(CUR_POSE)
    away = term.losses(update_pose(CUR_POSE, torch.tensor([0.0, 0.01, 0.0]), torch.tensor([0.02, 0.0, 0.0])))
    assert float(at_truth["w_depth"]) < 1e-4 and float(at_truth["w_rgb"]) < 0.01
    assert float(away["w_depth"]) > 5 * float(at_truth["w_depth"])


def test_grey_blur_low_passes_the_grey_level_its_slopes_are_taken_from():
    """With ``grey_blur_px`` a one-pixel dot becomes a Gaussian of that sigma (its second moment
    is sigma squared, its sum kept), and the slope planes are the blurred level's central
    differences: samples a stride apart see the texture's low band, not its aliases."""
    h, w, sigma = 41, 41, 1.2
    color = np.zeros((h, w, 3), np.float32)
    color[20, 20] = 1.0
    frame = Frame(0, 0.0, color, np.ones((h, w), np.float32), PinholeCamera(40.0, 40.0, 20.0, 20.0, w, h))
    sharp = DeviceFrame.from_frame(frame, torch.device("cpu")).intensity_with_gradients
    planes = DeviceFrame.from_frame(frame, torch.device("cpu"), grey_blur_px=sigma).intensity_with_gradients
    grey = planes[0].numpy().astype(np.float64)
    assert grey.sum() == pytest.approx(sharp[0].numpy().sum(), rel=1e-4)
    offsets = np.arange(w) - 20.0
    second_moment = float((grey.sum(0) * offsets**2).sum() / grey.sum())
    assert second_moment == pytest.approx(sigma**2, rel=0.05)
    assert float(grey.max()) < 0.2 * float(sharp[0].max())
    assert np.allclose(planes[1, :, 1:-1].numpy(), (grey[:, 2:] - grey[:, :-2]) / 2, atol=1e-6)
    assert np.allclose(planes[2, 1:-1].numpy(), (grey[2:] - grey[:-2]) / 2, atol=1e-6)


def test_depth_slopes_are_central_differences_kept_where_all_three_pixels_have_depth():
    """The depth planes: depth, validity, and its central differences in u and v, zero where
    the pixel or a neighbour has no depth and on the image border (a sampled slope never blends
    in a missing measurement)."""
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 3.0, (30, 40)).astype(np.float32)
    depth[rng.random((30, 40)) < 0.15] = 0.0
    frame = Frame(0, 0.0, np.zeros((30, 40, 3), np.float32), depth, PinholeCamera(40.0, 40.0, 20.0, 15.0, 40, 30))
    planes = DeviceFrame.from_frame(frame, torch.device("cpu")).depth_with_gradients.numpy()
    valid = depth > 0
    du, dv = np.zeros_like(depth), np.zeros_like(depth)
    du[:, 1:-1] = np.where(valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:], (depth[:, 2:] - depth[:, :-2]) / 2, 0)
    dv[1:-1] = np.where(valid[:-2] & valid[1:-1] & valid[2:], (depth[2:] - depth[:-2]) / 2, 0)
    assert np.array_equal(planes[0], depth) and np.array_equal(planes[1], valid.astype(np.float32))
    np.testing.assert_allclose(planes[2], du, rtol=0, atol=1e-6)
    np.testing.assert_allclose(planes[3], dv, rtol=0, atol=1e-6)
    assert np.count_nonzero(planes[2]) > 0.4 * depth.size and np.count_nonzero(planes[3]) > 0.4 * depth.size


def test_occluded_patches_are_masked_out():
    """Half the current view hidden behind a near board: with the occlusion test the loss at the
    true pose stays near its clean value; with the test disabled the hidden patches count."""
    occluded = room_frame(CUR_POSE, 1)
    occluded.depth[:, : CAM.width // 2] = 0.4
    occluded.color[:, : CAM.width // 2] = 0.0
    losses = {}
    for threshold in (0.05, 1e6):
        term, _ = room_patch_term(WarpingConfig(losses=["rgb"], occlusion_threshold=threshold))
        term.prepare(DeviceFrame.from_frame(occluded, torch.device("cpu")), TrackingContext(
            reference=DeviceFrame.from_frame(room_frame(REF_POSE, 0), torch.device("cpu")), reference_pose=REF_POSE))
        losses[threshold] = float(term.losses(CUR_POSE)["w_rgb"])
    clean, _ = room_patch_term(WarpingConfig(losses=["rgb"]))
    assert losses[0.05] < 2 * float(clean.losses(CUR_POSE)["w_rgb"]) + 1e-3
    assert losses[1e6] > 5 * losses[0.05]


# ------------------------------------------------- Levenberg-Marquardt residuals

def numeric_jacobian(term: WarpingTerm, pose: torch.Tensor, eps: float) -> torch.Tensor:
    """Central differences of the residual rows under ``pose @ exp(xi)``, column by column."""
    columns = []
    for k in range(6):
        step = torch.zeros(6)
        step[k] = eps
        plus, minus = term.linearise(pose @ se3_exp(step)), term.linearise(pose @ se3_exp(-step))
        assert len(plus.residuals) == len(minus.residuals)
        columns.append((plus.residuals - minus.residuals) / (2 * eps))
    return torch.stack(columns)  # (6, M), as Linearisation holds it


@pytest.mark.parametrize("loss", ["rgb", "depth"])
def test_patch_residual_jacobians_match_finite_differences(loss):
    """On exact renders (colour smoothed, so that image slopes are well defined) the analytic
    Jacobian of each patch residual family agrees with central differences in every pose
    direction."""
    term, _ = room_patch_term(WarpingConfig(losses=[loss]), blur=1.5)
    pose = update_pose(CUR_POSE, torch.tensor([0.002, -0.001, 0.001]), torch.tensor([0.003, 0.002, -0.002]))
    rows = term.linearise(pose)
    counted = rows.mask if rows.mask is not None else torch.ones(len(rows.residuals), dtype=torch.bool)
    assert int(counted.sum()) > 100
    analytic, numeric = rows.jacobian[:, counted], numeric_jacobian(term, pose, 1e-4)[:, counted]
    cosine = torch.nn.functional.cosine_similarity(analytic, numeric, dim=1)
    assert bool((cosine > 0.98).all()), cosine


def test_keypoint_residual_jacobian_matches_finite_differences():
    frame, context, truth = warping_context("tum_case_2")
    term = WarpingTerm(WarpingConfig(losses=["kp"]))
    assert term.prepare(frame, context)
    pose = perturbed(truth, 0.1)
    analytic, numeric = term.linearise(pose).jacobian, numeric_jacobian(term, pose, 1e-3)
    assert float((analytic - numeric).norm() / numeric.norm()) < 0.01


def test_levenberg_marquardt_converges_on_exact_frames():
    """From about 1 cm and 0.4 degrees off, a few steps on the patch residuals of exact renders
    land within a millimetre, and the robust cost never rises."""
    term, _ = room_patch_term(WarpingConfig(losses=["rgb", "depth"]))
    start = update_pose(CUR_POSE, torch.tensor([0.004, -0.005, 0.003]), torch.tensor([0.006, -0.005, 0.006]))
    refined, accepted = refine_pose(start, term.linearise, 8)
    t0, r0 = pose_error(start, CUR_POSE)
    t1, r1 = pose_error(refined, CUR_POSE)
    assert t0 > 0.9 and accepted >= 2
    assert t1 < 0.1 and r1 < 0.05, (t1, r1)
    assert term.linearise(refined).cost() < term.linearise(start).cost()


def test_cost_only_linearisation_has_the_same_residuals_and_ends_the_refinement():
    """Without the Jacobian the rows are the same (so is their cost), and the refinement asks
    for it everywhere except at trial poses no step leaves from, judged by their cost alone."""
    frame, context, truth = warping_context("tum_case_2")
    term = WarpingTerm(WarpingConfig(losses=["rgb", "depth", "kp"]))
    assert term.prepare(frame, context)
    pose = perturbed(truth, 0.1)
    full, cost_only = term.linearise(pose), term.linearise(pose, jacobian=False)
    assert cost_only.jacobian is None and full.jacobian.shape == (6, len(full.residuals))
    assert torch.equal(full.residuals, cost_only.residuals) and torch.equal(full.mask, cost_only.mask)
    asked = []

    def recording(candidate, jacobian=True):
        asked.append(jacobian)
        return term.linearise(candidate, jacobian)

    refine_pose(pose, recording, 3)
    assert asked == [True, True, True, False]
    # A step below the convergence bound ends the refinement where it is accepted: its trial
    # pose goes without a Jacobian too (a rejected one leaves from the previous pose again).
    asked.clear()
    _, accepted = refine_pose(pose, recording, 3, converged=1.0)
    assert accepted == 1 and asked[0] and len(asked) >= 2 and not any(asked[1:])


def test_losses_at_the_refined_pose_reuse_its_last_warp():
    """The refinement returns a pose it linearised; the losses there (scoring, no gradient)
    take that linearisation's keypoint projection and patch warp instead of recomputing them,
    and equal what a fresh evaluation gives. A pose that carries a gradient is warped anew."""
    frame, context, truth = warping_context("tum_case_1")
    cfg = WarpingConfig(n_patches=128, gn_patches=128, patch_sizes=[3], gn_patch_size=3)
    term = WarpingTerm(cfg)
    assert term.prepare(frame, context)
    refined, accepted = refine_pose(perturbed(truth, 0.1), term.linearise, 3)
    assert accepted >= 1 and np.array_equal(term._linearised.pose, refined.double().numpy())
    projected = []
    original = term._project_patch
    term._project_patch = lambda *args: projected.append(1) or original(*args)
    with torch.no_grad():
        reused = term.losses(refined)
    assert not projected
    linearised, term._linearised = term._linearised, None
    expected = term.losses(refined)  # recomputed, with the same occlusion tests
    assert projected and reused.keys() == expected.keys() == {"kp", "feat", "w_rgb", "w_depth"}
    projected.clear()
    term._linearised = linearised
    for key in expected:
        assert float(reused[key]) == pytest.approx(float(expected[key]), rel=1e-4), key
    moving = refined.clone().requires_grad_(True)
    total = sum(term.losses(moving).values())
    (gradient,) = torch.autograd.grad(total, moving)
    assert projected and float(gradient.abs().sum()) > 0


@pytest.mark.parametrize("pair_id", PAIR_IDS)
def test_tracker_refines_the_verified_pose_on_real_pairs(pair_id):
    """What the tracker does: Levenberg-Marquardt from the verified PnP pose, then one loss
    evaluation; on the TUM pairs the result is within the issue's 1 cm / 1 degree."""
    frame, context, truth = warping_context(pair_id)
    ref_pose = context.reference_pose
    verified = ref_pose @ torch.as_tensor(np.linalg.inv(context.correspondences.relative), dtype=torch.float32)
    term = WarpingTerm(WarpingConfig())
    cfg = TrackingConfig(iterations=1, gauss_newton_iterations=4)
    result = Tracker(cfg, [term], threading.Lock()).track(frame, [verified], context)
    t1, r1 = pose_error(result.pose, truth)
    limit = 1.0 if pair_id.startswith("tum") else 2.5  # 3DMatch: unregistered colour/depth (see above)
    assert t1 < limit and r1 < 1.0, (t1, r1)
    assert result.state == "ok"


def test_a_verified_pose_from_crowded_inliers_is_at_best_weak():
    """The tracker caps a frame at weak when its verified inliers crowd into one spot
    (tracking.min_inlier_spread): here the real pair's spread is set just above the bound."""
    frame, context, _ = warping_context("tum_case_2")
    share = context.correspondences.inlier_spread / (frame.camera.width * frame.camera.height / 12)
    assert share > 0.2  # a real pair's inliers cover the image
    verified = context.reference_pose @ torch.as_tensor(
        np.linalg.inv(context.correspondences.relative), dtype=torch.float32)
    for bound, state in ((share * 0.9, "ok"), (share * 1.1, "weak")):
        cfg = TrackingConfig(iterations=1, gauss_newton_iterations=2, min_inlier_spread=bound)
        result = Tracker(cfg, [WarpingTerm(WarpingConfig())], threading.Lock()).track(frame, [verified], context)
        assert result.state == state, (bound, result.state)


def test_levenberg_marquardt_leaves_an_unconstrained_pose_alone():
    """Rows that constrain no direction (a zero Jacobian) or a non-finite system end the
    refinement at the start pose instead of raising or returning NaN."""
    start = REF_POSE.clone()
    flat = Linearisation(torch.ones(20), torch.zeros(6, 20), 2.0)
    pose, accepted = refine_pose(start, lambda pose, jacobian=True: flat, 4)
    assert accepted == 0 and torch.equal(pose, start)
    broken = Linearisation(torch.full((20,), float("nan")), torch.ones(6, 20), 2.0)
    pose, accepted = refine_pose(start, lambda pose, jacobian=True: broken, 4)
    assert accepted == 0 and torch.equal(pose, start)


def test_the_cost_is_the_mean_huber_loss_and_the_weights_its_reweighting():
    """Against torch's Huber loss (quadratic inside the threshold, linear outside) and the
    IRLS weights huber / max(|r|, huber), on residuals either side of the threshold."""
    residuals = torch.tensor([0.0, 0.5, -1.9, 2.0, -2.5, 7.0, -40.0])
    rows = Linearisation(residuals, torch.zeros(6, 7), 2.0)
    expected = torch.nn.functional.huber_loss(residuals, torch.zeros(7), delta=2.0, reduction="mean")
    assert rows.cost() == pytest.approx(float(expected), rel=1e-6)
    assert torch.allclose(rows.weights, torch.tensor([1.0, 1.0, 1.0, 1.0, 0.8, 2 / 7, 0.05]))
    assert torch.equal(rows.residuals, torch.tensor([0.0, 0.5, -1.9, 2.0, -2.5, 7.0, -40.0]))  # left as they were


def test_masked_rows_take_no_part_in_the_cost_or_the_weights():
    """Rows of patches out of view stay in place, masked: the cost is the mean over the
    counted rows, their weights are zero, and with no row counted a step is never accepted."""
    gen = torch.Generator().manual_seed(0)
    residuals, jacobian = torch.randn(30, generator=gen), torch.randn(6, 30, generator=gen)
    mask = torch.arange(30) < 20
    wild = residuals.clone()
    wild[20:] = 1e4  # garbage where the mask is off
    masked = Linearisation(wild, jacobian, 2.0, mask)
    counted = Linearisation(residuals[:20], jacobian[:, :20], 2.0)
    assert masked.rows == 20 and masked.cost() == pytest.approx(counted.cost(), rel=1e-6)
    assert torch.equal(masked.weights[20:], torch.zeros(10)) and torch.allclose(masked.weights[:20], counted.weights)
    both = Linearisation.concatenate([masked, counted])
    assert both.rows == 40 and both.cost() == pytest.approx(counted.cost(), rel=1e-6)
    assert Linearisation(wild, jacobian, 2.0, torch.zeros(30, dtype=torch.bool)).cost() == float("inf")


def test_patch_centres_take_the_steepest_pixel_of_each_cell_with_depth():
    """Each grid cell contributes its steepest grey-level pixel; a cell whose steepest pixel has
    no depth gives its steepest pixel with depth instead."""
    h, w = 48, 64
    color = np.full((h, w, 3), 0.5, np.float32)
    color[10, 20] = color[30, 40] = 1.0  # two bright dots: the steepest slopes sit beside them
    depth = np.ones((h, w), np.float32)
    depth[10, 19] = depth[10, 21] = 0.0  # no depth beside the first dot's left and right
    camera = PinholeCamera(50.0, 50.0, 32.0, 24.0, w, h)
    frame = DeviceFrame.from_frame(Frame(0, 0.0, color, depth, camera), torch.device("cpu"))
    u, v = _steepest_in_cells(textured_depth_slope(frame, 4), 12, margin=4)
    cell = int(((h - 8) * (w - 8) / 12) ** 0.5)
    assert len(u) == ((h - 8) // cell) * ((w - 8) // cell)
    picked = set(zip(u.tolist(), v.tolist()))
    assert {(39, 30), (41, 30)} & picked  # beside the second dot (slope 0.25 left or right)
    assert not {(19, 10), (21, 10)} & picked  # the first dot's left/right neighbours lack depth
    assert {(20, 9), (20, 11)} & picked  # so its vertical neighbours are chosen
    slopes = frame.intensity_with_gradients[1:, v, u].norm(dim=0)
    assert bool((depth[v.numpy(), u.numpy()] > 0).all()) and float(slopes.max()) == pytest.approx(0.25)


def test_keypoint_centres_are_capped_and_grid_cells_fill_the_budget():
    """With 100 verified keypoints and a budget of 64 centres, the keypoints alone would take all
    64; ``max_keypoint_patches: 10`` keeps 10 of them, taken evenly from their list, and patches
    at the steepest pixels of grid cells fill the rest of the budget."""
    ref = DeviceFrame.from_frame(room_frame(REF_POSE, 0), torch.device("cpu"))
    rng = np.random.default_rng(0)
    pixels = np.stack([rng.integers(20, 140, 100), rng.integers(20, 100, 100)], 1).astype(np.float32)
    corr = Correspondences(pixels, pixels, np.ones((100, 3), np.float32), np.ones(100, bool), np.eye(4),
                           np.arange(100), np.arange(100), np.ones(100, np.float32), pixels)
    centres, patches = {}, {}
    for cap in (None, 10):
        term = WarpingTerm(WarpingConfig(losses=["rgb", "depth"], n_patches=64, max_keypoint_patches=cap))
        indices, taken = term._keypoint_rows(corr, 64)
        assert taken == len(indices)
        centres[cap] = pixels[indices]
        (patches[cap],) = term._prepare_patches(ref, corr, 64, [3])
    assert np.array_equal(centres[None], pixels[:64])  # no limit: the budget is all keypoints
    assert np.array_equal(centres[10], pixels[np.linspace(0, 99, 10).round().astype(int)])
    lifted, _, _ = WarpingTerm(WarpingConfig(losses=["rgb", "depth"]))._lift_patches(
        ref, *torch.from_numpy(centres[10]).round().long().T, [3], None)
    cells = patches[10]["scale"][lifted:]  # after the keypoint patches: the cells' 54 at most
    assert 30 <= len(cells) <= 54
    assert len(patches[None]["scale"]) <= 64
    with pytest.raises(ConfigError, match="max_keypoint_patches must be >= 0"):
        load_config([], {"warping": {"max_keypoint_patches": -1}})


def test_patches_lifted_apart_equal_patches_lifted_together():
    """Keypoint patches are lifted per frame and the grid cells' once per reference; each patch
    is computed on its own, so the concatenation is exactly the set lifted in one go, in the
    keypoints-first order, at every size."""
    ref = DeviceFrame.from_frame(room_frame(REF_POSE, 0), torch.device("cpu"))
    rng = np.random.default_rng(1)
    pixels = np.stack([rng.integers(20, 140, 30), rng.integers(20, 100, 30)], 1).astype(np.float32)
    corr = Correspondences(pixels, pixels, np.ones((30, 3), np.float32), np.ones(30, bool), np.eye(4),
                           np.arange(30), np.arange(30), np.ones(30, np.float32), pixels)
    motion = torch.tensor(se3_exp(np.array([0.01, -0.02, 0.005, 0.004, 0.0, -0.003])), dtype=torch.float32)
    term = WarpingTerm(WarpingConfig(losses=["rgb", "depth"], max_keypoint_patches=12))
    for depth_motion in (None, motion):
        split = term._prepare_patches(ref, corr, 80, [3, 5], depth_motion)
        margin = 5 // 2 * term.cfg.patch_stride + term.cfg.normal_step + 1
        indices, taken = term._keypoint_rows(corr, 80)
        u, v = torch.from_numpy(pixels[indices]).round().long().T
        assert bool(((u >= margin) & (u < 160 - margin) & (v >= margin) & (v < 120 - margin)).all())
        cu, cv = _steepest_in_cells(textured_depth_slope(ref, margin), 80 - taken, margin)
        count, together, _ = term._lift_patches(ref, torch.cat([u, cu[:80 - taken]]), torch.cat([v, cv[:80 - taken]]),
                                             [3, 5], depth_motion)
        assert len(split) == 2 and count > 40
        for mine, theirs in zip(split, together):
            assert mine.keys() == theirs.keys()
            for key in mine:
                assert torch.equal(mine[key], theirs[key]), key


def test_keypoint_patches_kept_per_reference_follow_each_frames_inliers():
    """Every reference keypoint's patches are lifted once per reference and keypoint array;
    frames with other inliers, and a denser detection of the same reference (another keypoint
    array, as a dense retry makes), get exactly the patches lifted around their own centres
    (those inside the margin), first in their patch set."""
    ref = DeviceFrame.from_frame(room_frame(REF_POSE, 0), torch.device("cpu"))
    rng = np.random.default_rng(2)

    def correspondences(keypoints, matched, inliers):
        n = len(matched)
        return Correspondences(keypoints[matched], keypoints[matched], np.ones((n, 3), np.float32), inliers, np.eye(4),
                               matched, np.arange(n), np.ones(n, np.float32), keypoints)

    sparse = np.stack([rng.uniform(0, 160, 60), rng.uniform(0, 120, 60)], 1).astype(np.float32)  # some near the border
    dense = np.stack([rng.uniform(10, 150, 90), rng.uniform(10, 110, 90)], 1).astype(np.float32)
    frames = [correspondences(sparse, rng.permutation(60)[:40], rng.random(40) < 0.8) for _ in range(3)]
    frames.append(correspondences(dense, rng.permutation(90)[:50], np.ones(50, bool)))
    reused = WarpingTerm(WarpingConfig(losses=["rgb", "depth"], max_keypoint_patches=12))
    margin = 3 // 2 * reused.cfg.patch_stride + reused.cfg.normal_step + 1
    for corr in frames:
        (mine,) = reused._prepare_patches(ref, corr, 40, [3])
        assert reused._table_source[1] is corr.ref_keypoints and len(reused._tables) == 1
        indices, _ = reused._keypoint_rows(corr, 40)
        u, v = torch.from_numpy(corr.ref_keypoints[indices]).round().long().T
        inside = (u >= margin) & (u < 160 - margin) & (v >= margin) & (v < 120 - margin)
        count, (theirs,), _ = WarpingTerm(reused.cfg)._lift_patches(ref, u[inside], v[inside], [3], None)
        assert count >= 6
        for key in theirs:
            axis = _PATCH_AXIS.get(key, 0)
            assert torch.equal(mine[key].narrow(axis, 0, count), theirs[key]), key
    rows, _ = next(iter(reused._tables.values()))
    assert (rows >= 0).sum() > 60  # most of the denser keypoints lifted, in one go


def test_kept_cell_patches_stay_as_lifted():
    """A frame's patches gain their visibility tests at the poses tried; the cells' patches kept
    for the next frames of that reference do not, and another depth motion lifts its own."""
    frame, context, _ = warping_context("tum_case_1")
    term = WarpingTerm(WarpingConfig(losses=["rgb", "depth"], n_patches=64, gn_patches=64, max_keypoint_patches=16))
    for correspondences in (context.correspondences, None):  # keypoint and cell patches, then cells only
        context.correspondences = correspondences
        assert term.prepare(frame, context)
        term.losses(context.reference_pose)
        assert "consistent" in term._patches[0]
        kept = [patches for _, patches in term._cells.values()]
        assert kept and all("consistent" not in patch for patches in kept for patch in patches)
    before = len(term._cells)
    context.reference_depth_motion = torch.tensor(se3_exp(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0])), dtype=torch.float32)
    assert term.prepare(frame, context)
    assert len(term._cells) == before + 1


def test_a_term_reused_for_a_new_reference_takes_that_references_patches():
    """The slope maps behind the grid centres are kept per reference: after tracking against one
    pair's reference, a term prepared against another reference chooses exactly the patches a
    fresh term does (not the first reference's centres)."""
    cfg = WarpingConfig(losses=["rgb", "depth"], n_patches=64, gn_patches=64)
    reused = WarpingTerm(cfg)
    for pair_id in ("tum_case_1", "tum_case_2"):
        frame, context, _ = warping_context(pair_id)
        context.correspondences = None  # grid centres only: the slope map decides them all
        assert reused.prepare(frame, context)
        fresh = WarpingTerm(cfg)
        assert fresh.prepare(frame, context)
        for mine, theirs in zip(reused._patches + reused._gn_patches, fresh._patches + fresh._gn_patches):
            assert torch.equal(mine["measured_points"], theirs["measured_points"])


def test_grid_cells_kept_per_reference_follow_the_count_asked_for():
    """The cells' patches are kept per reference and count: asked for 32 after 64 (fewer
    keypoints left more of the budget), a term gives the coarser grid a fresh term gives."""
    ref = DeviceFrame.from_frame(room_frame(REF_POSE, 0), torch.device("cpu"))
    reused = WarpingTerm(WarpingConfig(losses=["rgb", "depth"]))
    for count in (64, 32, 64):
        mine = reused._cell_patches(ref, count, 4, [3], None)
        theirs = WarpingTerm(WarpingConfig(losses=["rgb", "depth"]))._cell_patches(ref, count, 4, [3], None)
        assert mine[0] == theirs[0] and count // 3 <= mine[0] <= count
        assert all(torch.equal(mine[1][0][key], theirs[1][0][key]) for key in mine[1][0])


def test_refinement_solves_its_own_denser_patch_set():
    """gn_patches / gn_patch_size shape the rows Levenberg-Marquardt solves and leave the
    losses' patches alone; on exact renders 24 small patches leave the pose millimetres off, the
    dense set converges."""
    start = update_pose(CUR_POSE, torch.tensor([0.004, -0.005, 0.003]), torch.tensor([0.006, -0.005, 0.006]))
    rows, errors = {}, {}
    for count, size in ((32, 3), (256, 5)):
        term, _ = room_patch_term(WarpingConfig(losses=["rgb", "depth"], n_patches=32, gn_patches=count,
                                                gn_patch_size=size))
        (losses_patches,) = term._patches  # one size, at most 32 centres (some fall on grazing walls)
        assert losses_patches["plane_points"].shape[2] == 9 and 16 <= losses_patches["plane_points"].shape[1] <= 32
        rows[count] = term.linearise(start).rows
        refined, _ = refine_pose(start, term.linearise, 8)
        errors[count] = pose_error(refined, CUR_POSE)
    assert errors[256][0] < 0.1 and errors[256][1] < 0.05 and errors[32][0] > 2 * errors[256][0], errors
    assert rows[256] > 15 * rows[32]  # 256 x 25 pixels against 32 x 9, less the patches out of view


def test_depth_taken_apart_from_colour_is_compared_at_the_depth_cameras_pose():
    """Kinect-like frames: each depth image rendered where the camera was a few milliseconds
    after its colour image (6-7 mm and 0.3 degrees on), as the frames' depth motions say.
    Refined on the depth residuals alone, the pose lands on the colour image's pose when both
    motions are given, and millimetres off (at the depth images' poses) without them."""
    ref_motion = pose_from_params(torch.tensor([0.003, -0.004, 0.002, 0.006, -0.003, 0.002]))
    cur_motion = pose_from_params(torch.tensor([-0.002, 0.004, 0.003, -0.004, 0.005, -0.003]))

    def kinect_frame(pose, motion, index):
        color, _ = render_room(CAM, pose)
        _, depth = render_room(CAM, pose @ motion)
        return DeviceFrame.from_frame(Frame(index, float(index), color.numpy().astype(np.float32),
                                            depth.numpy().astype(np.float32), CAM), torch.device("cpu"))

    ref, cur = kinect_frame(REF_POSE, ref_motion, 0), kinect_frame(CUR_POSE, cur_motion, 1)
    start = update_pose(CUR_POSE, torch.tensor([0.003, -0.002, 0.002]), torch.tensor([0.004, -0.004, 0.003]))
    errors = {}
    for given in (True, False):
        context = TrackingContext(reference=ref, reference_pose=REF_POSE,
                                  depth_motion=cur_motion if given else None,
                                  reference_depth_motion=ref_motion if given else None)
        term = WarpingTerm(WarpingConfig(losses=["depth"]))
        assert term.prepare(cur, context)
        refined, _ = refine_pose(start, term.linearise, 10)
        errors[given] = pose_error(refined, CUR_POSE)
    assert errors[True][0] < 0.05 and errors[True][1] < 0.03, errors  # cm, degrees
    assert errors[False][0] > 0.5, errors
