"""Feature association for tracking: match the current frame to a posed view, verify, relocalise.

Features are detected once per frame; the same detections serve the match to the reference
(a recent well-tracked frame), the feature-based candidate pose, the warping losses and, when
a frame is weak or lost, the search over the newest frames and recent keyframes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import torch

from ..config import FeatureConfig
from ..features.base import FrameFeatures, FrontEnd
from ..features.verification import Correspondences, keypoint_depths, verify_matches
from ..frames import DeviceFrame
from .tracker import offset_motion


@dataclass
class PosedView:
    """A tracked frame kept as a reference: images, features, depth for lifting, and pose."""

    frame: DeviceFrame
    features: FrameFeatures
    depth: np.ndarray  # (H, W) metres, host copy for keypoint lifting
    pose: torch.Tensor  # (4, 4) camera-to-world
    # How the camera arrived (the pose before, seconds before), when its depth image was taken
    # apart from the colour one and the tracker compensates for it.
    arrival: tuple[torch.Tensor, float] | None = None

    @property
    def frame_id(self) -> int:
        return self.frame.index

    @cached_property
    def keypoint_depths(self) -> np.ndarray:
        """Depth at each of its keypoints (0: none usable), for lifting its matches."""
        return keypoint_depths(self.features.keypoints, self.depth)

    @cached_property
    def usable_keypoints(self) -> np.ndarray:
        """Indices of its keypoints with a usable depth: the only ones a match can be verified from."""
        return np.flatnonzero(self.keypoint_depths > 0)

    @cached_property
    def depth_motion(self) -> torch.Tensor | None:
        """T_colour^-1 T_depth at the arrival velocity, worked out when the view is first used as
        a reference (most tracked frames never are)."""
        if self.arrival is None:
            return None
        return offset_motion(self.pose, self.arrival[0], self.arrival[1], self.frame.depth_offset)


@dataclass
class Association:
    """The current frame's correspondences to a view, and the pose they imply (if verified)."""

    view: PosedView
    correspondences: Correspondences
    pose: torch.Tensor | None  # camera-to-world of the current frame


class FeatureAssociation:
    """Front-end + RANSAC verification with the configured thresholds; ``retry_front_end``
    (a denser detector, or None) serves frames about to be lost."""

    def __init__(self, cfg: FeatureConfig, front_end: FrontEnd, seed: int = 0, retry_front_end: FrontEnd | None = None):
        self.cfg = cfg
        self.front_end = front_end
        self.retry_front_end = retry_front_end
        self.seed = seed

    def detect(self, color: np.ndarray, grey: np.ndarray | None = None) -> FrameFeatures:
        return self.front_end.detect(color, grey)

    def associate_densely(self, view: PosedView, color: np.ndarray) -> tuple[Association, FrameFeatures] | None:
        """Detect afresh with the denser detector in both the view and ``color`` (the current
        RGB image) and associate those; None without a retry detector. Returns the current
        frame's dense features too: they serve its warping losses and its own view."""
        if self.retry_front_end is None:
            return None
        reference = self.retry_front_end.detect(view.frame.color.cpu().numpy())
        features = self.retry_front_end.detect(color)
        dense_view = replace(view, features=reference)
        return self.associate(dense_view, features, front_end=self.retry_front_end), features

    def associate(
        self, view: PosedView, features: FrameFeatures, min_inliers: int | None = None, front_end: FrontEnd | None = None,
    ) -> Association:
        return self.verify(view, features, self.match(view, features, front_end), min_inliers)

    def match(self, view: PosedView, features: FrameFeatures, front_end: FrontEnd | None = None) -> np.ndarray:
        """Matches from the view's keypoints that have depth (verification lifts those alone)."""
        return (front_end or self.front_end).match(view.features, features, view.usable_keypoints)

    def verify(self, view: PosedView, features: FrameFeatures, matches: np.ndarray, min_inliers: int | None = None
               ) -> Association:
        corr = verify_matches(
            view.features, features, matches, view.keypoint_depths, view.frame.camera,
            threshold_px=self.cfg.ransac_threshold_px, iterations=self.cfg.ransac_iterations,
            min_inliers=self.cfg.min_inliers if min_inliers is None else min_inliers, seed=self.seed,
        )
        pose = None
        if corr.verified:
            # relative maps reference-camera points into the current camera: T_cur = T_ref relative^-1.
            relative = torch.as_tensor(np.linalg.inv(corr.relative), dtype=view.pose.dtype, device=view.pose.device)
            pose = view.pose @ relative
        return Association(view, corr, pose)


# Keyframes verified per relocalisation, those with the most raw matches: a match and a
# verification cost about 1.4 ms each, and with four the 33 semireal cells track exactly as
# with all ten verified (fast seed 4 every 5th frame: 7-18 ms less per relocalised frame).
_VERIFIED_KEYFRAMES = 4


class Relocaliser:
    """Recent keyframe views, tried newest first when tracking is lost."""

    def __init__(self, association: FeatureAssociation, capacity: int, min_inliers: int):
        self.association = association
        self.views: deque[PosedView] = deque(maxlen=capacity)
        self.min_inliers = min_inliers

    def add(self, view: PosedView) -> None:
        self.views.append(view)

    def clear(self) -> None:
        self.views.clear()

    def candidates(
        self, features: FrameFeatures, exclude: int | None = None, recent: Sequence[PosedView] = ()
    ) -> list[Association]:
        """Verified associations to stored keyframes and to ``recent`` tracked frames, most
        inliers first. Recent frames (the tracker's newest, which under fast motion may still
        overlap a frame that its older reference no longer does) need only the tracking
        threshold of verified matches, keyframes the stricter relocalisation one; of the
        keyframes only the few with the most raw matches are verified."""
        found, tried = [], {exclude}
        for view in recent:
            if view.frame_id not in tried:
                tried.add(view.frame_id)
                found.append(self.association.associate(view, features))
        keyframes = [view for view in reversed(self.views) if view.frame_id not in tried]
        matched = [(view, self.association.match(view, features)) for view in keyframes]
        matched.sort(key=lambda pair: -len(pair[1]))
        for view, matches in matched[:_VERIFIED_KEYFRAMES]:
            found.append(self.association.verify(view, features, matches, self.min_inliers))
        return sorted((a for a in found if a.pose is not None), key=lambda a: -a.correspondences.n_inliers)
