"""The training budget goes to training (issue 38, part 3): validation leaves the networks' layout
alone, the compile cache is kept in a folder that outlives /tmp, and the time to the first step is
recorded."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from undeepvo.config import resolve_config
from undeepvo.training.step import (
    COMPILE_CACHE_ENV,
    compile_cache_dir,
    use_compile_cache,
)
from undeepvo.training.trainer import Trainer

TINY = ["data.size=[64, 32]", "model.width=0.125", "train.batch_size=2", "train.threads=1",
        'data.train_sequences=["00"]', 'data.val_sequences=["01"]', "train.val_frames=4", "train.image_every=0"]


def _conv_weights(model):
    return [p for p in model.parameters() if p.ndim == 4 and p.shape[2] * p.shape[3] > 1]


def test_validation_keeps_the_channels_last_layout_of_the_training_networks(tiny_kitti, tmp_path):
    config = resolve_config("cpu", overrides=[*TINY, f"data.root={json.dumps(str(tiny_kitti))}", "train.channels_last=true"])
    trainer = Trainer(config, tmp_path / "run", device="cpu", progress=False)
    weights = _conv_weights(trainer.model)
    assert weights and all(w.is_contiguous(memory_format=torch.channels_last) for w in weights)
    metrics = trainer.validate()
    assert metrics["frames"] == 4 and metrics["abs_rel"] == metrics["abs_rel"]  # scored, not NaN
    # Before the fix the engine moved the live networks to NCHW: later steps ran slower, and a
    # compiled step recompiled for the new strides.
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in _conv_weights(trainer.model))
    assert trainer.model.training


def test_validation_is_the_same_in_either_layout(tiny_kitti, tmp_path):
    results = []
    for layout in ("false", "true"):
        config = resolve_config("cpu", overrides=[*TINY, f"data.root={json.dumps(str(tiny_kitti))}",
                                                  f"train.channels_last={layout}"])
        trainer = Trainer(config, tmp_path / f"run_{layout}", device="cpu", progress=False)
        results.append(trainer.validate())
    for key in ("abs_rel", "rmse", "trans_err_m"):
        assert abs(results[0][key] - results[1][key]) <= 1e-4 * max(1.0, abs(results[0][key])), key


def test_compile_cache_folder_defaults_to_the_user_cache_and_follows_the_setting(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache_dir() == tmp_path / "xdg" / "undeepvo" / "inductor"
    assert compile_cache_dir(str(tmp_path / "mine")) == tmp_path / "mine"
    monkeypatch.setenv(COMPILE_CACHE_ENV, "placeholder")  # recorded, so the test's own setting is undone after it
    monkeypatch.delenv(COMPILE_CACHE_ENV)
    assert use_compile_cache(str(tmp_path / "mine")) == tmp_path / "mine"
    assert (tmp_path / "mine").is_dir()
    import os

    assert os.environ[COMPILE_CACHE_ENV] == str(tmp_path / "mine")


def test_an_inductor_cache_set_in_the_environment_wins(monkeypatch, tmp_path):
    monkeypatch.setenv(COMPILE_CACHE_ENV, str(tmp_path / "env"))
    assert use_compile_cache(str(tmp_path / "config")) == tmp_path / "env"
    assert not (tmp_path / "config").exists()


def test_summary_records_the_time_to_the_first_step(tiny_kitti, tmp_path):
    config = resolve_config("cpu", overrides=[*TINY, f"data.root={json.dumps(str(tiny_kitti))}", "train.val_every=0"])
    summary = Trainer(config, tmp_path / "run", device="cpu", progress=False).run(steps=2)
    assert 0 < summary["first_step_seconds"] <= summary["seconds"]
    assert summary["compile_cache"] is None  # eager: no cache folder touched
    stored = json.loads(Path(summary["checkpoint"]).parent.parent.joinpath("summary.json").read_text())
    assert stored["first_step_seconds"] == summary["first_step_seconds"]


def test_torchs_default_cache_folder_in_the_environment_is_replaced(monkeypatch, tmp_path):
    # Inductor writes its default folder (/tmp/torchinductor_$USER) into the environment by itself.
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv(COMPILE_CACHE_ENV, default_cache_dir())
    assert use_compile_cache(str(tmp_path / "config")) == tmp_path / "config"
