"""The hero-slam command line: exact output forms and user errors without tracebacks."""

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from terminal import hang_up_after, start_in_terminal

from hero_slam_core.cli import main
from hero_slam_core.io import write_tum_trajectory

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "hero_slam_core.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, timeout=120)


def trajectory(n=50, seed=0):
    rng = np.random.default_rng(seed)
    stamps = np.arange(n) / 30.0
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    return stamps, poses


def test_eval_prints_ate_line(tmp_path, capsys):
    stamps, poses = trajectory()
    est = poses.copy()
    est[:, 0, 3] += 0.02 * np.sign(np.arange(len(est)) % 2 - 0.5)  # +-2 cm: ATE ~2 cm
    write_tum_trajectory(tmp_path / "gt.txt", stamps, poses)
    write_tum_trajectory(tmp_path / "est.txt", stamps, est)
    assert main(["eval", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("ATE RMSE: ") and out[0].endswith(" cm")
    assert abs(float(out[0].split()[2]) - 2.0) < 0.1
    assert any(line.startswith("RPE trans: ") for line in out)


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "--dataset", "tum", "/nonexistent/folder"], "dataset folder not found: /nonexistent/folder"),
        (["eval", "/nonexistent/gt.txt", "/nonexistent/est.txt"], "/nonexistent/gt.txt"),
    ],
)
def test_user_errors_exit_2_without_traceback(args, message):
    result = run_cli(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_config_typo_is_named(tmp_path):
    (tmp_path / "rgbd_dataset_freiburg1_x").mkdir()
    bad = tmp_path / "typo.yaml"
    bad.write_text("mapping:\n  iteratons: 3\n")
    result = run_cli("run", "--dataset", "tum", tmp_path / "rgbd_dataset_freiburg1_x", "--config", bad)
    assert result.returncode == 2
    assert "mapping.iteratons" in result.stderr and "typo.yaml" in result.stderr
    assert "Traceback" not in result.stderr


def test_demo_reports_a_config_error_before_generating_anything(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking:\n  reference_keep_inliers: 2.0\n")
    result = run_cli("demo", "--out", tmp_path / "demo", "--config", bad)
    assert result.returncode == 2
    assert "tracking.reference_keep_inliers" in result.stderr and "bad.yaml" in result.stderr
    assert not (tmp_path / "demo").exists()


def test_an_output_folder_that_cannot_be_made_is_named_before_any_work(tmp_path):
    from hero_slam_core.datasets.synthetic import generate_sequence

    blocker = tmp_path / "a_file"
    blocker.write_text("in the way")
    room = generate_sequence(tmp_path / "room", n_frames=3, width=80, height=60, seed=0)
    for args in (["run", "--dataset", "synthetic", room, "--out", blocker / "out"],
                 ["demo", "--frames", 3, "--out", blocker / "demo"]):
        result = run_cli(*args)
        assert result.returncode == 2, result.stderr
        assert f"cannot create the output folder {blocker / args[-1].name}: Not a directory" in result.stderr
        assert "Traceback" not in result.stderr


def test_missing_image_is_named(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg3_test"
    root.mkdir()
    (root / "rgb.txt").write_text("1.0 rgb/1.0.png\n")
    (root / "depth.txt").write_text("1.0 depth/1.0.png\n")
    result = run_cli("run", "--dataset", "tum", root, "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "rgb/1.0.png" in result.stderr and "Traceback" not in result.stderr


def test_an_unreadable_frame_mid_run_is_skipped_with_a_warning(tmp_path):
    """A truncated image after the first frame costs that frame only: the run goes on, names the
    file, and writes the trajectory of every other frame (exit 0)."""
    from hero_slam_core.datasets.synthetic import generate_sequence

    room = generate_sequence(tmp_path / "room", n_frames=8, width=160, height=120, seed=0)
    broken = sorted((room / "rgb").glob("*.png"))[3]
    broken.write_bytes(broken.read_bytes()[:200])
    out = tmp_path / "out"
    result = run_cli("run", "--dataset", "synthetic", room, "--profile", "feature_metric", "--out", out)
    assert result.returncode == 0, result.stderr
    assert f"frame 3 skipped: cannot decode colour image: {broken}" in result.stderr
    assert len(np.loadtxt(out / "trajectory.txt", ndmin=2)) == 7
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["states"]["skipped"] == 1 and metrics["frames_seen"] == 8


def test_target_width_bins_the_frames_as_the_live_tracker_does(tmp_path):
    """--target-width 160 on a 320x240 room: tracked binned 2x2 (at the 160x120 room's own camera),
    every frame in the trajectory, to ground truth; a negative width is a usage error."""
    from hero_slam_core.datasets import open_dataset
    from hero_slam_core.datasets.base import BinnedSequence
    from hero_slam_core.datasets.synthetic import generate_sequence

    room = generate_sequence(tmp_path / "room", n_frames=8, width=320, height=240, seed=0)
    small = generate_sequence(tmp_path / "small", n_frames=8, width=160, height=120, seed=0)
    binned = BinnedSequence(open_dataset("synthetic", room), 2)
    assert binned.camera == open_dataset("synthetic", small).camera and binned[3].depth.shape == (120, 160)
    np.testing.assert_array_equal(binned.timestamps, open_dataset("synthetic", room).timestamps)
    out = tmp_path / "out"
    result = run_cli("run", "--dataset", "synthetic", room, "--profile", "feature_metric", "--target-width", "160",
                     "--out", out)
    assert result.returncode == 0, result.stderr
    assert "binned 2x2 (--target-width 160)" in result.stderr and "camera 160x120" in result.stderr
    assert len(np.loadtxt(out / "trajectory.txt", ndmin=2)) == 8
    assert json.loads((out / "metrics.json").read_text())["ate_rmse_cm"] < 2.0
    bad = run_cli("run", "--dataset", "synthetic", room, "--target-width", "-5", "--out", out)
    assert bad.returncode == 2 and "--target-width must be 0 (as recorded) or a width in pixels" in bad.stderr


def terminated_after_ten_frames(*args) -> tuple[int, str]:
    """``hero-slam ARGS`` on a 300-frame sequence, sent SIGTERM once its progress bar passed ten
    frames; its exit status and stderr."""
    process = subprocess.Popen([sys.executable, "-m", "hero_slam_core.cli", *map(str, args)], cwd=REPO, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen = ""
    while not re.search(r"\b([1-9]\d)/300\b", seen):  # tqdm's count
        chunk = process.stderr.read(1)
        assert chunk, f"it ended before it was terminated: {seen}"
        seen += chunk
    process.terminate()
    _, rest = process.communicate(timeout=120)
    return process.returncode, seen + rest


def test_sigterm_mid_run_writes_the_outputs_computed_so_far(tmp_path):
    """``timeout``, a scheduler's limit or ``docker stop`` send SIGTERM: the run ends as on Ctrl-C
    (outputs written, exit 130) instead of dying with only the appended trajectory."""
    from hero_slam_core.datasets.synthetic import generate_sequence

    room = generate_sequence(tmp_path / "room", n_frames=300, width=160, height=120, seed=0, noise=False)
    out = tmp_path / "out"
    code, err = terminated_after_ten_frames("run", "--dataset", "synthetic", room, "--profile", "feature_metric",
                                            "--out", out)
    assert code == 130, err
    assert "interrupted (Ctrl-C, SIGTERM or a hangup): writing the outputs computed so far" in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 10 <= metrics["frames"] < 300
    assert len(np.loadtxt(out / "trajectory.txt", ndmin=2)) == metrics["frames"]


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no hangup signal on this platform")
def test_a_terminal_that_hangs_up_mid_run_leaves_the_outputs_computed_so_far(tmp_path):
    """A closed terminal window or a dropped ssh connection (SIGHUP) ends the run as Ctrl-C does:
    the outputs are written although every line to the terminal now fails, and the exit status
    says it was interrupted."""
    from hero_slam_core.datasets.synthetic import generate_sequence

    room = generate_sequence(tmp_path / "room", n_frames=300, width=160, height=120, seed=0, noise=False)
    out = tmp_path / "out"
    process, master = start_in_terminal([sys.executable, "-m", "hero_slam_core.cli", "run", "--dataset", "synthetic",
                                         str(room), "--profile", "feature_metric", "--out", str(out)], cwd=REPO)
    try:
        hang_up_after(master, r"\b([1-9]\d)/300\b")  # tqdm's count
        assert process.wait(timeout=120) == 130
    finally:
        process.kill()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 10 <= metrics["frames"] < 300
    assert len(np.loadtxt(out / "trajectory.txt", ndmin=2)) == metrics["frames"]


def test_sigterm_mid_conversion_leaves_nothing_behind(tmp_path):
    """The converter writes into a partial folder and renames it when complete; SIGTERM removes it."""
    from hero_slam_core.datasets.synthetic import generate_sequence

    room = generate_sequence(tmp_path / "room", n_frames=300, width=160, height=120, seed=0, noise=False)
    bags = tmp_path / "bags"
    bags.mkdir()
    code, err = terminated_after_ten_frames("convert", "synthetic", room, "--out", bags / "room")
    assert code == 130 and "hero-slam: convert interrupted: nothing written" in err, err
    assert "Traceback" not in err and list(bags.iterdir()) == []


def test_cuda_request_without_cuda_is_a_clear_error(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    root = tmp_path / "rgbd_dataset_freiburg3_x"
    root.mkdir()
    result = run_cli("run", "--dataset", "tum", root, "--device", "cuda")
    assert result.returncode == 2 and "CUDA is not available" in result.stderr
