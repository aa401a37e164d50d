"""HERO's feature-metric warping losses (REFERENCE 1), differentiable in the current pose.

Between the posed reference frame i and the current frame j at candidate pose T_j, with the
relative motion T_ij = T_j^-1 T_i:

* ``kp`` (L_fp): verified reference keypoints, lifted by their depth, reproject onto their
  matches in j (Huber of the pixel distance).
* ``feat`` (L_fd): the current dense descriptors at the reprojected keypoints agree with
  those at the matched keypoints.
* ``rgb`` / ``depth`` (L_w_rgb, L_w_depth): small patches around reference pixels are warped
  into j by the plane-induced homography of their local depth plane, H = K (R + t n^T / d) K^-1,
  and compared by SSIM with what j sees there; for depth, the reference patch's points moved
  into j give the depths j should measure.

Every term is a masked mean: patches must land inside the image on valid depth and pass an
occlusion test at the candidate pose. The estimated pose is the variable throughout (never
the ground truth), so the losses pull a perturbed pose back toward the true one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from ..config import WarpingConfig
from ..frames import DeviceFrame
from ..geometry import (
    PinholeProjection,
    invert_pose,
    pixel_directions,
    rotation_angle,
    to_host,
    to_tensor,
    transform_points,
)
from ..losses import masked_mean, patch_dissimilarity
from .gauss_newton import Linearisation, depth_jacobian, image_jacobian
from .terms import TrackingContext, TrackingTerm

_MIN_KEYPOINTS = 6
_MIN_PATCHES = 8
_VISIBILITY_REFRESH = (0.01, 0.0087)  # metres, radians (0.5 degrees) of pose change
_GRAZING_COSINE = 0.15  # patches seen this obliquely in the reference have unreliable normals
# SSIM constants for depth relative to the patch centre: 1 % structure is ignored, since depth
# noise (~0.3 % of depth) has no structure worth matching; the mean (plane offset) is what counts.
_DEPTH_C1, _DEPTH_C2 = 1e-4, 1e-4
_PATCH_AXIS = {"plane_points": 1, "measured_points": 1}  # (3, N, P) patch tensors; the others are (N, ...)


def sample_planes(planes: torch.Tensor, grid: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Bilinear samples (C, *shape) of (C, H, W) image planes at a
    :meth:`~hero_slam_core.geometry.PinholeProjection.grid` of ``shape`` positions (built once,
    it serves every set of planes sampled there); channel first, so that each channel is a
    contiguous tensor."""
    out = F.grid_sample(planes[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0].reshape(planes.shape[0], *shape)


class WarpedPatch(NamedTuple):
    """Reference patches (N, P pixels) moved into the current frame at one relative pose.
    Points are channel first (see ``transform_points``)."""

    normalised: torch.Tensor  # (2, N, P) the plane points' normalised image coordinates in the current camera
    inverse_z: torch.Tensor  # (N, P) and their 1 / z (see PinholeProjection.normalise)
    grid: torch.Tensor  # their grid_sample coordinates, for sampling more planes there
    seen_depth: torch.Tensor  # (N, P) depth the current frame measures there
    seen_du: torch.Tensor  # (N, P) its derivatives in u and v
    seen_dv: torch.Tensor
    moved_measured: torch.Tensor  # (3, N, P) the reference's measured points, moved
    visible: torch.Tensor  # (N,) patches inside, on valid depth, not occluded


class Linearised(NamedTuple):
    """What the last linearisation computed at a pose, for the losses at that same pose (the
    refinement's result, scored next): the keypoints' projection and the refinement patches' warp."""

    pose: np.ndarray  # (4, 4) host pose
    keypoints: tuple[torch.Tensor, torch.Tensor] | None  # pixels (2, M) and z of the reprojected keypoints
    patch: dict[str, torch.Tensor] | None  # the refinement patch set, and its warp
    warped: WarpedPatch | None


def depth_normals(frame: DeviceFrame, u: torch.Tensor, v: torch.Tensor, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals (N, 3) facing the camera from central differences of back-projected depth,
    and a validity mask (all four neighbours have depth)."""
    h, w = frame.depth.shape

    def point(du: int, dv: int) -> tuple[torch.Tensor, torch.Tensor]:
        uu, vv = (u + du).clamp(0, w - 1), (v + dv).clamp(0, h - 1)
        z = frame.depth[vv, uu]
        return pixel_directions(frame.camera, uu.float(), vv.float()) * z[:, None], z > 0

    (right, ok_r), (left, ok_l) = point(step, 0), point(-step, 0)
    (down, ok_d), (up, ok_u) = point(0, step), point(0, -step)
    normal = torch.linalg.cross(right - left, down - up, dim=-1)
    length = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    normal = normal / length.clamp_min(1e-12)
    centre = pixel_directions(frame.camera, u.float(), v.float())
    normal = torch.where((normal * centre).sum(-1, keepdim=True) > 0, -normal, normal)
    valid = ok_r & ok_l & ok_d & ok_u & (length[:, 0] > 0)
    return normal, valid


def textured_depth_slope(frame: DeviceFrame, margin: int) -> torch.Tensor:
    """Squared grey-level slope of the image less ``margin``, -1 where depth is missing: what
    patch centres are chosen by. It depends on the reference frame alone, and frame-to-keyframe
    tracking keeps one reference for many frames, so it is computed once per reference (it was
    1.6 of a feature_metric frame's 2.7 ms of centre choice)."""
    h, w = frame.depth.shape
    samples = frame.intensity_with_gradients[:, margin : h - margin, margin : w - margin]
    slope = samples[1] ** 2 + samples[2] ** 2
    return torch.where(frame.depth[margin : h - margin, margin : w - margin] > 0, slope, torch.full_like(slope, -1.0))


def _steepest_in_cells(slope: torch.Tensor, count: int, margin: int) -> tuple[torch.Tensor, torch.Tensor]:
    """About ``count`` pixels (u, v) of the full image: in each cell of a square grid over a
    :func:`textured_depth_slope` map, the one with the largest slope among pixels with depth."""
    h, w = slope.shape
    cell = max(1, int((h * w / max(count, 1)) ** 0.5))
    rows, cols = h // cell, w // cell
    cells = slope[: rows * cell, : cols * cell].reshape(rows, cell, cols, cell).permute(0, 2, 1, 3)
    best = cells.reshape(rows, cols, cell * cell).argmax(-1)
    row = torch.arange(rows, device=best.device)[:, None] * cell + best // cell + margin
    col = torch.arange(cols, device=best.device)[None, :] * cell + best % cell + margin
    return col.reshape(-1), row.reshape(-1)


class WarpingTerm(TrackingTerm):
    """The enabled warping losses, each weighted as configured."""

    name = "warping"

    def __init__(self, cfg: WarpingConfig):
        self.cfg = cfg
        self.enabled = set(cfg.losses)
        self._ready = False
        self._cell_frame: DeviceFrame | None = None  # the reference whose slope maps and cells are kept
        self._slopes: dict[int, torch.Tensor] = {}  # by margin (the patch sets' sizes differ)
        # The grid cells' patches by margin, count, sizes and the reference's depth motion: with
        # the keypoint patches capped, the count is the same on most frames of a reference.
        self._cells: dict[tuple, tuple[int, list[dict[str, torch.Tensor]]]] = {}
        # Every reference keypoint's patches, by margin, sizes and depth motion (see _keypoint_table),
        # kept for the reference's frame and keypoint array.
        self._table_source: tuple[DeviceFrame, np.ndarray] | None = None
        self._tables: dict[tuple, tuple[np.ndarray, list[dict[str, torch.Tensor]]]] = {}
        self._projection: PinholeProjection | None = None  # the current camera's, kept while it is the same

    # ----------------------------------------------------------------- prepare
    def prepare(self, frame: DeviceFrame, context: TrackingContext) -> bool:
        self._ready = False
        self._mask_pose = None
        self._linearised: Linearised | None = None
        ref, corr = context.reference, context.correspondences
        if ref is None or context.reference_pose is None or not self.enabled:
            return False
        device = frame.depth.device
        self._frame = frame
        if self._projection is None or self._projection.camera != frame.camera or self._projection.device != device:
            self._projection = PinholeProjection(frame.camera, device)
            self._unit_slopes = torch.eye(2, device=device)[:, :, None]  # (2, 2, 1): (1, 0) and (0, 1) as columns
        self._ref_pose = context.reference_pose
        self._ref_host = to_host(self._ref_pose)
        # The current depth image is compared at the depth camera's pose: pose @ depth_motion.
        self._depth_from_colour = invert_pose(context.depth_motion) if context.depth_motion is not None else None
        self._reference_depth_apart = context.reference_depth_motion is not None
        have_keypoints = corr is not None and corr.verified and corr.n_inliers >= _MIN_KEYPOINTS
        self._kp = None
        if have_keypoints and self.enabled & {"kp", "feat"}:
            inliers = corr.inliers  # picked on the host: a boolean index of a tensor costs far more
            self._kp = (
                torch.from_numpy(np.ascontiguousarray(corr.ref_points[inliers].T)).to(device),  # (3, M)
                torch.from_numpy(np.ascontiguousarray(corr.cur_pixels[inliers].T)).to(device),  # (2, M): u row, v row
                torch.from_numpy(corr.cur_sigmas[inliers]).to(device),
            )
            self._kp_row_scale = self._kp[2] * self.cfg.gn_sigma_kp_px
            dense = context.features.dense if context.features is not None else None
            self._dense = dense
            self._dense_target = dense.sample(self._kp[1].T) if dense is not None else None
        self._patches, self._gn_patches = [], []
        if self.enabled & {"rgb", "depth"}:
            verified, cfg = (corr if have_keypoints else None), self.cfg
            if cfg.gn_patches == cfg.n_patches:  # one list of centres, normals and planes for both
                sizes = list(dict.fromkeys([*cfg.patch_sizes, cfg.gn_patch_size]))
                by_size = dict(zip(sizes, self._prepare_patches(ref, verified, cfg.n_patches, sizes,
                                                                context.reference_depth_motion)))
                if by_size:
                    self._patches = [by_size[size] for size in cfg.patch_sizes]
                    self._gn_patches = [by_size[cfg.gn_patch_size]]
            else:  # each count its own grid: the steepest pixel of a coarser cell is a stronger one
                motion = context.reference_depth_motion
                self._patches = self._prepare_patches(ref, verified, cfg.n_patches, cfg.patch_sizes, motion)
                self._gn_patches = self._prepare_patches(ref, verified, cfg.gn_patches, [cfg.gn_patch_size], motion)
        self._ready = self._kp is not None or bool(self._patches)
        return self._ready

    def _keypoint_rows(self, corr, count: int) -> tuple[np.ndarray, int]:
        """The verified keypoints that centre patches (textured and matched; at most
        ``max_keypoint_patches`` and ``count``, taken evenly from their list), as indices into
        the reference's keypoints, and how many were taken (what they cost of the budget)."""
        if corr is None:
            return np.zeros(0, dtype=np.int64), 0
        indices = corr.ref_indices[corr.inliers]
        cap = self.cfg.max_keypoint_patches
        if cap is not None and len(indices) > cap:
            indices = indices[np.linspace(0, len(indices) - 1, cap).round().astype(np.int64)]
        indices = indices[:count]
        return indices, len(indices)

    def _keypoint_table(self, ref: DeviceFrame, keypoints: np.ndarray, margin: int, sizes: list[int],
                        depth_motion: torch.Tensor | None) -> tuple[np.ndarray, list[dict[str, torch.Tensor]]]:
        """Patches around every keypoint of the reference (rounded to its pixel) that lies
        ``margin`` inside the image, lifted once per reference: which of them centre a frame's
        patches changes from frame to frame, and lifting a few costs as many tensor operations
        as lifting all (1.8 of a feature_metric frame's 2.4 ms of patch preparation). Returns
        each keypoint's row in the lifted patches (-1: too near the border, or no usable plane)."""
        if self._table_source is None or self._table_source[0] is not ref or self._table_source[1] is not keypoints:
            self._table_source, self._tables = (ref, keypoints), {}
        key = (margin, tuple(sizes), None if depth_motion is None else tuple(depth_motion.flatten().tolist()))
        if key not in self._tables:
            h, w = ref.depth.shape
            px = torch.from_numpy(np.ascontiguousarray(keypoints, np.float32)).to(ref.depth.device).round().long()
            u, v = px[:, 0], px[:, 1]
            inside = ((u >= margin) & (u < w - margin) & (v >= margin) & (v < h - margin)).nonzero()[:, 0]
            count, patches, kept = self._lift_patches(ref, u[inside], v[inside], sizes, depth_motion)
            rows = np.full(len(keypoints), -1, dtype=np.int64)
            rows[inside[kept].cpu().numpy()] = np.arange(count)
            self._tables[key] = rows, patches
        return self._tables[key]

    def _cell_patches(self, ref: DeviceFrame, count: int, margin: int, sizes: list[int],
                      depth_motion: torch.Tensor | None) -> tuple[int, list[dict[str, torch.Tensor]]]:
        """Patches around the pixel of steepest grey-level slope in each cell of a grid (spread
        over the image, and where alignment has something to hold on to; in a cell without
        texture it is still a depth measurement), at most ``count``. They depend on the
        reference alone, and frame-to-keyframe tracking keeps one reference for many frames, so
        they are lifted once per reference, count, sizes and depth motion (0.3 of a feature_metric
        frame's 2.9 ms of patch preparation: lifting the few keypoint patches costs as many tensor
        operations as lifting all)."""
        if self._cell_frame is not ref:
            self._cell_frame, self._slopes, self._cells = ref, {}, {}
        key = (margin, count, tuple(sizes), None if depth_motion is None else tuple(depth_motion.flatten().tolist()))
        if key not in self._cells:
            if margin not in self._slopes:
                self._slopes[margin] = textured_depth_slope(ref, margin)
            u, v = _steepest_in_cells(self._slopes[margin], count, margin)
            self._cells[key] = self._lift_patches(ref, u[:count], v[:count], sizes, depth_motion)[:2]
        return self._cells[key]

    def _prepare_patches(
        self, ref: DeviceFrame, corr, count: int, sizes: list[int], depth_motion: torch.Tensor | None = None,
    ) -> list[dict[str, torch.Tensor]]:
        """``count`` patches of each size (samples ``patch_stride`` pixels apart): verified
        keypoints first, then grid cells; none with too few usable centres."""
        margin = max(sizes) // 2 * self.cfg.patch_stride + self.cfg.normal_step + 1
        indices, taken = self._keypoint_rows(corr, count)
        parts = []
        if taken:
            table_rows, table = self._keypoint_table(ref, corr.ref_keypoints, margin, sizes, depth_motion)
            rows = table_rows[indices]
            rows = torch.from_numpy(rows[rows >= 0]).to(ref.depth.device)
            if len(rows):
                parts.append((len(rows), [{key: value.index_select(_PATCH_AXIS.get(key, 0), rows)
                                           for key, value in patches.items()} for patches in table]))
        if count > taken:
            parts.append(self._cell_patches(ref, count - taken, margin, sizes, depth_motion))
        if sum(n for n, _ in parts) < _MIN_PATCHES:
            return []
        # New dicts: a frame's patches gain their visibility tests, which the kept ones must not.
        return [{key: torch.cat([patches[i][key] for _, patches in parts], dim=_PATCH_AXIS.get(key, 0))
                 if len(parts) > 1 else parts[0][1][i][key] for key in parts[0][1][i]}
                for i in range(len(sizes))]

    def _lift_patches(self, ref: DeviceFrame, u: torch.Tensor, v: torch.Tensor, sizes: list[int],
                      depth_motion: torch.Tensor | None) -> tuple[int, list[dict[str, torch.Tensor]], torch.Tensor]:
        """Patches of each size around centres (u, v), lifted onto their depth planes: those
        with valid normals and depth that face the camera, how many, and which centres they are
        (a boolean mask). With the reference's
        ``depth_motion`` the planes and measured points, lifted in its depth camera, are moved
        into its colour camera (whose pose the reference's is), and the plane points are those
        on the colour pixels' rays. Each patch is computed on its own, so patches lifted apart
        and concatenated equal those lifted together."""
        stride = self.cfg.patch_stride
        normal, ok = depth_normals(ref, u, v, self.cfg.normal_step)
        centre_z = ref.depth[v, u]
        centre_dir = pixel_directions(ref.camera, u.float(), v.float())
        facing = -(normal * centre_dir).sum(-1) / torch.linalg.vector_norm(centre_dir, dim=-1)
        ok = ok & (centre_z > 0) & (facing > _GRAZING_COSINE)
        u, v, normal, centre_z, centre_dir = u[ok], v[ok], normal[ok], centre_z[ok], centre_dir[ok]
        plane_d = (normal * centre_dir * centre_z[:, None]).sum(-1)  # n . X = d, X the centre point
        if depth_motion is not None:  # the plane n . X = d in the colour camera: n' = R n, d' = d + n' . t
            rotation, translation = depth_motion[:3, :3], depth_motion[:3, 3]
            normal = normal @ rotation.T
            plane_d = plane_d + normal @ translation
        patches = []
        for size in sizes:
            r = (torch.arange(size, device=u.device) - size // 2) * stride
            dv, du = torch.meshgrid(r, r, indexing="ij")
            pu, pv = u[:, None] + du.reshape(-1), v[:, None] + dv.reshape(-1)  # (N, P)
            dirs = pixel_directions(ref.camera, pu.float(), pv.float())  # (N, P, 3)
            on_plane = dirs * (plane_d[:, None] / (dirs * normal[:, None]).sum(-1).clamp_max(-1e-6))[..., None]
            measured_z = ref.depth[pv, pu]
            measured = (dirs * measured_z[..., None]).permute(2, 0, 1).contiguous()  # (3, N, P)
            if depth_motion is not None:
                measured = transform_points(rotation, translation, measured)
            intensity = ref.intensity_with_gradients[0, pv, pu]
            patches.append({
                "plane_points": on_plane.permute(2, 0, 1).contiguous(),  # (3, N, P)
                "measured_points": measured,
                "measured_valid": (measured_z > 0).all(-1),
                "colour": ref.color[pv, pu],
                "intensity_centred": intensity - intensity.mean(1, keepdim=True),
                "scale": centre_z,
            })
        return len(u), patches, ok

    # ------------------------------------------------------------------- losses
    def _refresh_visibility(self, pose: np.ndarray) -> None:
        """Forget the patch depth tests once the (host) pose has moved beyond ``_VISIBILITY_REFRESH``."""
        if self._mask_pose is not None:
            moved = invert_pose(self._mask_pose) @ pose
            distance, angle = _VISIBILITY_REFRESH
            if np.linalg.norm(moved[:3, 3]) < distance and rotation_angle(moved[:3, :3]) < angle:
                return
        for patch in (*self._patches, *self._gn_patches):
            patch.pop("consistent", None)
        self._mask_pose = pose

    def losses(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        host = to_host(pose)
        self._refresh_visibility(host)
        # Where the refinement ended, its last linearisation already projected the keypoints and
        # warped the patches it shares with the losses (without a gradient to carry, they serve).
        reuse = self._linearised
        if reuse is None or pose.requires_grad or not np.array_equal(reuse.pose, host):
            reuse = Linearised(host, None, None, None)
        relative = invert_pose(pose) @ self._ref_pose  # reference camera -> current camera
        rotation, translation = relative[:3, :3], relative[:3, 3]
        out: dict[str, torch.Tensor] = {}
        if self._kp is not None:
            points, target, sigma = self._kp
            if reuse.keypoints is not None:
                pixels, z = reuse.keypoints
            else:
                moved = transform_points(rotation, translation, points)
                pixels, z = self._projection.pixels(self._projection.normalise(moved)[0]), moved[2]
            u, v = pixels
            if "kp" in self.enabled:
                # In units of each keypoint's localisation sigma, so coarse pyramid levels count less.
                distance = torch.sqrt((u - target[0]) ** 2 + (v - target[1]) ** 2 + 1e-12) / sigma
                huber = F.huber_loss(distance, torch.zeros_like(distance), delta=self.cfg.huber_px, reduction="none")
                out["kp"] = self.cfg.kp * masked_mean(huber, z > 0)
            if "feat" in self.enabled and self._dense is not None:
                predicted = self._dense.sample(pixels.T)
                out["feat"] = self.cfg.feat * masked_mean((predicted - self._dense_target).abs().mean(-1), z > 0)
        if self._patches:
            rgb_terms, depth_terms = [], []
            for patch in self._patches:
                warped = reuse.warped if patch is reuse.patch else self._project_patch(patch, rotation, translation)
                rgb_loss, depth_loss = self._patch_losses(patch, warped)
                rgb_terms.append(rgb_loss)
                depth_terms.append(depth_loss)
            if "rgb" in self.enabled:
                out["w_rgb"] = self.cfg.rgb * torch.stack(rgb_terms).mean()
            if "depth" in self.enabled:
                out["w_depth"] = self.cfg.depth * torch.stack(depth_terms).mean()
        return out

    def _project_patch(self, patch, rotation, translation):
        """A patch warped into the current frame at the relative pose: plane points there, their
        pixels, the depth measured there, the patch's own moved depths, and per-patch visibility.

        Visible: inside the image, on valid depth, and every pixel's depth agrees with what the
        current frame measures there (a patch straddling an occluding edge is dropped). The depth
        tests are decided at one pose and kept while the pose stays near it (see
        _refresh_visibility), so the losses are smooth functions of the pose between refreshes.
        The depth side (what is measured, and the moved points it is compared with) is in the
        depth camera when the depth image was taken apart from the colour image.
        """
        frame, projection = self._frame, self._projection
        moved_plane = transform_points(rotation, translation, patch["plane_points"])
        normalised, inverse_z = projection.normalise(moved_plane)  # (2, N, P), (N, P)
        grid = projection.grid(normalised)
        shape = inverse_z.shape
        inside = ((grid.abs() <= 1).all(-1).reshape(shape) & (moved_plane[2] > 0.05)).all(-1)
        moved_measured = transform_points(rotation, translation, patch["measured_points"])
        depth_grid = grid
        if self._depth_from_colour is not None or self._reference_depth_apart:
            # The measured points left the colour pixels' rays (the reference's depth camera was
            # elsewhere): each is compared with the depth at its own pixel in the depth camera.
            if self._depth_from_colour is not None:
                to_depth = self._depth_from_colour
                moved_measured = transform_points(to_depth[:3, :3], to_depth[:3, 3], moved_measured)
            depth_grid = projection.grid(projection.normalise(moved_measured)[0])
        # Depth, validity (a blend with a missing pixel is no measurement) and depth slopes.
        seen_depth, seen_valid, seen_du, seen_dv = sample_planes(frame.depth_with_gradients, depth_grid, shape)
        if "consistent" not in patch:
            moved_z = moved_measured[2]
            agree = ((moved_z - seen_depth).abs() < self.cfg.occlusion_threshold * moved_z.abs()).all(-1)
            patch["consistent"] = (agree & patch["measured_valid"] & (seen_valid > 0.999).all(-1)).detach()
        visible = inside.detach() & patch["consistent"]
        return WarpedPatch(normalised, inverse_z, grid, seen_depth, seen_du, seen_dv, moved_measured, visible)

    def _patch_losses(self, patch, warped: WarpedPatch) -> tuple[torch.Tensor, torch.Tensor]:
        scale = patch["scale"][:, None]
        # A channel-first view of the (H, W, 3) colour: sampling it costs far less than a copy.
        colour = sample_planes(self._frame.color.permute(2, 0, 1), warped.grid, warped.inverse_z.shape).movedim(0, -1)
        rgb = masked_mean(patch_dissimilarity(patch["colour"], colour, self.cfg.ssim_alpha), warped.visible)
        depth = patch_dissimilarity(
            (warped.moved_measured[2] / scale)[..., None], (warped.seen_depth / scale)[..., None],
            self.cfg.ssim_alpha, _DEPTH_C1, _DEPTH_C2,
        )
        return rgb, masked_mean(depth, warped.visible)

    # --------------------------------------------------- Gauss-Newton residuals
    def linearise(self, pose: torch.Tensor, jacobian: bool = True) -> Linearisation | None:
        """The warping losses' residuals at ``pose``: keypoint reprojection (pixels), colour of
        the plane-warped patches less each patch's mean (SSIM is blind to a brightness offset,
        and so is this), and the patches' moved depth against the depth measured where they land;
        with ``jacobian``, their derivatives in the pose too."""
        if not self._ready:
            return None
        host = to_host(pose)
        self._refresh_visibility(host)
        relative = to_tensor(invert_pose(host) @ self._ref_host, pose)  # no gradient needed: on the host
        rotation, translation = relative[:3, :3], relative[:3, 3]
        projection = self._projection
        parts, keypoints, warped = [], None, None
        if self._kp is not None and "kp" in self.enabled:
            points, target, _ = self._kp
            moved = transform_points(rotation, translation, points)
            normalised, inverse_z = projection.normalise(moved)
            pixels, z = keypoints = projection.pixels(normalised), moved[2]
            scale = self._kp_row_scale
            rows = None
            if jacobian:  # d u / d xi and d v / d xi: the image Jacobian of unit slopes (1, 0) and (0, 1)
                unit = image_jacobian(projection, normalised, inverse_z, self._unit_slopes[0], self._unit_slopes[1])
                rows = (unit / scale).reshape(6, -1)
            # Rows: every keypoint's u residual, then every v residual (as the Jacobian's (6, 2, M)).
            mask = z > 0
            parts.append(Linearisation(((pixels - target) / scale).reshape(-1), rows, self.cfg.gn_huber,
                                       torch.cat([mask, mask])))
        rgb, depth = "rgb" in self.enabled, "depth" in self.enabled
        for patch in self._gn_patches:
            warped = self._project_patch(patch, rotation, translation)
            shape = warped.inverse_z.shape
            visible = warped.visible[:, None].expand(shape).reshape(-1)
            jacobians = None
            if rgb:
                grey, grey_du, grey_dv = sample_planes(self._frame.intensity_with_gradients, warped.grid, shape)
            if jacobian:  # one image Jacobian call for the grey-level and the depth slopes
                slopes = [(grey_du, grey_dv)] if rgb else []
                slopes += [(warped.seen_du, warped.seen_dv)] if depth else []
                jacobians = image_jacobian(projection, warped.normalised, warped.inverse_z,
                                           *map(torch.stack, zip(*slopes)))
            if rgb:
                residual = grey - grey.mean(1, keepdim=True) - patch["intensity_centred"]
                sigma = self.cfg.gn_sigma_rgb
                rows = None
                if jacobians is not None:
                    grey_rows = jacobians[:, 0]  # (6, N, P)
                    rows = (grey_rows - grey_rows.mean(2, keepdim=True)).reshape(6, -1) / sigma
                parts.append(Linearisation(residual.reshape(-1) / sigma, rows, self.cfg.gn_huber, visible))
            if depth:
                moved = warped.moved_measured
                scale = patch["scale"][:, None] * self.cfg.gn_sigma_depth
                residual = (moved[2] - warped.seen_depth) / scale
                rows = None
                if jacobians is not None:
                    rows = ((depth_jacobian(moved) - jacobians[:, -1]) / scale).reshape(6, -1)
                parts.append(Linearisation(residual.reshape(-1), rows, self.cfg.gn_huber, visible))
        self._linearised = Linearised(host, keypoints, self._gn_patches[-1] if warped is not None else None, warped)
        return Linearisation.concatenate(parts)
