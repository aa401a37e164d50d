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

import torch
import torch.nn.functional as F

from ..config import WarpingConfig
from ..frames import DeviceFrame
from ..geometry import invert_pose, pixel_directions, project
from ..losses import masked_mean, patch_dissimilarity
from .gauss_newton import Linearisation, point_jacobian, projection_jacobian
from .terms import TrackingContext, TrackingTerm

_MIN_KEYPOINTS = 6
_MIN_PATCHES = 8
_VISIBILITY_REFRESH = (0.01, 0.0087)  # metres, radians (0.5 degrees) of pose change
_GRAZING_COSINE = 0.15  # patches seen this obliquely in the reference have unreliable normals
# SSIM constants for depth relative to the patch centre: 1 % structure is ignored, since depth
# noise (~0.3 % of depth) has no structure worth matching; the mean (plane offset) is what counts.
_DEPTH_C1, _DEPTH_C2 = 1e-4, 1e-4


def sample_image(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of an (H, W, C) image at pixel positions (any shape) -> (..., C).

    Sampling a channel-first view costs far less than copying the image channel-first.
    """
    h, w, c = image.shape
    grid = torch.stack([u / (w - 1) * 2 - 1, v / (h - 1) * 2 - 1], dim=-1).reshape(1, 1, -1, 2)
    out = F.grid_sample(image.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0].T.reshape(*u.shape, c)


def _bilinear_corners(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """The four neighbours (..., C) of an (H, W, C) image around each position and the fractions."""
    h, w = image.shape[:2]
    u = u.clamp(0, w - 1)
    v = v.clamp(0, h - 1)
    u0 = u.detach().floor().clamp(max=w - 2).long()
    v0 = v.detach().floor().clamp(max=h - 2).long()
    corners = image[v0, u0], image[v0, u0 + 1], image[v0 + 1, u0], image[v0 + 1, u0 + 1]
    return corners, (u - u0)[..., None], (v - v0)[..., None]


def sample_depth(depth: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear depth at pixel positions and whether all four neighbours have depth (a blend
    with a missing pixel is no measurement); differentiable in ``u``, ``v``."""
    (d00, d01, d10, d11), fu, fv = _bilinear_corners(depth[..., None], u, v)
    value = (d00 * (1 - fu) + d01 * fu) * (1 - fv) + (d10 * (1 - fu) + d11 * fu) * fv
    valid = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    return value[..., 0], valid[..., 0]


def sample_with_gradient(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """Bilinear values of an (H, W, C) image at positions (...) and their derivatives in u and
    v, each (..., C): what a Gauss-Newton step linearises the warped image with."""
    (i00, i01, i10, i11), fu, fv = _bilinear_corners(image, u, v)
    value = (i00 * (1 - fu) + i01 * fu) * (1 - fv) + (i10 * (1 - fu) + i11 * fu) * fv
    d_u = (i01 - i00) * (1 - fv) + (i11 - i10) * fv
    d_v = (i10 - i00) * (1 - fu) + (i11 - i01) * fu
    return value, d_u, d_v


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


class WarpingTerm(TrackingTerm):
    """The enabled warping losses, each weighted as configured."""

    name = "warping"

    def __init__(self, cfg: WarpingConfig, generator: torch.Generator):
        self.cfg = cfg
        self.generator = generator
        self.enabled = set(cfg.losses)
        self._ready = False

    # ----------------------------------------------------------------- prepare
    def prepare(self, frame: DeviceFrame, context: TrackingContext) -> bool:
        self._ready = False
        self._mask_pose = None
        ref, corr = context.reference, context.correspondences
        if ref is None or context.reference_pose is None or not self.enabled:
            return False
        device = frame.depth.device
        self._frame = frame
        self._ref_pose = context.reference_pose
        have_keypoints = corr is not None and corr.verified and corr.n_inliers >= _MIN_KEYPOINTS
        self._kp = None
        if have_keypoints and self.enabled & {"kp", "feat"}:
            inliers = torch.from_numpy(corr.inliers).to(device)
            self._kp = (
                torch.from_numpy(corr.ref_points).to(device)[inliers],
                torch.from_numpy(corr.cur_pixels).to(device)[inliers],
                torch.from_numpy(corr.cur_sigmas).to(device)[inliers],
            )
            dense = context.features.dense if context.features is not None else None
            self._dense = dense
            self._dense_target = dense.sample(self._kp[1]) if dense is not None else None
        self._patches = self._prepare_patches(ref, corr if have_keypoints else None) if self.enabled & {"rgb", "depth"} else []
        self._ready = self._kp is not None or bool(self._patches)
        return self._ready

    def _patch_centres(self, ref: DeviceFrame, corr) -> tuple[torch.Tensor, torch.Tensor]:
        """Verified keypoints first (textured and matched), then random pixels with depth."""
        h, w = ref.depth.shape
        margin = max(self.cfg.patch_sizes) // 2 + self.cfg.normal_step + 1
        device = ref.depth.device
        us, vs = [], []
        if corr is not None:
            px = torch.from_numpy(corr.ref_pixels[corr.inliers]).to(device).round().long()
            us.append(px[:, 0])
            vs.append(px[:, 1])
        n_random = max(0, self.cfg.n_patches - sum(len(u) for u in us))
        if n_random:
            u = torch.randint(margin, w - margin, (n_random,), generator=self.generator).to(device)
            v = torch.randint(margin, h - margin, (n_random,), generator=self.generator).to(device)
            us.append(u)
            vs.append(v)
        u, v = torch.cat(us)[: self.cfg.n_patches], torch.cat(vs)[: self.cfg.n_patches]
        inside = (u >= margin) & (u < w - margin) & (v >= margin) & (v < h - margin)
        return u[inside], v[inside]

    def _prepare_patches(self, ref: DeviceFrame, corr) -> list[dict[str, torch.Tensor]]:
        u, v = self._patch_centres(ref, corr)
        normal, ok = depth_normals(ref, u, v, self.cfg.normal_step)
        centre_z = ref.depth[v, u]
        centre_dir = pixel_directions(ref.camera, u.float(), v.float())
        facing = -(normal * centre_dir).sum(-1) / torch.linalg.vector_norm(centre_dir, dim=-1)
        ok = ok & (centre_z > 0) & (facing > _GRAZING_COSINE)
        u, v, normal, centre_z, centre_dir = u[ok], v[ok], normal[ok], centre_z[ok], centre_dir[ok]
        if len(u) < _MIN_PATCHES:
            return []
        plane_d = (normal * centre_dir * centre_z[:, None]).sum(-1)  # n . X = d, X the centre point
        patches = []
        for size in self.cfg.patch_sizes:
            r = torch.arange(size, device=u.device) - size // 2
            dv, du = torch.meshgrid(r, r, indexing="ij")
            pu, pv = u[:, None] + du.reshape(-1), v[:, None] + dv.reshape(-1)  # (N, P)
            dirs = pixel_directions(ref.camera, pu.float(), pv.float())  # (N, P, 3)
            on_plane = dirs * (plane_d[:, None] / (dirs * normal[:, None]).sum(-1).clamp_max(-1e-6))[..., None]
            measured_z = ref.depth[pv, pu]
            patches.append({
                "plane_points": on_plane,
                "measured_points": dirs * measured_z[..., None],
                "measured_valid": (measured_z > 0).all(-1),
                "colour": ref.color[pv, pu],
                "scale": centre_z,
            })
        return patches

    # ------------------------------------------------------------------- losses
    def _refresh_visibility(self, pose: torch.Tensor) -> None:
        """Forget the patch depth tests once the pose has moved beyond ``_VISIBILITY_REFRESH``."""
        pose = pose.detach()
        if self._mask_pose is not None:
            moved = invert_pose(self._mask_pose) @ pose
            angle = torch.arccos(((moved[0, 0] + moved[1, 1] + moved[2, 2] - 1) / 2).clamp(-1, 1))
            if float(torch.linalg.vector_norm(moved[:3, 3])) < _VISIBILITY_REFRESH[0] and float(angle) < _VISIBILITY_REFRESH[1]:
                return
        for patch in self._patches:
            patch.pop("consistent", None)
        self._mask_pose = pose

    def losses(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        self._refresh_visibility(pose)
        relative = invert_pose(pose) @ self._ref_pose  # reference camera -> current camera
        rotation, translation = relative[:3, :3], relative[:3, 3]
        out: dict[str, torch.Tensor] = {}
        if self._kp is not None:
            points, target, sigma = self._kp
            u, v, z = project(self._frame.camera, points @ rotation.T + translation)
            if "kp" in self.enabled:
                # In units of each keypoint's localisation sigma, so coarse pyramid levels count less.
                distance = torch.sqrt((u - target[:, 0]) ** 2 + (v - target[:, 1]) ** 2 + 1e-12) / sigma
                huber = F.huber_loss(distance, torch.zeros_like(distance), delta=self.cfg.huber_px, reduction="none")
                out["kp"] = self.cfg.kp * masked_mean(huber, z > 0)
            if "feat" in self.enabled and self._dense is not None:
                predicted = self._dense.sample(torch.stack([u, v], dim=-1))
                out["feat"] = self.cfg.feat * masked_mean((predicted - self._dense_target).abs().mean(-1), z > 0)
        if self._patches:
            rgb_terms, depth_terms = [], []
            for patch in self._patches:
                rgb_loss, depth_loss = self._patch_losses(patch, rotation, translation)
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
        """
        frame = self._frame
        h, w = frame.depth.shape
        moved_plane = patch["plane_points"] @ rotation.T + translation
        u, v, z = project(frame.camera, moved_plane)  # (N, P)
        inside = ((u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z > 0.05)).all(-1)
        seen_depth, seen_valid = sample_depth(frame.depth, u, v)
        moved_measured = patch["measured_points"] @ rotation.T + translation
        if "consistent" not in patch:
            moved_z = moved_measured[..., 2]
            agree = ((moved_z - seen_depth).abs() < self.cfg.occlusion_threshold * moved_z.abs()).all(-1)
            patch["consistent"] = (agree & patch["measured_valid"] & seen_valid.all(-1)).detach()
        visible = inside.detach() & patch["consistent"]
        return moved_plane, u, v, seen_depth, moved_measured, visible

    def _patch_losses(self, patch, rotation, translation) -> tuple[torch.Tensor, torch.Tensor]:
        _, u, v, seen_depth, moved_measured, visible = self._project_patch(patch, rotation, translation)
        scale = patch["scale"][:, None]
        colour = sample_image(self._frame.color, u, v)
        rgb = masked_mean(patch_dissimilarity(patch["colour"], colour, self.cfg.ssim_alpha), visible)
        depth = patch_dissimilarity(
            (moved_measured[..., 2] / scale)[..., None], (seen_depth / scale)[..., None], self.cfg.ssim_alpha,
            _DEPTH_C1, _DEPTH_C2,
        )
        return rgb, masked_mean(depth, visible)

    # --------------------------------------------------- Gauss-Newton residuals
    def linearise(self, pose: torch.Tensor) -> Linearisation | None:
        """The warping losses' residuals at ``pose``: keypoint reprojection (pixels), colour of
        the plane-warped patches less each patch's mean (SSIM is blind to a brightness offset,
        and so is this), and the patches' moved depth against the depth measured where they land."""
        if not self._ready:
            return None
        self._refresh_visibility(pose)
        relative = invert_pose(pose) @ self._ref_pose
        rotation, translation = relative[:3, :3], relative[:3, 3]
        camera = self._frame.camera
        parts = []
        if self._kp is not None and "kp" in self.enabled:
            points, target, sigma = self._kp
            moved = points @ rotation.T + translation
            u, v, z = project(camera, moved)
            d_u, d_v = projection_jacobian(camera.fx, camera.fy, moved)
            moves = point_jacobian(moved)
            scale = (sigma * self.cfg.gn_sigma_kp_px)[:, None]
            ahead = z > 0
            parts.append(Linearisation(
                torch.cat([((u - target[:, 0]) / scale[:, 0])[ahead], ((v - target[:, 1]) / scale[:, 0])[ahead]]),
                torch.cat([((d_u[:, None] @ moves)[:, 0] / scale)[ahead], ((d_v[:, None] @ moves)[:, 0] / scale)[ahead]]),
                self.cfg.gn_huber,
            ))
        for patch in self._patches if self.enabled & {"rgb", "depth"} else ():
            moved_plane, u, v, _, moved_measured, visible = self._project_patch(patch, rotation, translation)
            if not visible.any():
                continue
            d_u, d_v = projection_jacobian(camera.fx, camera.fy, moved_plane[visible])
            moves = point_jacobian(moved_plane[visible])  # (N, P, 3, 6)
            pixel_u, pixel_v = (d_u[..., None, :] @ moves)[..., 0, :], (d_v[..., None, :] @ moves)[..., 0, :]  # (N, P, 6)
            u, v = u[visible], v[visible]
            if "rgb" in self.enabled:
                colour, g_u, g_v = sample_with_gradient(self._frame.color, u, v)  # (N, P, C)
                reference = patch["colour"][visible]
                residual = (colour - colour.mean(1, keepdim=True)) - (reference - reference.mean(1, keepdim=True))
                jacobian = g_u[..., None] * pixel_u[..., None, :] + g_v[..., None] * pixel_v[..., None, :]
                jacobian = jacobian - jacobian.mean(1, keepdim=True)
                parts.append(Linearisation(
                    residual.reshape(-1) / self.cfg.gn_sigma_rgb, jacobian.reshape(-1, 6) / self.cfg.gn_sigma_rgb,
                    self.cfg.gn_huber,
                ))
            if "depth" in self.enabled:
                seen, g_u, g_v = sample_with_gradient(self._frame.depth[..., None], u, v)
                scale = patch["scale"][visible][:, None] * self.cfg.gn_sigma_depth
                moved_z_jacobian = point_jacobian(moved_measured[visible])[..., 2, :]
                residual = (moved_measured[visible][..., 2] - seen[..., 0]) / scale
                jacobian = (moved_z_jacobian - g_u * pixel_u - g_v * pixel_v) / scale[..., None]
                parts.append(Linearisation(residual.reshape(-1), jacobian.reshape(-1, 6), self.cfg.gn_huber))
        return Linearisation.concatenate(parts)
