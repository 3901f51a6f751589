"""The fast path (int8 depth + fp32 pose branch under ONNX Runtime): its outputs stay within the
accuracy tolerances of the fp32 PyTorch model, it plugs into Odometry / run_sequence / the CLI,
and its pieces (ELU rewrite, mirror average, scheduling) do what they claim.

One module-scoped export of a tiny checkpoint (64x32) is shared: calibrated on a synthetic
training drive, scored on a held-out one. No timing asserts.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import torch

from conftest import tiny_config
from undeepvo.cli import main
from undeepvo.errors import CheckpointError, ConfigError, DataError, UndeepvoError
from undeepvo.geometry.camera import Camera

pytest.importorskip("onnx", reason="the 'export' extra (onnx, onnxruntime) is not installed")
pytest.importorskip("onnxruntime", reason="the 'export' extra (onnx, onnxruntime) is not installed")

from undeepvo.evaluation.fast_path import TOLERANCES, accuracy_table  # noqa: E402
from undeepvo.export import export_checkpoint  # noqa: E402
from undeepvo.export_quantize import export_fast_checkpoint  # noqa: E402
from undeepvo.inference.engine import InferenceEngine  # noqa: E402
from undeepvo.inference.fast import FastEngine, agreement, pose_difference  # noqa: E402
from undeepvo.inference.onnx_runtime import FastModels, has_fast_path, mirror_average  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny synthetic dataset (training drive 00, held-out 09) and a checkpoint at its size."""
    from undeepvo.models import build_models
    from undeepvo.models.checkpoint import save_model_checkpoint
    from undeepvo.synth import synthesize

    root = tmp_path_factory.mktemp("fast")
    synthesize(root / "data", sequences=["00", "09"], frames=16, size=(64, 32), seed=0, progress=False, test_sequences=["09"])
    torch.manual_seed(0)
    config = tiny_config()
    assert config["model"]["pose_mirror_equivariant"]  # the shipped pose network
    depth_net, pose_net = build_models(config)
    camera = Camera(fx=37.12, fy=37.12, cx=31.5, cy=15.5, width=64, height=32)
    checkpoint = save_model_checkpoint(root / "tiny.pt", config, depth_net, pose_net, camera)
    return {"root": root, "data": root / "data", "checkpoint": checkpoint}


@pytest.fixture(scope="module")
def fast_export(world):
    out = world["root"] / "export"
    manifest = export_fast_checkpoint(world["checkpoint"], out, calibration=world["data"] / "sequences" / "00",
                                 calibration_frames=8, accuracy_sequence=world["data"] / "sequences" / "09")
    return out, manifest


def test_fast_path_stays_within_the_accuracy_tolerances(world, fast_export):
    out, manifest = fast_export
    accuracy = manifest["fast"]["accuracy"]
    assert accuracy["frames"] == 16 and accuracy["tolerances"] == TOLERANCES
    assert abs(accuracy["change"]["abs_rel"]) <= TOLERANCES["abs_rel"]
    # The pose branch is fp32: the fast path's poses equal PyTorch's to float rounding.
    assert accuracy["pose_difference"]["translation_rel_rms"] < 1e-4
    assert accuracy["pose_difference"]["rotation_rel_rms"] < 1e-4
    assert accuracy["within_tolerances"]["abs_rel"] and accuracy["within_tolerances"]["pose_rel_rms"]
    assert accuracy["within_tolerances"]["t_rel_points"] is None  # a 16-frame drive is shorter than 100 m
    # Depth really went through int8: close to fp32, but not equal.
    check = manifest["fast"]["check"]
    assert 0 < check["depth_mean_rel_diff"] < 0.01


def test_manifest_says_what_was_quantised_and_on_what(world, fast_export):
    out, manifest = fast_export
    fast = json.loads((out / "export.json").read_text())["fast"]
    assert fast == manifest["fast"]
    assert fast["files"] == {"pose": "pose_branch.onnx", "depth": "depth_int8.onnx"}
    assert all((out / name).is_file() for name in fast["files"].values())
    assert fast["depth"]["precision"] == "int8" and fast["pose"]["precision"] == "fp32"
    assert fast["depth"]["float_layers"] == [f"/depth_net/heads.{s}/Conv" for s in (3, 2, 1, 0)]
    assert fast["depth"]["elu_rewritten"] == 28 and fast["depth"]["quantized_nodes"] > 50
    assert fast["pose"]["mirror_signs"] == [-1.0, 1.0, 1.0, 1.0, -1.0, -1.0]
    assert fast["calibration"]["pairs"] == 8 and fast["calibration"]["source"].endswith("sequences/00")
    assert has_fast_path(out)


