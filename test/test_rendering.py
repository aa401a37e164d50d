"""Ray sampling, SDF-to-weight conversion and the rendering losses on analytic scenes."""

import math

import pytest
import torch

from hero_slam_core.config import LossWeights, RenderConfig
from hero_slam_core.geometry import PinholeCamera, pose_from_params
from hero_slam_core.losses import rendering_losses
from hero_slam_core.rendering import (
    rays_from_pixels,
    render_rays,
    sample_depths,
    sdf_to_weights,
)


class SlabField(torch.nn.Module):
    """Analytic scene: solid slabs between z-planes, SDF in truncation units (as the field outputs)."""

    def __init__(self, slabs, truncation, color=(0.2, 0.5, 0.8)):
        super().__init__()
        self.slabs = slabs  # list of (z_front, z_back)
        self.truncation = truncation
        self.color = torch.tensor(color)

    def forward(self, points):
        z = points[:, 2]
        dist = torch.full_like(z, 1e9)
        for front, back in self.slabs:
            inside = (z > front) & (z < back)
            outside = torch.minimum((z - front).abs(), (z - back).abs())
            signed = torch.where(inside, -outside, outside)
            dist = torch.where(signed.abs() < dist.abs(), signed, dist)
        raw = (dist / self.truncation).clamp(-1, 1)
        return raw, self.color.expand(len(z), 3)


CAM = PinholeCamera(100.0, 100.0, 32.0, 24.0, 64, 48)


def fine_config(**kw):
    base = dict(near=0.1, far=5.0, n_uniform=1000, n_near_surface=0, truncation=0.05, perturb=False)
    base.update(kw)
    return RenderConfig(**base)


def test_sampling_is_sorted_and_brackets_depth():
    cfg = RenderConfig(near=0.0, far=5.0, n_uniform=16, n_near_surface=11, near_surface_range=0.1)
    depth = torch.tensor([2.0, 0.0])
    z = sample_depths(depth, cfg, perturb=True)
    assert z.shape == (2, 27)
    assert torch.all(z[:, 1:] >= z[:, :-1])
    near = z[0][(z[0] >= 1.9) & (z[0] <= 2.1)]
    assert len(near) >= 11
    # No depth: near-surface samples spread over [near, far] instead.
    assert z[1].min() >= 0.0 and z[1].max() <= 5.0 and (z[1] > 4.0).sum() >= 2


def test_rendered_depth_of_plane_for_tilted_rays():
    field = SlabField([(2.0, 10.0)], 0.05)
    cfg = fine_config()
    u = torch.tensor([0.0, 32.0, 63.0, 10.0])
    v = torch.tensor([0.0, 24.0, 47.0, 40.0])
    origins, dirs = rays_from_pixels(CAM, torch.eye(4), u, v)
    out = render_rays(field, origins, dirs, torch.zeros(4), cfg, perturb=False)
    # Directions have unit z, so rendered depth is z-depth: 2.0 for every pixel.
    assert torch.allclose(out.depth, torch.full((4,), 2.0), atol=0.005)
    assert torch.allclose(out.rgb, field.color.expand(4, 3), atol=1e-4)
    assert torch.allclose(out.weights.sum(-1), torch.ones(4), atol=1e-5)


def test_rendered_depth_with_camera_pose():
    field = SlabField([(2.0, 10.0)], 0.05)
    # Camera 0.5 m forward of the origin, rotated 10 degrees about y: the centre ray meets z = 2
    # at distance 1.5 / cos(10 deg) along the ray, i.e. z-depth in the camera 1.5 / cos^2... checked below.
    angle = math.radians(10)
    pose = pose_from_params(torch.tensor([0.0, angle, 0.0, 0.0, 0.0, 0.5]))
    origins, dirs = rays_from_pixels(CAM, pose, torch.tensor([32.0]), torch.tensor([24.0]))
    out = render_rays(field, origins, dirs, torch.zeros(1), fine_config(), perturb=False)
    # Camera z axis is tilted by 10 deg; world z rises by cos(angle) per unit camera depth.
    expected = 1.5 / math.cos(angle)
    assert out.depth.item() == pytest.approx(expected, abs=0.006)


