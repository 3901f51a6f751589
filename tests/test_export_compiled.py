"""The compiled CPU path (``undeepvo export --format aoti``): AOTInductor packages of both networks
that ``infer`` and ``Odometry`` run like a checkpoint, within the accuracy tolerances of fp32
PyTorch, refusing packages from another torch or a stronger CPU.

One module-scoped bf16 export of a tiny checkpoint (64x32; about a minute of compiling on 2
cores) is shared. No timing asserts.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from conftest import tiny_config
from undeepvo.cli import main
from undeepvo.errors import CheckpointError, UndeepvoError
from undeepvo.geometry.camera import Camera


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny synthetic dataset (held-out drive 09), a checkpoint at its size and its aoti export."""
    from undeepvo.models import build_models
    from undeepvo.models.checkpoint import save_model_checkpoint
    from undeepvo.synth import synthesize

    root = tmp_path_factory.mktemp("aoti")
    synthesize(root / "data", sequences=["09"], frames=16, size=(64, 32), seed=0, progress=False, test_sequences=["09"])
    torch.manual_seed(0)
    config = tiny_config()
    depth_net, pose_net = build_models(config)
    # Fresh heads start at almost no motion whatever the frames (std 1e-3); make the pose depend
    # on them, so that a package computing the wrong thing cannot agree by accident.
    for head in (pose_net.translation_head, pose_net.rotation_head):
        torch.nn.init.normal_(head[-1].weight, std=0.5)
    camera = Camera(fx=37.12, fy=37.12, cx=31.5, cy=15.5, width=64, height=32)
    checkpoint = save_model_checkpoint(root / "tiny.pt", config, depth_net, pose_net, camera)
    out = root / "export"
    argv = ["export", "--checkpoint", str(checkpoint), "--out", str(out), "--format", "aoti", "--precision", "bf16",
            "--accuracy", str(root / "data" / "sequences" / "09")]
    if main(argv) != 0:
        pytest.fail("undeepvo export --format aoti failed")
    return {"root": root, "data": root / "data", "checkpoint": checkpoint, "export": out}


def test_export_writes_both_packages_and_says_what_they_need(world):
    out = world["export"]
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["backend"] == "aoti" and manifest["files"] == {"pose": "pose.pt2", "depth": "depth.pt2"}
    assert all((out / name).is_file() for name in manifest["files"].values())
    compiled = manifest["compiled"]
    assert compiled["precision"] == "bf16" and compiled["freezing"] is True
    assert compiled["torch"] == torch.__version__
    assert compiled["cpu_capability"] == str(torch.backends.cpu.get_cpu_capability())
    assert set(compiled["compile_seconds"]) == {"pose", "depth"}


def test_compiled_path_stays_within_the_accuracy_tolerances(world):
    from undeepvo.evaluation.fast_path import TOLERANCES

    compiled = json.loads((world["export"] / "export.json").read_text())["compiled"]
    accuracy = compiled["accuracy"]
    assert accuracy["frames"] == 16 and accuracy["fast_name"].startswith("the compiled export")
    assert abs(accuracy["change"]["abs_rel"]) <= TOLERANCES["abs_rel"]
    assert accuracy["within_tolerances"]["abs_rel"]
    # bf16 really ran: depth close to fp32, but not equal to it.
    assert 0 < compiled["check"]["depth_mean_rel_diff"] < 0.01


def test_infer_and_odometry_take_the_folder(world, tmp_path, capsys):
    from undeepvo.data.kitti import KittiSequence
    from undeepvo.inference.engine import InferenceEngine
    from undeepvo.inference.odometry import Odometry

    result = tmp_path / "infer"
    argv = ["infer", str(world["data"] / "sequences" / "09"), "--checkpoint", str(world["export"]), "--out", str(result),
            "--max-frames", "5", "--batch", "3", "--no-progress"]
    assert main(argv) == 0
    summary = json.loads((result / "infer.json").read_text())
    assert summary["precision"] == "bf16" and summary["frames"] == 5
    assert len((result / "poses.txt").read_text().splitlines()) == 5
    capsys.readouterr()
    seq = KittiSequence(world["data"], "09", require_right=False)
    images = [seq.read_left(i) for i in range(4)]
    compiled = Odometry(world["export"], seq.camera)
    reference = Odometry(InferenceEngine.from_checkpoint(world["checkpoint"]), seq.camera)
    for (T_ref, d_ref), (T_c, d_c) in zip([reference.step(im) for im in images], [compiled.step(im) for im in images]):
        np.testing.assert_allclose(T_ref, T_c, atol=2e-3)  # bf16: ~0.2 % of poses of up to 0.2 m
        assert np.mean(np.abs(d_c / d_ref - 1)) < 0.01