def test_stream_equals_step_and_uses_both_workers(world, fast_export):
    """Odometry.stream computes frames two at a time; the trajectory and depth are step()'s."""
    from undeepvo.data.kitti import KittiSequence
    from undeepvo.inference.odometry import Odometry

    out, _ = fast_export
    seq = KittiSequence(world["data"], "09", require_right=False)
    images = [seq.read_left(i) for i in range(6)]
    stepped = Odometry(out, seq.camera)
    by_step = [stepped.step(image) for image in images]
    streamed = Odometry(out, seq.camera)
    assert streamed.engine.workers == 2 and streamed.engine.precision == "int8"
    by_stream = list(streamed.stream(iter(images)))
    assert len(by_stream) == 6
    for (T_a, d_a), (T_b, d_b) in zip(by_step, by_stream):
        np.testing.assert_allclose(T_a, T_b, atol=1e-6)
        np.testing.assert_allclose(d_a, d_b, rtol=1e-5)
    np.testing.assert_allclose(np.stack(stepped.trajectory), np.stack(streamed.trajectory), atol=1e-6)
    # Against PyTorch: the same poses (fp32 branch), depth within int8 rounding.
    reference = Odometry(InferenceEngine.from_checkpoint(world["checkpoint"]), seq.camera)
    for (T_ref, d_ref), (T_fast, d_fast) in zip([reference.step(image) for image in images], by_stream):
        np.testing.assert_allclose(T_ref, T_fast, atol=1e-5)
        assert np.mean(np.abs(d_fast / d_ref - 1)) < 0.01


def test_infer_cli_takes_an_export_folder(world, fast_export, tmp_path, capsys):
    out, _ = fast_export
    result = tmp_path / "infer"
    argv = ["infer", str(world["data"] / "sequences" / "09"), "--checkpoint", str(out), "--out", str(result),
            "--max-frames", "5", "--batch", "3", "--no-progress"]
    assert main(argv) == 0
    summary = json.loads((result / "infer.json").read_text())
    assert summary["precision"] == "int8" and summary["frames"] == 5 and summary["checkpoint"] == str(out)
    assert len((result / "poses.txt").read_text().splitlines()) == 5
    assert len(list((result / "depth").glob("*.npy"))) == 5
    capsys.readouterr()


def test_export_fast_flags_need_fast_and_onnx(world, tmp_path, capsys):
    argv = ["export", "--checkpoint", str(world["checkpoint"]), "--out", str(tmp_path / "x")]
    assert main([*argv, "--calibration", str(world["data"] / "sequences" / "00")]) == 2
    assert "apply to the int8 paths: add --fast (ONNX Runtime) or --format aoti --precision int8" in capsys.readouterr().err
    # A compiled export calibrates only at int8.
    assert main([*argv, "--format", "aoti", "--precision", "bf16", "--calibration-frames", "4"]) == 2
    assert "--calibration-frames apply to the int8 paths" in capsys.readouterr().err
    assert main([*argv, "--fast", "--format", "torchscript"]) == 2
    assert "--fast needs --format onnx" in capsys.readouterr().err


def test_a_plain_export_has_no_fast_path(world, tmp_path):
    export_checkpoint(world["checkpoint"], tmp_path, "onnx", verify=False)
    assert not has_fast_path(tmp_path)
    with pytest.raises(CheckpointError, match="no fast path in this export"):
        FastModels.from_dir(tmp_path)


def test_agreement_notices_a_different_network(world, fast_export):
    out, _ = fast_export
    reference = InferenceEngine.from_checkpoint(world["checkpoint"])
    fast = FastEngine.from_dir(out)
    frames_k, frames_k1 = torch.rand(2, 2, 3, 32, 64, generator=torch.Generator().manual_seed(3))
    assert agreement(reference, fast, frames_k, frames_k1)["translation_rel_rms"] < 1e-4
    with torch.no_grad():
        reference.depth_net.heads["0"].bias.add_(0.5)
        reference.pose_net.translation_head[-1].bias.add_(0.1)
    moved = agreement(reference, fast, frames_k, frames_k1)
    assert moved["depth_mean_rel_diff"] > 0.05 and moved["translation_rel_rms"] > 0.5
    fast.close()


