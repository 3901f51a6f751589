"""ONNX and TorchScript exports: same numbers as PyTorch, fixed input size refused clearly, CLI."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from undeepvo.cli import main
from undeepvo.config import resolve_config
from undeepvo.errors import UndeepvoError
from undeepvo.export import (
    POSE_CONVENTION,
    OnnxModels,
    TorchScriptModels,
    compare_with_pytorch,
    export_checkpoint,
    export_networks,
    load_exported,
)
from undeepvo.inference.engine import InferenceEngine
from undeepvo.models import build_models

TOLERANCE = 1e-4  # metres for depth, pose-vector units (m, rad) for pose

pytest.importorskip("onnx", reason="the 'export' extra (onnx, onnxruntime) is not installed")
pytest.importorskip("onnxruntime", reason="the 'export' extra (onnx, onnxruntime) is not installed")


def random_frames(batch, size, seed=1):
    W, H = size
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, H, W, generator=g), torch.rand(batch, 3, H, W, generator=g)


def assert_matches_pytorch(models, depth_net, pose_net, batch=3):
    """The export's outputs equal the PyTorch networks' within TOLERANCE, at a batch size other
    than the one used for tracing (1), so the batch dimension really is dynamic."""
    frame_k, frame_k1 = random_frames(batch, models.size)
    with torch.inference_mode():
        pose_ref = pose_net.eval()(frame_k, frame_k1)
        depth_ref = depth_net.eval()(frame_k)[0]
    pose = models.pose(frame_k.numpy(), frame_k1.numpy())
    depth = models.depth(frame_k.numpy())
    assert pose.shape == (batch, 6) and depth.shape == tuple(depth_ref.shape)
    assert np.abs(pose - pose_ref.numpy()).max() <= TOLERANCE
    assert np.abs(depth - depth_ref.numpy()).max() <= TOLERANCE
    # Depth is metric and positive: a silently wrong export (e.g. coarse scale) would not match above.
    assert depth.min() > 0


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_of_checkpoint_matches_pytorch(tiny_checkpoint, tmp_path, fmt):
    manifest = export_checkpoint(tiny_checkpoint, tmp_path / fmt, fmt)
    engine = InferenceEngine.from_checkpoint(tiny_checkpoint)
    models = load_exported(tmp_path / fmt, threads=1)
    assert isinstance(models, OnnxModels if fmt == "onnx" else TorchScriptModels)
    assert models.size == (64, 32)
    assert_matches_pytorch(models, engine.depth_net, engine.pose_net)
    assert manifest["check"]["pose_max_abs_diff"] <= TOLERANCE
    assert manifest["check"]["depth_max_abs_diff"] <= TOLERANCE


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_at_cpu_preset_size_matches_pytorch(tmp_path, fmt):
    torch.manual_seed(0)
    config = resolve_config("cpu")
    assert config["data"]["size"] == [256, 80] and config["model"]["width"] == 0.25
    depth_net, pose_net = build_models(config)
    export_networks(depth_net, pose_net, tmp_path, fmt)
    models = load_exported(tmp_path, threads=2)
    assert models.size == (256, 80)
    assert_matches_pytorch(models, depth_net, pose_net, batch=2)


def test_manifest_describes_the_export(tiny_checkpoint, tmp_path):
    export_checkpoint(tiny_checkpoint, tmp_path, "onnx", opset=17, verify=False)
    manifest = json.loads((tmp_path / "export.json").read_text())
    assert manifest["input"]["width"] == 64 and manifest["input"]["height"] == 32
    assert manifest["train_camera"] == {"fx": 37.0, "fy": 37.0, "cx": 31.5, "cy": 15.5, "width": 64, "height": 32}
    assert manifest["pose"]["convention"] == POSE_CONVENTION == "(tx,ty,tz,rx,ry,rz), T_k_k1, R = Rz Ry Rx"
    assert manifest["depth"]["units"] == "metres"
    assert "fx_net / train_fx" in manifest["focal_normalisation"]
    assert manifest["opset"] == 17
    assert (tmp_path / "pose.onnx").is_file() and (tmp_path / "depth.onnx").is_file()
    assert "check" not in manifest


def test_onnx_refuses_other_sizes_clearly(tiny_checkpoint, tmp_path):
    export_checkpoint(tiny_checkpoint, tmp_path, "onnx", verify=False)
    models = OnnxModels.from_dir(tmp_path, threads=1)
    good, _ = random_frames(1, (64, 32))
    wrong, _ = random_frames(1, (60, 32))
    with pytest.raises(UndeepvoError, match=r"expects image of shape \(B, 3, 32, 64\).*got \(1, 3, 32, 60\)"):
        models.depth(wrong.numpy())
    with pytest.raises(UndeepvoError, match=r"frame_k1 of shape \(B, 3, 32, 64\).*got \(1, 3, 32, 60\)"):
        models.pose(good.numpy(), wrong.numpy())
    with pytest.raises(UndeepvoError, match="as many frames k as k\\+1"):
        models.pose(np.concatenate([good.numpy()] * 2), good.numpy())
    with pytest.raises(UndeepvoError, match=r"got \(3, 32, 64\)"):
        models.depth(good.numpy()[0])
    # Without the wrapper ONNX Runtime itself refuses, because H and W are fixed in the graph.
    with pytest.raises(Exception, match="(?i)invalid dimensions"):
        models.depth_session.run(None, {"image": wrong.numpy()})


@pytest.mark.filterwarnings("ignore:.*torch.jit.load.*:DeprecationWarning")
def test_torchscript_refuses_other_sizes_clearly(tiny_checkpoint, tmp_path):
    export_checkpoint(tiny_checkpoint, tmp_path, "torchscript", verify=False)
    wrong, _ = random_frames(2, (64, 30))
    good, _ = random_frames(2, (64, 32))
    with pytest.raises(UndeepvoError, match=r"expects image of shape \(B, 3, 32, 64\).*got \(2, 3, 30, 64\)"):
        TorchScriptModels.from_dir(tmp_path).depth(wrong.numpy())
    # The files on their own (plain torch.jit.load) carry the same check inside the graph.
    depth = torch.jit.load(str(tmp_path / "depth.pt"))
    pose = torch.jit.load(str(tmp_path / "pose.pt"))
    with pytest.raises(torch.jit.Error, match=r"ValueError: depth network expects \(B, 3, 32, 64\).*got \[2, 3, 30, 64\]"):
        depth(wrong)
    with pytest.raises(torch.jit.Error, match=r"ValueError: pose network expects \(B, 3, 32, 64\).*got \[2, 3, 30, 64\]"):
        pose(good, wrong)
    assert pose(good, good).shape == (2, 6)


def test_compare_with_pytorch_notices_a_different_network(tiny_checkpoint, tmp_path):
    export_checkpoint(tiny_checkpoint, tmp_path, "onnx", verify=False)
    engine = InferenceEngine.from_checkpoint(tiny_checkpoint)
    with torch.no_grad():
        engine.depth_net.heads["0"].bias.add_(1.0)  # shifts every finest-scale logit
        engine.pose_net.translation_head[-1].bias.add_(1.0)
    diffs = compare_with_pytorch(load_exported(tmp_path), engine.depth_net, engine.pose_net)
    assert diffs["depth_max_abs_diff"] > 1e-2 and diffs["pose_max_abs_diff"] > 1e-2


def test_missing_onnxruntime_is_a_clear_error(tiny_checkpoint, tmp_path, monkeypatch):
    export_checkpoint(tiny_checkpoint, tmp_path, "onnx", verify=False)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # makes `import onnxruntime` fail
    with pytest.raises(UndeepvoError, match=r"onnxruntime is not installed.*undeepvo\[export\]"):
        OnnxModels.from_dir(tmp_path)


def test_cli_export_end_to_end(tiny_checkpoint, tmp_path, capsys):
    for fmt, suffix in (("onnx", ".onnx"), ("torchscript", ".pt")):
        out = tmp_path / fmt
        assert main(["export", "--checkpoint", str(tiny_checkpoint), "--format", fmt, "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert f"exported {fmt}" in printed and "check against PyTorch" in printed
        assert (out / f"pose{suffix}").is_file() and (out / f"depth{suffix}").is_file()
        assert json.loads((out / "export.json").read_text())["backend"] == fmt


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--format", "onnx", "--opset", "99"], "--opset 99 is not supported"),
        (["--format", "torchscript", "--opset", "17"], "--opset applies to the onnx format only"),
    ],
)
def test_cli_export_bad_arguments(tiny_checkpoint, tmp_path, capsys, extra, message):
    assert main(["export", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "out"), *extra]) == 2
    assert message in capsys.readouterr().err


def test_cli_export_missing_checkpoint(tmp_path, capsys):
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "x")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