def test_occluded_surface_gets_no_weight():
    field = SlabField([(2.0, 2.5), (3.0, 10.0)], 0.05)
    origins, dirs = rays_from_pixels(CAM, torch.eye(4), torch.tensor([32.0]), torch.tensor([24.0]))
    out = render_rays(field, origins, dirs, torch.zeros(1), fine_config(), perturb=False)
    assert out.depth.item() == pytest.approx(2.0, abs=0.005)
    assert out.weights[0][out.z_vals[0] > 2.2].sum() < 1e-6


def test_weights_cut_after_first_crossing():
    z = torch.linspace(0, 4, 9)[None]
    sdf = torch.tensor([[1.0, 1.0, 0.5, -0.5, -1.0, -1.0, 0.5, -0.5, -1.0]])
    w = sdf_to_weights(sdf, z, truncation=1.0)
    assert torch.allclose(w.sum(), torch.tensor(1.0))
    # Crossing interpolated at z = 1.25: samples up to 2.25 stay, everything behind is occluded.
    assert torch.all(w[0, :5] > 0) and torch.all(w[0, 5:] == 0)
    assert w[0, 2] == pytest.approx(w[0, 3].item())  # symmetric around the crossing


def test_sample_behind_crossing_kept_with_coarse_spacing():
    # Spacing (0.1) coarser than the truncation (0.05): the first negative sample must survive,
    # otherwise only free-space samples would share the normalised weight.
    z = torch.tensor([[1.8, 1.9, 2.0, 2.1, 2.2]])
    sdf = torch.tensor([[1.0, 1.0, 0.4, -0.6, -1.0]])
    w = sdf_to_weights(sdf, z, truncation=0.05)
    depth = (w * z).sum()
    assert 2.0 <= depth.item() <= 2.1
    assert w[0, 0] < 1e-4 and w[0, 4] == 0


def test_losses_vanish_for_the_true_scene_and_grow_when_wrong():
    truncation = 0.05
    cfg = RenderConfig(near=0.1, far=5.0, n_uniform=64, n_near_surface=21, near_surface_range=0.25,
                       truncation=truncation, perturb=False)
    weights = LossWeights()
    u = torch.arange(8, 56, 6).float()
    v = torch.full_like(u, 24.0)
    origins, dirs = rays_from_pixels(CAM, torch.eye(4), u, v)
    target_depth = torch.full((len(u),), 2.0)
    target_rgb = torch.tensor([0.2, 0.5, 0.8]).expand(len(u), 3)
    right = rendering_losses(render_rays(SlabField([(2.0, 10.0)], truncation), origins, dirs, target_depth, cfg, False),
                             target_rgb, target_depth, truncation, weights)
    for name in ("rgb", "depth", "sdf", "free_space"):
        assert right[name].item() < 1e-6, name
    wrong = rendering_losses(render_rays(SlabField([(2.1, 10.0)], truncation), origins, dirs, target_depth, cfg, False),
                             target_rgb, target_depth, truncation, weights)
    assert wrong["sdf"].item() > 1.0 and wrong["depth"].item() > 1e-4
    assert wrong["total"].item() == pytest.approx(sum(wrong[k].item() for k in ("rgb", "depth", "sdf", "free_space")))


def test_invalid_depth_rays_only_supervise_colour():
    truncation = 0.05
    cfg = fine_config(n_uniform=64)
    origins, dirs = rays_from_pixels(CAM, torch.eye(4), torch.tensor([32.0]), torch.tensor([24.0]))
    out = render_rays(SlabField([(2.1, 10.0)], truncation), origins, dirs, torch.zeros(1), cfg, False)
    terms = rendering_losses(out, torch.tensor([[0.2, 0.5, 0.8]]), torch.zeros(1), truncation, LossWeights())
    assert terms["depth"].item() == 0 and terms["sdf"].item() == 0 and terms["free_space"].item() == 0
