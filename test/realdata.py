"""Where the real RGB-D fixtures are, and the skip-unless-CI rule for tests that need them."""

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_data(relative: str = "") -> Path:
    """Path of a real fixture; skip when absent, except on CI (CI=true) where absence fails."""
    path = REAL / relative
    if not path.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"real-data fixture {path} is missing on CI")
        pytest.skip(f"real-data fixture {path} not available")
    return path


# The TUM fr1/xyz pair fixtures as a TUM-layout folder (rgb/depth stamps of each image).
TUM_FRAMES = {
    ("case_2", "prev"): (1305031102.175304, 1305031102.160407),
    ("case_1", "prev"): (1305031102.211214, 1305031102.226738),
    ("case_1", "curr"): (1305031102.275326, 1305031102.295279),
    ("case_2", "curr"): (1305031102.311267, 1305031102.295279),
}
LIST_HEADER = "# color images\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\ntimestamp filename\n"  # as published


def gt_stamp(real: Path, row: np.ndarray) -> float:
    """Timestamp of the official fr1/xyz ground-truth row equal to a fixture pose."""
    official = np.loadtxt(real / "tum_groundtruth" / "freiburg1_xyz-groundtruth.txt")
    (match,) = np.nonzero(np.abs(official[:, 1:] - row).max(axis=1) < 1e-9)
    return float(official[match[0], 0])


def make_tum_folder(real: Path, folder: Path, frames: list[tuple[str, str]], groundtruth: str | None = None) -> Path:
    """A TUM-layout folder from fixture frames; ground truth = the fixture poses unless given."""
    pairs = real / "tum_fr1_xyz_pairs"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = [], {}, []
    for case, role in frames:
        rgb_t, depth_t = TUM_FRAMES[(case, role)]
        shutil.copy(pairs / case / f"img_{role}.png", folder / "rgb" / f"{rgb_t:.6f}.png")
        shutil.copy(pairs / case / f"dep_{role}.png", folder / "depth" / f"{depth_t:.6f}.png")
        rgb_lines.append(f"{rgb_t:.6f} rgb/{rgb_t:.6f}.png\n")
        depth_lines[depth_t] = f"{depth_t:.6f} depth/{depth_t:.6f}.png\n"
        row = np.loadtxt(pairs / case / f"pose_{role}.txt")
        gt_lines.append(f"{gt_stamp(real, row):.4f} " + " ".join(f"{v:.4f}" for v in row) + "\n")
    (folder / "rgb.txt").write_text(LIST_HEADER + "".join(rgb_lines))
    (folder / "depth.txt").write_text(LIST_HEADER.replace("color images", "depth maps") + "".join(depth_lines.values()))
    (folder / "groundtruth.txt").write_text(
        groundtruth if groundtruth is not None else "# timestamp tx ty tz qx qy qz qw\n" + "".join(sorted(gt_lines))
    )
    return folder


def make_scannet_folder(real: Path, folder: Path) -> Path:
    """Frames 0, 1, 2, 116 of 3dmatch_seq01; frame 2's pose invalidated, frame 1's colour 2x larger JPEG."""
    source = real / "3dmatch_seq01"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True)
    for n in (0, 1, 2, 116):
        stem = source / "seq-01" / f"frame-{n:06d}"
        if n == 1:
            big = cv2.resize(cv2.imread(f"{stem}.color.png"), (1280, 960), interpolation=cv2.INTER_LINEAR)
            cv2.imwrite(str(folder / "color" / "1.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 98])
        else:
            shutil.copy(f"{stem}.color.png", folder / "color" / f"{n}.png")
        shutil.copy(f"{stem}.depth.png", folder / "depth" / f"{n}.png")
        shutil.copy(f"{stem}.pose.txt", folder / "pose" / f"{n}.txt")
    (folder / "pose" / "2.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
    K = np.eye(4)
    K[:3, :3] = np.loadtxt(source / "camera-intrinsics.txt")
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt", K)
    return folder
