"""Dataset readers by name: what ``hero-slam run --dataset KIND PATH`` opens."""

from __future__ import annotations

from pathlib import Path

import cv2

from ..errors import DatasetError
from ..geometry import PinholeCamera
from .base import Frame, RGBDSequence

KINDS = ("tum", "replica", "scannet", "synthetic")  # dataset folders (also "bag": a rosbag2 of one)


def _first_image_size(root: Path) -> tuple[int, int]:
    from .tum import read_tum_list

    listing = Path(root) / "rgb.txt"
    if not listing.is_file():
        raise DatasetError(f"not a TUM-format folder (no rgb.txt): {root}")
    path = Path(root) / read_tum_list(listing)[0][1]
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"cannot read colour image {path}")
    return image.shape[1], image.shape[0]


def open_dataset(
    kind: str, root: Path, start: int = 0, end: int | None = None, interval: int = 1, camera: str | None = None,
    bag_topics: str | None = None,
) -> RGBDSequence:
    """Open a sequence; ``camera`` (``fx,fy,cx,cy[,k1,k2,p1,p2,k3]``) overrides TUM-format intrinsics;
    kind ``bag`` is a rosbag2 folder, ``bag_topics`` (``color=/a,depth=/b,...``) names its streams."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    if camera is not None and kind != "tum":
        raise DatasetError(f"--camera applies to TUM-format folders only, not --dataset {kind}")
    if bag_topics is not None and kind != "bag":
        raise DatasetError(f"--bag-topics applies to --dataset bag only, not --dataset {kind}")
    if kind == "bag":
        from ..bags.layout import BagTopics
        from ..bags.sequence import BagSequence

        return BagSequence(root, start, end, interval, topics=BagTopics.parse(bag_topics))
    if kind == "tum":
        from .tum import TumSequence

        override = PinholeCamera.parse(camera, *_first_image_size(root)) if camera else None
        return TumSequence(root, start, end, interval, camera=override)
    if kind == "replica":
        from .replica import ReplicaSequence

        return ReplicaSequence(root, start, end, interval)
    if kind == "scannet":
        from .scannet import ScanNetSequence

        return ScanNetSequence(root, start, end, interval)
    if kind == "synthetic":
        from .synthetic import SyntheticSequence

        return SyntheticSequence(root, start, end, interval)
    raise DatasetError(f"unknown dataset kind '{kind}' (choose from {', '.join(KINDS)}, bag)")


__all__ = ["Frame", "RGBDSequence", "KINDS", "open_dataset"]
