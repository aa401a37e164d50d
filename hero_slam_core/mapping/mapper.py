"""Mapping: first-frame initialisation and global bundle adjustment of field and keyframe poses."""

from __future__ import annotations

import threading

import torch

from ..config import SlamConfig
from ..frames import DeviceFrame, sample_pixels
from ..geometry import orthonormalise, pixel_directions, update_pose
from ..keyframes import KeyframeDatabase
from ..losses import rendering_losses
from ..rendering import rays_from_directions, render_rays


class Mapper:
    """Optimises the scene field (and keyframe poses) on rays from the keyframe database.

    Keyframe 0 is the gauge and never moves. Field parameters step every iteration; pose
    gradients accumulate over ``pose_accumulation`` iterations before a pose step, because a
    single iteration holds only a few rays per keyframe.
    """

    def __init__(
        self,
        cfg: SlamConfig,
        field: torch.nn.Module,
        keyframes: KeyframeDatabase,
        generator: torch.Generator,
        lock: threading.Lock,
    ):
        self.cfg = cfg
        self.field = field
        self.keyframes = keyframes
        self.generator = generator
        self.lock = lock
        self.optimiser = torch.optim.Adam(
            [
                {"params": list(field.grid_parameters()), "lr": cfg.mapping.lr_field},
                {"params": list(field.decoder_parameters()), "lr": cfg.mapping.lr_field},
            ],
            betas=(0.9, 0.99),
        )
        self.iterations_run = 0

    def _frame_rays(self, frame: DeviceFrame, pose: torch.Tensor, n: int):
        u, v = sample_pixels(frame, n, 0, self.generator)
        dirs = pixel_directions(frame.camera, u.float(), v.float())
        origins, dirs = rays_from_directions(dirs, pose)
        return origins, dirs, frame.color[v, u], frame.depth[v, u]

    def _step(self, origins, dirs, rgb, depth) -> dict[str, torch.Tensor]:
        out = render_rays(self.field, origins, dirs, depth, self.cfg.render, perturb=self.cfg.render.perturb)
        terms = rendering_losses(out, rgb, depth, self.cfg.render.truncation, self.cfg.loss)
        if self.cfg.loss.smooth > 0 and self.cfg.mapping.smooth_points > 1:
            smooth = self.field.smoothness_loss(self.cfg.mapping.smooth_points, self.cfg.mapping.smooth_voxel)
            terms["smooth"] = self.cfg.loss.smooth * smooth
            terms["total"] = terms["total"] + terms["smooth"]
        return terms

    def initialise(self, frame: DeviceFrame, pose: torch.Tensor) -> float:
        """Fit the field to the first frame alone (its pose fixed)."""
        loss = float("nan")
        for _ in range(self.cfg.mapping.first_frame_iterations):
            with self.lock:
                terms = self._step(*self._frame_rays(frame, pose, self.cfg.mapping.n_rays))
                self.optimiser.zero_grad(set_to_none=True)
                terms["total"].backward()
                self.optimiser.step()
            loss = float(terms["total"].detach())
            self.iterations_run += 1
        return loss

    def bundle_adjust(self, current: DeviceFrame | None = None, current_pose: torch.Tensor | None = None) -> float:
        """Jointly refine the field and all keyframe poses but the first; returns the last loss.

        Rays come uniformly from the stored keyframe pixels, plus a few from the current frame
        (at its tracked pose, held fixed) so that the newest view is always represented.
        """
        cfg = self.cfg.mapping
        n_kf = len(self.keyframes)
        base_poses = self.keyframes.poses
        optimise_poses = cfg.optimise_poses and n_kf > 1
        rot = torch.zeros(n_kf, 3, device=base_poses.device, requires_grad=optimise_poses)
        trans = torch.zeros(n_kf, 3, device=base_poses.device, requires_grad=optimise_poses)
        gauge = torch.ones(n_kf, 1, device=base_poses.device)
        gauge[0] = 0.0
        pose_optimiser = (
            torch.optim.Adam([{"params": [rot], "lr": cfg.lr_rotation}, {"params": [trans], "lr": cfg.lr_translation}])
            if optimise_poses
            else None
        )
        loss = float("nan")
        for it in range(cfg.iterations):
            with self.lock:
                poses = update_pose(base_poses, rot * gauge, trans * gauge)
                sample = self.keyframes.sample(cfg.n_rays)
                origins, dirs = rays_from_directions(sample.dirs_cam, poses[sample.keyframe])
                rgb, depth = sample.rgb, sample.depth
                if current is not None and cfg.current_frame_rays > 0:
                    o2, d2, rgb2, depth2 = self._frame_rays(current, current_pose, cfg.current_frame_rays)
                    origins, dirs = torch.cat([origins, o2]), torch.cat([dirs, d2])
                    rgb, depth = torch.cat([rgb, rgb2]), torch.cat([depth, depth2])
                terms = self._step(origins, dirs, rgb, depth)
                self.optimiser.zero_grad(set_to_none=True)
                terms["total"].backward()
                self.optimiser.step()
            loss = float(terms["total"].detach())
            self.iterations_run += 1
            if pose_optimiser is not None and ((it + 1) % cfg.pose_accumulation == 0 or it + 1 == cfg.iterations):
                pose_optimiser.step()
                pose_optimiser.zero_grad(set_to_none=True)
        if optimise_poses:
            with torch.no_grad():
                self.keyframes.set_poses(orthonormalise(update_pose(base_poses, rot * gauge, trans * gauge)))
        return loss