def test_a_batch_runs_frame_by_frame_in_order(world):
    # The packages are compiled for batch 1 (the fastest streaming shape); a batch of 5 is split,
    # and each frame's result must land in its own place: compare with the PyTorch networks.
    from undeepvo.inference.compiled import AotiModels
    from undeepvo.inference.engine import InferenceEngine

    models = AotiModels.from_dir(world["export"])
    reference = InferenceEngine.from_checkpoint(world["checkpoint"])
    assert models.max_batch == 1
    x = np.random.default_rng(0).random((5, 3, 32, 64), dtype=np.float32)
    y = np.random.default_rng(1).random((5, 3, 32, 64), dtype=np.float32)
    depth, pose = models.depth(x), models.pose(x, y)
    assert depth.shape == (5, 1, 32, 64) and pose.shape == (5, 6)
    d_ref = reference.depth(torch.from_numpy(x)).numpy()
    p_ref = reference.pose_vectors(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    assert np.abs(depth / d_ref - 1).mean(axis=(1, 2, 3)).max() < 0.01
    # Each frame is nearer its own reference than any other frame's.
    distance = np.abs(depth[:, None] - d_ref[None]).mean(axis=(2, 3, 4))
    assert (distance.argmin(axis=1) == np.arange(5)).all()
    # Relative to the pose's own size, and much nearer the pose of (frame_k, frame_k1) than that of
    # (frame_k, frame_k): the package must use both of its inputs.
    np.testing.assert_allclose(pose, p_ref, atol=0.02 * np.abs(p_ref).max())
    same = reference.pose_vectors(torch.from_numpy(x), torch.from_numpy(x)).numpy()
    assert np.abs(pose - p_ref).max() < 0.3 * np.abs(same - p_ref).max()


def test_packages_load_without_the_compiler_and_compute_what_torch_loader_does(world):
    # load_package goes through torch's C++ loader: an inference process must not import
    # TorchInductor's Python side (71 MiB resident for the paper preset), and must get the same numbers.
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from undeepvo.inference.compiled import AotiModels\n"
        f"m = AotiModels.from_dir({str(world['export'])!r})\n"
        "x = np.random.default_rng(0).random((1, 3, 32, 64), dtype=np.float32)\n"
        "np.save(sys.argv[1], np.concatenate([m.depth(x).ravel(), m.pose(x, x[:, ::-1].copy()).ravel()]))\n"
        "print('torch._inductor' in sys.modules)\n"
    )
    out = world["root"] / "direct.npy"
    done = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "False"
    import torch._inductor

    depth = torch._inductor.aoti_load_package(str(world["export"] / "depth.pt2"))
    pose = torch._inductor.aoti_load_package(str(world["export"] / "pose.pt2"))
    x = torch.from_numpy(np.random.default_rng(0).random((1, 3, 32, 64), dtype=np.float32))
    with torch.inference_mode():
        expected = torch.cat([depth(x).ravel(), pose(x, x.flip(1).contiguous()).ravel()]).numpy()
    np.testing.assert_array_equal(np.load(out), expected)


def test_a_wrong_image_size_is_refused_before_the_library_runs(world):
    # The package itself would run a wrong size without a word; the check names both shapes.
    from undeepvo.inference.compiled import AotiModels

    models = AotiModels.from_dir(world["export"])
    with pytest.raises(UndeepvoError, match=r"\(B, 3, 32, 64\).*\(1, 3, 40, 64\)"):
        models.depth(np.zeros((1, 3, 40, 64), np.float32))


def test_packages_of_another_torch_or_a_stronger_cpu_are_refused(world, tmp_path, monkeypatch):
    from undeepvo.inference.compiled import AotiModels, check_compatible

    copy = tmp_path / "copy"
    shutil.copytree(world["export"], copy)
    manifest = json.loads((copy / "export.json").read_text())
    manifest["compiled"]["torch"] = "2.99.0"
    (copy / "export.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=r"export.json: compiled with torch 2.99.0"):
        AotiModels.from_dir(copy)
    monkeypatch.setattr("undeepvo.inference.compiled.cpu_capability", lambda: "AVX2")
    with pytest.raises(CheckpointError, match="compiled for AVX512 CPUs, this CPU has AVX2"):
        check_compatible({"torch": torch.__version__, "cpu_capability": "AVX512"}, "x/export.json")
    check_compatible({"torch": torch.__version__, "cpu_capability": "DEFAULT"}, "x/export.json")  # weaker: fine


def test_precision_flag_needs_the_aoti_format(world, tmp_path, capsys):
    argv = ["export", "--checkpoint", str(world["checkpoint"]), "--out", str(tmp_path / "x"), "--precision", "bf16"]
    assert main(argv) == 2
    assert "--precision applies to --format aoti" in capsys.readouterr().err
