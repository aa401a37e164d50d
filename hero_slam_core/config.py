"""Typed configuration: nested dataclasses filled from YAML files.

A run's configuration is a stack of YAML files (the dataset's file, the optional ``cpu``
profile, the user's ``--config`` files), merged key by key in that order and then checked
against the dataclasses below. Unknown or ill-typed keys are errors that name the key and
the file, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError


def shipped_config_dir() -> Path:
    """Folder of the shipped YAML files: the checkout's ``config/`` or the installed share copy.

    Installed, this module is ``<prefix>/lib/pythonX.Y/site-packages/hero_slam_core/config.py``
    and the copy is ``<prefix>/share/hero_slam_ros/config``: the prefix is a venv for pip and
    ``install/hero_slam_ros`` for colcon (which is not ``sys.prefix``).
    """
    here = Path(__file__).resolve()
    checkout = here.parent.parent / "config"
    if checkout.is_dir():
        return checkout
    installed = here.parents[4] / "share" / "hero_slam_ros" / "config"
    return installed if installed.is_dir() else Path(sys.prefix) / "share" / "hero_slam_ros" / "config"


@dataclass
class FieldConfig:
    """Neural field: hash grid + OneBlob encodings and the two decoders (REFERENCE 1)."""

    n_levels: int = 16
    features_per_level: int = 2
    log2_hashmap_size: int = 16
    base_resolution: int = 16
    finest_voxel: float = 0.02  # metres; finest grid resolution = bound extent / finest_voxel
    oneblob_bins: int = 16
    hidden_dim: int = 32
    geo_feat_dim: int = 15
    n_layers: int = 2  # linear layers per decoder


@dataclass
class RenderConfig:
    """Ray sampling and SDF-to-weight conversion."""

    near: float = 0.0
    far: float = 5.0
    n_uniform: int = 64
    n_near_surface: int = 21
    near_surface_range: float = 0.25  # metres either side of the measured depth
    truncation: float = 0.05  # metres
    perturb: bool = True  # jitter uniform samples inside their bins while optimising


@dataclass
class LossWeights:
    """Weights of the rendering losses (Co-SLAM defaults for TUM)."""

    rgb: float = 1.0
    depth: float = 0.1
    sdf: float = 5000.0
    free_space: float = 10.0
    smooth: float = 1e-8


@dataclass
class TrackingConfig:
    """Pose optimisation of each frame: which losses (profile) and how."""

    # hybrid: rendering + warping losses (the paper); feature_metric: warping losses only, no
    # field (live CPU tracking); rendering: Co-SLAM's rendering losses only (the baseline).
    profile: str = "hybrid"
    iterations: int = 10
    n_pixels: int = 1024
    border: int = 20  # pixels ignored at each image edge
    lr_rotation: float = 0.01
    lr_translation: float = 0.01
    constant_velocity: bool = True
    # Compare each depth image at the pose the camera had when the depth was taken (its offset
    # from the colour image, at the last tracked velocity), not at the colour image's pose.
    depth_time_compensation: bool = True
    keep_best: bool = True  # return the lowest-loss pose rather than the last one
    # Tracking quality: loss relative to the running median of accepted frames.
    weak_loss_ratio: float = 3.0
    lost_loss_ratio: float = 10.0
    # Depth-validity share of the sampled pixels below which a frame is at best "weak".
    min_valid_fraction: float = 0.2
    # Feature evidence (profiles with warping losses): verified inliers below which a frame is
    # weak; without any verified pose a feature_metric frame is lost when its loss is high.
    weak_inliers: int = 30
    # Verified inliers crowded into one spot of the image let PnP trade translation for rotation:
    # a frame whose inliers spread less than this share of an evenly covered image's spread
    # (sqrt of the determinant of their pixel covariance, against width * height / 12) is at
    # best weak, so the newest frames and keyframes are tried. 0.025 at 640x480 is a cluster
    # about 25 pixels across; measured wrong poses had 0.013-0.014, right ones 0.038 and up.
    min_inlier_spread: float = 0.025
    # Relocalisation after a lost frame: recent keyframes tried, inliers a match needs.
    relocalisation_keyframes: int = 10
    relocalisation_min_inliers: int = 30
    # Frame-to-keyframe tracking (profiles with features): the warping reference stays while a
    # frame keeps at least this share of the verified matches the reference's first tracked
    # frame had; then the newest frame that still had that share becomes the reference. Drift
    # accumulates only when the reference changes. 1 = always the newest frame (frame to frame).
    reference_keep_inliers: float = 0.7
    # Levenberg-Marquardt steps on the warping residuals before the loss iterations (0 = none);
    # see tracking/gauss_newton.py.
    gauss_newton_iterations: int = 4
    # A tracked pose that moved faster than this from the last trusted one (over the frames'
    # stamps, at least a 30-Hz frame's time) is wrong matches that verified, not motion: the
    # frame is lost and keeps the previous pose. 0 = no limit. Hand-held cameras stay under
    # 2 m/s and 300 deg/s.
    max_speed_m_s: float = 10.0
    max_turn_deg_s: float = 720.0


@dataclass
class FeatureConfig:
    """Keypoint front-end and the geometric verification of its matches."""

    front_end: str = "orb"  # orb | superpoint_lightglue
    max_keypoints: int = 1000
    # ORB (OpenCV) settings.
    orb_levels: int = 8
    orb_scale_factor: float = 1.2
    orb_fast_threshold: int = 20
    ratio_test: float = 0.8  # Lowe ratio for ORB's mutual nearest neighbours
    dense_stride: int = 2  # pixels per cell of ORB's dense (normalised patch) descriptors
    # SuperPoint + LightGlue: published weight files (see README "Learned features").
    superpoint_weights: str = ""
    lightglue_weights: str = ""
    nms_radius: int = 4
    detection_threshold: float = 0.005
    match_threshold: float = 0.1
    # RANSAC PnP verification.
    ransac_threshold_px: float = 3.0
    ransac_iterations: int = 200
    min_inliers: int = 15  # fewer verified inliers: no feature-based pose for this frame
    # A frame about to be lost (no verified pose against the reference or a keyframe) is matched
    # once more to the newest tracked frame, with denser ORB detections in both: a motion-blurred
    # image keeps few corners above the usual FAST threshold. 0 = no retry (learned front-ends
    # never retry: their detector has no such threshold to relax).
    retry_max_keypoints: int = 2000
    retry_orb_fast_threshold: int = 10


WARPING_LOSSES = ("rgb", "depth", "kp", "feat")


@dataclass
class WarpingConfig:
    """HERO's feature-metric warping losses between the reference frame and the current one."""

    losses: list[str] = dataclasses.field(default_factory=lambda: list(WARPING_LOSSES))
    rgb: float = 1.0  # L_w_rgb: SSIM of homography-warped colour patches
    depth: float = 1.0  # L_w_depth: SSIM of warped depth patches (depth relative to the patch)
    kp: float = 1.0e-2  # L_fp: keypoint reprojection (Huber of the pixel distance)
    feat: float = 1.0  # L_fd: dense-descriptor consistency (L1)
    patch_sizes: list[int] = dataclasses.field(default_factory=lambda: [3])
    # Pixels between neighbouring samples of every patch (the losses' and the refinement's): a
    # 3x3 patch at stride 3 samples 9 pixels spread over 7x7, a wider plane for the same cost.
    patch_stride: int = 1
    # Gaussian sigma (pixels) of a low-pass on the grey level before its slopes and samples are
    # taken: samples ``patch_stride`` pixels apart alias finer texture (0 = none).
    grey_blur_px: float = 0.0
    n_patches: int = 512  # centres: verified keypoints first, then the steepest pixel of each grid cell
    # At most this many of each patch set's centres are verified keypoints (evenly taken from
    # their list; None: no limit). Keypoints crowd into the most textured corners; the grid
    # cells spread the rest of the budget over the image.
    max_keypoint_patches: int | None = None
    ssim_alpha: float = 0.85  # 1 = pure SSIM, below adds an L1 share (see losses.patch_dissimilarity)
    huber_px: float = 2.0
    occlusion_threshold: float = 0.05  # relative depth disagreement that marks a patch occluded
    normal_step: int = 2  # pixels between the depth samples a normal is estimated from
    # Levenberg-Marquardt refinement (tracking.gauss_newton_iterations): its own patch set,
    # chosen like the losses' (more residuals make a more precise pose, at a cost linear in their
    # number; the losses only score the result), the noise sigma that scales each residual
    # family (grey level 0-1 after removing each patch's mean; depth relative to the patch's
    # depth; keypoints in pixels at their pyramid level) and a Huber threshold.
    gn_patches: int = 384
    gn_patch_size: int = 5
    gn_sigma_rgb: float = 0.01
    gn_sigma_depth: float = 0.01
    gn_sigma_kp_px: float = 1.0
    gn_huber: float = 2.0