def test_accuracy_table_needs_ground_truth(world, fast_export, tmp_path):
    out, _ = fast_export
    bare = tmp_path / "data" / "sequences" / "09"
    (bare / "image_2").mkdir(parents=True)
    source = world["data"] / "sequences" / "09"
    for f in sorted((source / "image_2").iterdir())[:3]:
        (bare / "image_2" / f.name).write_bytes(f.read_bytes())
    (bare / "calib.txt").write_text((source / "calib.txt").read_text())
    reference = InferenceEngine.from_checkpoint(world["checkpoint"])
    with pytest.raises(DataError, match="needs ground truth"):
        accuracy_table(reference, FastEngine.from_dir(out), bare)


# -- the pieces ---------------------------------------------------------------------------------


def test_rewrite_elu_is_exact():
    import onnx
    from onnx import TensorProto, helper

    from undeepvo.export_quantize import rewrite_elu
    from undeepvo.inference.onnx_runtime import import_onnxruntime

    ort = import_onnxruntime()
    graph = helper.make_graph([helper.make_node("Elu", ["x"], ["y"], name="elu")], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1000])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1000])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    x = np.concatenate([np.linspace(-30, 30, 998), [0.0, -0.0]]).astype(np.float32)
    before = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert rewrite_elu(model) == 1
    assert [n.op_type for n in model.graph.node] == ["Min", "Exp", "Sub", "Max"]
    onnx.checker.check_model(model)
    after = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(after, np.where(x > 0, x, np.expm1(x)), rtol=1e-6, atol=1e-7)


def test_mirror_average_of_a_mirror_pair_is_the_pose():
    signs = np.array([-1.0, 1, 1, 1, -1, -1], dtype=np.float32)
    pose = np.array([[0.1, -0.2, 1.0, 0.01, 0.05, -0.02]], dtype=np.float32)
    np.testing.assert_allclose(mirror_average(pose, pose * signs, signs), pose, atol=1e-7)
    # A pose the mirror cannot tell from its image (a yaw and its mirror) averages to no yaw.
    np.testing.assert_allclose(mirror_average(pose, pose, signs)[0, [0, 4, 5]], 0, atol=1e-7)


def test_pose_difference():
    reference = np.array([[0.0, 0.0, 1.0, 0.0, 0.1, 0.0], [0.0, 0.0, 1.0, 0.0, -0.1, 0.0]])
    other = reference + np.array([0.0, 0.0, 0.01, 0.0, 0.002, 0.0])
    d = pose_difference(reference, other)
    assert d["translation_rel_rms"] == pytest.approx(0.01) and d["rotation_rel_rms"] == pytest.approx(0.02)
    assert d["translation_rms_m"] == pytest.approx(0.01) and d["pairs"] == 2
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        pose_difference(reference, other[:, :3])


def test_map_ordered_keeps_order_and_overlaps(fast_export):
    """Results come back in input order while up to `workers` calls run at once."""
    out, _ = fast_export
    models = FastModels.from_dir(out, workers=2)
    running, most = [0], [0]
    lock = threading.Lock()

    def work(i):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.02 * (5 - i))  # later items finish first
        with lock:
            running[0] -= 1
        return i, models._inline

    results = list(models.map_ordered(work, range(5)))
    assert [i for i, _ in results] == list(range(5))
    assert all(inline for _, inline in results)  # inside a worker, calls stay on its thread
    assert most[0] == 2
    models.close()


def test_fast_models_refuse_bad_workers(fast_export):
    out, _ = fast_export
    with pytest.raises(UndeepvoError, match="workers must be >= 1"):
        FastModels.from_dir(out, workers=0)


def test_load_engine_refuses_cuda_and_bf16_for_an_export(fast_export):
    from undeepvo.inference.odometry import load_engine

    out, _ = fast_export
    with pytest.raises(ConfigError, match="runs on the CPU"):
        load_engine(out, device="cuda")
    with pytest.raises(ConfigError, match="export folder's arithmetic is fixed when it is written"):
        load_engine(out, precision="bf16")


def test_the_runtime_imports_no_torch():
    """A deployment (and the memory probe) loads onnxruntime and NumPy only."""
    import subprocess
    import sys

    code = "import sys, undeepvo.inference.onnx_runtime; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_cli_export_replaces_an_earlier_fast_export(world, fast_export, tmp_path, capsys):
    from undeepvo.commands.export import is_export_folder

    out, _ = fast_export
    assert is_export_folder(out)
    again = tmp_path / "again"
    argv = ["export", "--checkpoint", str(world["checkpoint"]), "--out", str(again), "--fast", "--no-verify",
            "--calibration", str(world["data"] / "sequences" / "00"), "--calibration-frames", "2"]
    assert main(argv) == 0 and main(argv) == 0  # the second run replaces the first
    printed = capsys.readouterr().out
    assert "pose_branch.onnx, depth_int8.onnx" in printed and "fast path: depth int8, pose fp32" in printed
