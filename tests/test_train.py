"""Training mechanics: config, exact resume after SIGKILL, DDP on 2 CPU processes, NaN guard,
checkpoint safety."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time

import pytest
import torch

from undeepvo.config import resolve_config
from undeepvo.errors import CheckpointError, ConfigError, TrainingDiverged
from undeepvo.models.checkpoint import load_checkpoint
from undeepvo.training.trainer import BudgetPlan, Trainer, count_halvings, step_lr_factor, train

TINY = [
    "data.size=[64, 32]",
    "model.width=0.125",
    "train.batch_size=2",
    "train.threads=1",
    "train.log_every=1",
    "train.image_every=2",
    'data.train_sequences=["00"]',
    'data.val_sequences=["01"]',
    "train.val_frames=4",
]


def tiny(root, *extra):
    return resolve_config("cpu", overrides=[*TINY, f'data.root="{root}"', *extra])


def cli(*args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "undeepvo", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def params(path):
    models = load_checkpoint(path)["models"]
    return {f"{net}.{k}": v for net, sd in models.items() for k, v in sd.items()}


def test_config_overrides_and_errors(tmp_path):
    c = resolve_config("cpu", overrides=["train.batch_size=3", "data.size=[128, 64]", "train.precision=bf16"])
    assert c["train"]["batch_size"] == 3 and c["data"]["size"] == [128, 64] and c["model"]["width"] == 0.25
    assert resolve_config("paper")["data"]["size"] == [416, 128]
    with pytest.raises(ConfigError, match="unknown config key 'train.bach_size'"):
        resolve_config("cpu", overrides=["train.bach_size=3"])
    with pytest.raises(ConfigError, match="precision"):
        resolve_config("cpu", overrides=["train.precision=fp8"])
    bad = tmp_path / "bad.json"
    bad.write_text('{"train": {\n "lr": }\n}')
    with pytest.raises(ConfigError, match=r"bad.json:2"):
        resolve_config("cpu", config_file=bad)


def test_lr_schedule_halves_every_fifth():
    assert [step_lr_factor(s, 100) for s in (0, 19, 20, 39, 40, 99)] == [1, 1, 0.5, 0.5, 0.25, 0.5**4]


def test_counted_halvings_are_the_paper_schedule_for_a_fixed_length_and_never_undone():
    done = 0
    for step in range(1, 101):
        done = count_halvings(step, 100, done)
        assert 0.5**done == step_lr_factor(step, 100)
    assert count_halvings(50, 200, done=2) == 2  # lengthened 100 -> 200 at step 50: the LR stays at 1/4
    assert count_halvings(50, 100, done=1) == 2  # shortened: the halving now passed happens at once


def test_time_budget_follows_a_speed_change_late_in_the_run(monkeypatch):
    """The host slows from 0.47 to 0.55 s/step at step 3,000 of a 55-minute run (measured on the
    seed-0 acceptance run). A plan frozen at step 300 plans 6,638 steps here, and the run stops
    after 6,110 (92 %), its last halving at 87 % of them; replanning to the end lands the run on
    its plan, the last halving at 80 % of the steps the run really made."""
    import types

    from undeepvo.training import trainer as trainer_module

    clock = {"t": 0.0}
    monkeypatch.setattr(trainer_module, "time", types.SimpleNamespace(perf_counter=lambda: clock["t"]))
    plan = BudgetPlan(minutes=55, start_time=0.0)
    clock["t"] = 180.0  # compiling, inside the first step
    step, total, done, lrs, last_halving = 0, None, 0, [], None
    while not plan.over():
        clock["t"] += 0.47 if step < 3000 else 0.55
        step += 1
        total = plan.observe(step, total)
        new = count_halvings(step, total, done) if total else 0
        if new > done:
            last_halving = step
        done = new
        lrs.append(0.5**done)
        if total and step >= total:
            break
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))  # the LR never went back up
    assert done == 4 and abs(total - step) <= 2
    assert last_halving == pytest.approx(0.8 * step, rel=0.01)


def test_time_budget_is_replanned_after_the_slow_first_steps(tiny_kitti, tmp_path, monkeypatch):
    """A --minutes run plans its LR schedule from the first steps, which are the slowest. A fake
    clock (6 steps at 0.25 s, then 0.125 s) shows the plan is corrected while the LR is unchanged:
    planned from steps 3-6 alone, a 15 s budget would stop after 60 steps, at 8.5 s."""
    import types

    from undeepvo.training import trainer as trainer_module

    clock = {"t": 0.0, "steps": 0}
    monkeypatch.setattr(trainer_module, "time", types.SimpleNamespace(perf_counter=lambda: clock["t"]))
    original = Trainer.train_step

    def timed_step(self, batch):
        clock["steps"] += 1
        clock["t"] += 0.25 if clock["steps"] <= 6 else 0.125
        return original(self, batch)

    monkeypatch.setattr(Trainer, "train_step", timed_step)
    config = tiny(tiny_kitti, "train.val_every=0", "train.checkpoint_every=100000", "train.log_every=100000", "train.image_every=0")
    summary = train(config, tmp_path / "run", minutes=0.25, progress=False)
    # Re-planned at step 20 from the speed of steps 7-20: 20 + (15 - 3.25) / 0.125 = 114 steps,
    # which end exactly at the deadline (the replan at step 100 keeps that total).
    assert summary["total_steps"] == 114 and summary["step"] == 114


def test_short_run_writes_config_checkpoint_logs_and_validation(tiny_kitti, tmp_path):
    out = tmp_path / "run"
    summary = train(tiny(tiny_kitti), out, steps=3, progress=False)
    assert summary["step"] == 3
    saved = json.loads((out / "config.json").read_text())
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["config"] == saved and ckpt["step"] == 3
    assert {"optimizer", "scheduler", "scaler", "rng", "epoch", "epoch_step"} <= set(ckpt)
    assert any((out / "tensorboard").iterdir())
    val = summary["val"]
    assert val["frames"] == 4 and 0 <= val["abs_rel"] and "trans_ratio_median" in val
    ratios = [key for key in val if key.startswith("depth_ratio_")]
    assert ratios and all(val[key] > 0 for key in ratios)  # the far-band check of issue 9, while training


def test_sigkill_then_resume_matches_uninterrupted_run(tiny_kitti, tmp_path):
    common = ["--data", str(tiny_kitti), "--preset", "cpu", "--steps", "24", "--no-progress"]
    sets = [x for s in TINY + ["train.checkpoint_every=3", "train.val_every=0"] for x in ("--set", s)]
    reference = cli("train", *common, "--out", str(tmp_path / "ref"), *sets)
    killed = cli("train", *common, "--out", str(tmp_path / "killed"), *sets)
    ckpt = tmp_path / "killed" / "checkpoints" / "last.pt"
    deadline = time.time() + 120
    while not ckpt.exists() and killed.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert killed.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    step_at_kill = load_checkpoint(ckpt)["step"]
    assert 0 < step_at_kill < 24
    resumed = cli("train", "--out", str(tmp_path / "killed"), "--resume", "--steps", "24", "--no-progress")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert json.loads(out)["step"] == 24
    _, err = reference.communicate(timeout=300)
    assert reference.returncode == 0, err
    a, b = params(tmp_path / "ref" / "checkpoints" / "last.pt"), params(ckpt)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs after resume from step {step_at_kill}"


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, capsys):
    from undeepvo.cli import main

    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_nan_guard_skips_then_stops_and_keeps_last_good_checkpoint(tiny_kitti, tmp_path):
    out = tmp_path / "nan"
    config = tiny(tiny_kitti, "train.max_bad_steps=3", "train.checkpoint_every=2", "train.val_every=0")
    trainer = Trainer(config, out, progress=False)
    trainer.run(steps=2)
    good = load_checkpoint(out / "checkpoints" / "last.pt")
    assert good["step"] == 2

    trainer = Trainer(config, out, resume=True, progress=False)
    real = trainer.step_fn.compute_loss

    def nan_loss(batch):
        total, terms, visuals, depths = real(batch)
        return total * float("nan"), terms, visuals, depths

    trainer.step_fn.compute_loss = nan_loss  # the step the trainer runs (training/step.py)
    with pytest.warns(RuntimeWarning, match="non-finite"), pytest.raises(TrainingDiverged, match="3 consecutive non-finite"):
        trainer.run(steps=10)
    kept = load_checkpoint(out / "checkpoints" / "last.pt")
    assert kept["step"] == 2
    for k, v in good["models"]["depth"].items():
        assert torch.equal(v, kept["models"]["depth"][k])


class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {_Exploit.marker}",))


def test_loading_a_malicious_checkpoint_executes_nothing(tmp_path):
    _Exploit.marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"format": "undeepvo-checkpoint", "payload": _Exploit()}, f)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(path)
    assert not _Exploit.marker.exists()
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not an undeepvo checkpoint"):
        load_checkpoint(other)


DDP_WORKER = r"""
import os, sys, json, torch
from undeepvo.config import resolve_config
from undeepvo.training.trainer import Trainer
from undeepvo.training.distributed import cleanup
config = resolve_config("cpu", overrides=json.loads(sys.argv[1]))
trainer = Trainer(config, sys.argv[2], progress=False)
assert trainer.dist.world_size == 2, trainer.dist
trainer.run(steps=3)
# Parameters, not buffers: BatchNorm statistics are per rank by design (DDP broadcasts rank 0's
# at every forward, and rank 0 writes the checkpoint).
state = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
torch.save(state, os.path.join(sys.argv[2], f"rank{trainer.dist.rank}.pt"))
cleanup(trainer.dist)
"""


@pytest.mark.slow
def test_ddp_two_cpu_processes_keep_parameters_identical(tiny_kitti, tmp_path):
    worker = tmp_path / "worker.py"
    worker.write_text(DDP_WORKER)
    out = tmp_path / "ddp"
    overrides = [*TINY, f'data.root="{tiny_kitti}"', "train.val_every=0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(worker), json.dumps(overrides), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0 = torch.load(out / "rank0.pt", weights_only=True)
    r1 = torch.load(out / "rank1.pt", weights_only=True)
    assert r0.keys() == r1.keys()
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"{k} differs between ranks"
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["step"] == 3
    # The ranks trained (parameters moved away from the common initialisation).
    from undeepvo.models.undeepvo import UnDeepVO

    torch.manual_seed(ckpt["config"]["train"]["seed"])
    fresh = dict(UnDeepVO(ckpt["config"]).named_parameters())
    assert any(not torch.equal(fresh[k], r0[k]) for k in r0)