@dataclass
class KeyframeConfig:
    """Keyframe database: which frames become keyframes and what they keep."""

    every: int = 5
    pixel_fraction: float = 0.05
    max_keyframes: int = 400  # memory bound; thinning keeps the first and spreads the rest


@dataclass
class MappingConfig:
    """Global bundle adjustment of field and keyframe poses."""

    map_every: int = 5
    iterations: int = 20
    first_frame_iterations: int = 1000
    n_rays: int = 2048
    current_frame_rays: int = 256  # extra rays from the newest frame each iteration
    lr_field: float = 0.01
    lr_rotation: float = 0.001
    lr_translation: float = 0.001
    optimise_poses: bool = True
    pose_accumulation: int = 5  # iterations over which keyframe-pose gradients accumulate
    smooth_points: int = 64  # lattice points per smoothness term
    smooth_voxel: float = 0.04  # metres between lattice points
    background: bool = False  # run bundle adjustment in a worker thread


@dataclass
class SceneConfig:
    """Scene bounds used to normalise points into the grid."""

    # [[xmin, xmax], [ymin, ymax], [zmin, zmax]] in world metres; empty = estimate.
    bounds: list[list[float]] = dataclasses.field(default_factory=list)
    bounds_margin: float = 0.5  # metres added around estimated bounds
    bounds_from_frames: int = 1  # frames whose depth estimates the bounds


@dataclass
class OutputConfig:
    """What a run writes at the end."""

    mesh_voxel: float = 0.03  # metres, marching-cubes grid spacing
    cloud_points: int = 200_000  # maximum points in cloud.ply


@dataclass
class SlamConfig:
    """Everything a :class:`~hero_slam_core.slam.Slam` needs."""

    device: str = "auto"  # auto | cpu | cuda | cuda:N
    seed: int = 0
    threads: int = 0  # torch intra-op threads; 0 = torch default
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    loss: LossWeights = dataclasses.field(default_factory=LossWeights)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    features: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    warping: WarpingConfig = dataclasses.field(default_factory=WarpingConfig)
    keyframes: KeyframeConfig = dataclasses.field(default_factory=KeyframeConfig)
    mapping: MappingConfig = dataclasses.field(default_factory=MappingConfig)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)


def config_path(name: str) -> Path:
    """Path of a shipped configuration file by short name (``tum``, ``cpu``...)."""
    folder = shipped_config_dir()
    path = folder / f"{name}.yaml"
    if not path.is_file():
        shipped = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"no shipped configuration '{name}' (have: {', '.join(shipped)})")
    return path


def read_yaml(path: Path) -> dict[str, Any]:
    """Read one YAML mapping, with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"configuration file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; mappings merge key by key, anything else is replaced."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(paths: list[Path] | tuple[Path, ...], overrides: dict[str, Any] | None = None) -> SlamConfig:
    """Merge YAML files (later wins), apply ``overrides`` and build a checked SlamConfig."""
    data: dict[str, Any] = {}
    sources = []
    for path in paths:
        data = merge(data, read_yaml(path))
        sources.append(str(path))
    if overrides:
        data = merge(data, overrides)
    where = ", ".join(sources) if sources else "defaults"
    config = from_dict(SlamConfig, data, where=where)
    check_choices(config, where)
    return config


TRACKING_PROFILES = ("hybrid", "feature_metric", "rendering")
FRONT_ENDS = ("orb", "superpoint_lightglue")


def uses_field(tracking: TrackingConfig) -> bool:
    """Whether a Slam tracking with this profile builds the neural field (and maps into it):
    every profile but feature_metric, whose tracker then has no field to fall back on."""
    return tracking.profile != "feature_metric"


def check_choices(config: SlamConfig, where: str = "config") -> None:
    """Values that are well-typed but not among the allowed choices are errors too."""
    if config.tracking.profile not in TRACKING_PROFILES:
        raise ConfigError(
            f"{where}: tracking.profile '{config.tracking.profile}' unknown (choose {', '.join(TRACKING_PROFILES)})"
        )
    if config.features.front_end not in FRONT_ENDS:
        raise ConfigError(f"{where}: features.front_end '{config.features.front_end}' unknown (choose {', '.join(FRONT_ENDS)})")
    unknown = [name for name in config.warping.losses if name not in WARPING_LOSSES]
    if unknown:
        raise ConfigError(f"{where}: warping.losses {unknown} unknown (choose from {', '.join(WARPING_LOSSES)})")
    bad = [size for size in config.warping.patch_sizes if size < 3 or size % 2 == 0]
    if bad or not config.warping.patch_sizes:
        raise ConfigError(f"{where}: warping.patch_sizes must be odd sizes >= 3, got {config.warping.patch_sizes}")
    if config.warping.gn_patch_size < 3 or config.warping.gn_patch_size % 2 == 0:
        raise ConfigError(f"{where}: warping.gn_patch_size must be an odd size >= 3, got {config.warping.gn_patch_size}")
    w, t, f = config.warping, config.tracking, config.features
    rules = [  # (key, value, holds, what it must be)
        ("warping.max_keypoint_patches", w.max_keypoint_patches,
         w.max_keypoint_patches is None or w.max_keypoint_patches >= 0, ">= 0 (or null: no limit)"),
        ("warping.patch_stride", w.patch_stride, w.patch_stride >= 1, ">= 1 pixel"),
        ("warping.grey_blur_px", w.grey_blur_px, 0 <= w.grey_blur_px <= 10, "in [0, 10] pixels (0 = no blur)"),
        ("warping.n_patches and warping.gn_patches", f"{w.n_patches} and {w.gn_patches}",
         w.gn_patches >= 1 and w.n_patches >= 1, ">= 1"),
        ("features.retry_max_keypoints", f.retry_max_keypoints, f.retry_max_keypoints >= 0, ">= 0 (0 = no retry)"),
        ("features.retry_orb_fast_threshold", f.retry_orb_fast_threshold, 1 <= f.retry_orb_fast_threshold <= 255,
         "in [1, 255] (a FAST grey-level difference)"),
        ("tracking.gauss_newton_iterations", t.gauss_newton_iterations, t.gauss_newton_iterations >= 0, ">= 0"),
        *((f"tracking.{key}", getattr(t, key), getattr(t, key) >= 0, ">= 0 (0 = no limit)")
          for key in ("max_speed_m_s", "max_turn_deg_s")),
        ("tracking.min_inlier_spread", t.min_inlier_spread, 0 <= t.min_inlier_spread <= 1,
         "in [0, 1] (a share of an evenly covered image's spread; 0 = off)"),
        ("tracking.reference_keep_inliers", t.reference_keep_inliers, 0 < t.reference_keep_inliers <= 1,
         "in (0, 1] (1 = frame to frame)"),
        *((f"warping.{key}", getattr(w, key), getattr(w, key) > 0, "> 0")
          for key in ("gn_sigma_rgb", "gn_sigma_depth", "gn_sigma_kp_px", "gn_huber")),
    ]
    for key, value, holds, rule in rules:
        if not holds:
            raise ConfigError(f"{where}: {key} must be {rule}, got {value}")


def from_dict(cls: type, data: dict[str, Any], where: str = "config", prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or 'top level'}' must be a mapping")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"{where}: unknown key '{prefix}{key}' (known keys here: {known})")
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _check_value(hints[key], value, where, f"{prefix}{key}")
    return cls(**kwargs)


def _check_value(hint: Any, value: Any, where: str, key: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where, prefix=f"{key}.")
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(hint):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _check_value(option, value, where, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[-1])
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: '{key}' must be a list, got {value!r}")
        (item_hint,) = typing.get_args(hint)
        return [_check_value(item_hint, v, where, f"{key}[{i}]") for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: '{key}' must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: '{key}' must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: '{key}' must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: '{key}' must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} for '{key}'")


def to_dict(config: Any) -> dict[str, Any]:
    """Plain-dict form of a config, for metrics.json and logs."""
    return dataclasses.asdict(config)
