"""SIGINT / SIGTERM stop training after the current step with a checkpoint, and a full disk while
checkpointing keeps the previous checkpoint (issue 15, case 3 and the full-disk case).

In process, a patched step sends the signal at a known step, so the stop step is exact and the
resumed run can be compared bit for bit with one that was never interrupted. As subprocesses,
real signals from outside (the CLI's exit codes 130 / 143 and its one line), and under
``torch.distributed.run`` with 2 gloo processes, where only one rank receives the signal and both
must stop after the same step. The tests print the step numbers they saw (``pytest -s``).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from conftest import make_tiny_kitti
from undeepvo.config import resolve_config
from undeepvo.errors import CheckpointError, Interrupted
from undeepvo.models import checkpoint as checkpoint_module
from undeepvo.models.checkpoint import load_checkpoint, save_checkpoint
from undeepvo.training.interrupt import REPEAT_GRACE_S, StopSignals, exit_code
from undeepvo.training.trainer import Trainer

TINY = ["data.size=[64, 32]", "model.width=0.125", "train.batch_size=2", "train.threads=1", "train.compile=false",
        "train.val_every=0", "train.log_every=1000", "train.image_every=0", "train.checkpoint_every=1000",
        'data.train_sequences=["00", "01"]', "data.val_sequences=[]"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_tiny_kitti(tmp_path_factory.mktemp("tiny") / "data", frames=8)


def tiny(root: Path) -> dict:
    return resolve_config("cpu", overrides=[*TINY, f'data.root="{root}"'])


def params(path: Path) -> dict:
    models = load_checkpoint(path)["models"]
    return {f"{net}.{k}": v for net, sd in models.items() for k, v in sd.items()}


def assert_same_weights(a: Path, b: Path) -> None:
    pa, pb = params(a), params(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        assert torch.equal(pa[key], pb[key]), f"{key} differs"


def signal_during_step(monkeypatch, signum: int, step: int, rank: int | None = None) -> None:
    """Make the process send itself ``signum`` while it computes step ``step`` (1-based)."""
    original = Trainer.train_step

    def step_then_signal(self, batch):
        result = original(self, batch)
        if self.step == step - 1 and (rank is None or self.dist.rank == rank):
            os.kill(os.getpid(), signum)
        return result

    monkeypatch.setattr(Trainer, "train_step", step_then_signal)


# ---------------------------------------------------------------------------------------------
# The handler
# ---------------------------------------------------------------------------------------------


def test_stop_signals_record_restore_and_a_late_repeat_aborts():
    assert (exit_code(signal.SIGINT), exit_code(signal.SIGTERM)) == (130, 143)
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as signals:
        assert signals.received is None
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # the same request twice (terminal + torchrun): ignored
        assert signals.received == signal.SIGTERM
        time.sleep(REPEAT_GRACE_S + 0.05)
        with pytest.raises(KeyboardInterrupt):  # asked again later: stop now
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
    assert signal.getsignal(signal.SIGTERM) is before


# ---------------------------------------------------------------------------------------------
# One process
# ---------------------------------------------------------------------------------------------


def test_sigint_finishes_the_step_checkpoints_and_resumes_exactly(data, tmp_path, monkeypatch):
    config = tiny(data)
    reference = tmp_path / "reference"
    Trainer(config, reference, progress=False).run(steps=10)

    out = tmp_path / "interrupted"
    with monkeypatch.context() as patch:
        signal_during_step(patch, signal.SIGINT, step=4)
        with pytest.raises(Interrupted) as info:
            Trainer(config, out, progress=False).run(steps=10)
    assert info.value.exit_code == 130
    assert "interrupted by SIGINT: stopped after step 4 of 10" in str(info.value) and "--resume" in str(info.value)
    ckpt = out / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt)["step"] == 4
    assert not (out / "summary.json").exists()  # an interrupted run does not look finished
    print(f"\n1 process, SIGINT during step 4: stopped after step {load_checkpoint(ckpt)['step']}, resumed to 10")

    summary = Trainer(None, out, resume=True, progress=False).run(steps=10)
    assert summary["step"] == 10
    assert_same_weights(reference / "checkpoints" / "last.pt", ckpt)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_real_signal_from_outside_gives_its_exit_code_one_line_and_a_resumable_checkpoint(data, tmp_path, signum):
    out = tmp_path / "run"
    sets = [arg for item in TINY for arg in ("--set", item)]
    argv = [sys.executable, "-m", "undeepvo", "train", "--data", str(data), "--preset", "cpu", "--out", str(out),
            "--steps", "100000", "--no-progress", *sets]
    proc = subprocess.Popen(argv, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "config.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(1.0)  # a few steps
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    lines = err.strip().splitlines()
    assert proc.returncode == 128 + signum and len(lines) == 1, err
    name = signal.Signals(signum).name
    assert lines[0].startswith(f"undeepvo train: interrupted by {name}: stopped after step ")
    step = int(lines[0].split("stopped after step ")[1].split()[0])
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == step
    print(f"\n1 process, {name} from outside: exit {proc.returncode}, stopped after step {step}")
    if signum == signal.SIGTERM:
        resumed = subprocess.run([sys.executable, "-m", "undeepvo", "train", "--out", str(out), "--resume",
                                  "--steps", str(step + 2), "--no-progress"], env=ENV, capture_output=True, text=True,
                                 timeout=120)
        assert resumed.returncode == 0, resumed.stderr
        assert json.loads(resumed.stdout)["step"] == step + 2


# ---------------------------------------------------------------------------------------------
# torchrun, 2 gloo processes
# ---------------------------------------------------------------------------------------------

DDP_WORKER = textwrap.dedent(r"""
    import json, os, signal, sys
    from pathlib import Path
    from undeepvo.config import resolve_config
    from undeepvo.errors import Interrupted
    from undeepvo.training.trainer import Trainer
    from undeepvo.training.distributed import cleanup

    overrides, out, mode, steps = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
    if mode == "signal":  # only rank 1 receives SIGTERM, during step 3
        original = Trainer.train_step
        def step_then_signal(self, batch):
            result = original(self, batch)
            if self.step == 2 and self.dist.rank == 1:
                os.kill(os.getpid(), signal.SIGTERM)
            return result
        Trainer.train_step = step_then_signal
    config = None if mode == "resume" else resolve_config("cpu", overrides=overrides)
    trainer = Trainer(config, out, resume=mode == "resume", progress=False)
    record = {"rank": trainer.dist.rank}
    try:
        record["step"] = trainer.run(steps=steps)["step"]
    except Interrupted as exc:
        record.update(step=trainer.step, exit_code=exc.exit_code, message=str(exc))
    Path(out, f"rank{trainer.dist.rank}.{mode}.json").write_text(json.dumps(record))
    cleanup(trainer.dist)
""")


def torchrun(*args, timeout=300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *map(str, args)]
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_under_torchrun_one_ranks_signal_stops_both_after_the_same_step_and_resume_is_exact(data, tmp_path):
    worker = tmp_path / "worker.py"
    worker.write_text(DDP_WORKER)
    overrides = json.dumps([*TINY, f'data.root="{data}"'])
    for out, mode in ((tmp_path / "reference", "plain"), (tmp_path / "interrupted", "signal")):
        proc = torchrun(worker, overrides, out, mode, 6)
        assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((tmp_path / "interrupted" / f"rank{r}.signal.json").read_text()) for r in (0, 1)]
    assert [r["step"] for r in ranks] == [3, 3]  # rank 0 got no signal, and stopped with rank 1
    assert all(r["exit_code"] == 143 and "(all 2 ranks)" in r["message"] for r in ranks)
    ckpt = tmp_path / "interrupted" / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt)["step"] == 3
    print(f"\n2 gloo processes, SIGTERM to rank 1 during step 3: rank 0 stopped after step {ranks[0]['step']}, "
          f"rank 1 after step {ranks[1]['step']}; resumed to 6")
    proc = torchrun(worker, overrides, tmp_path / "interrupted", "resume", 6)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "interrupted" / "rank0.resume.json").read_text())["step"] == 6
    assert_same_weights(tmp_path / "reference" / "checkpoints" / "last.pt", ckpt)


@pytest.mark.slow
def test_sigint_to_torchrun_reaches_both_workers_which_report_the_same_step(data, tmp_path):
    out = tmp_path / "run"
    sets = [arg for item in TINY for arg in ("--set", item)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "undeepvo",
           "train", "--data", str(data), "--preset", "cpu", "--out", str(out), "--steps", "100000", "--no-progress",
           *sets]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while not (out / "config.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)  # the agent forwards it to both workers
    _, err = proc.communicate(timeout=120)
    lines = [line for line in err.splitlines() if "undeepvo train: interrupted by SIGINT" in line]
    assert len(lines) == 2, err[-3000:]
    steps = {int(line.split("stopped after step ")[1].split()[0]) for line in lines}
    assert len(steps) == 1, lines  # both ranks stopped after the same step
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == steps.pop()
    print(f"\n2 gloo processes, SIGINT to torchrun: {lines[0].split(': ', 1)[1]}")


# ---------------------------------------------------------------------------------------------
# A full disk while checkpointing
# ---------------------------------------------------------------------------------------------


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_failing_checkpoint_write_keeps_the_previous_checkpoint(data, tmp_path, monkeypatch):
    config = resolve_config("cpu", overrides=[*TINY, f'data.root="{data}"', "train.checkpoint_every=2"])
    out = tmp_path / "run"
    Trainer(config, out, progress=False).run(steps=2)
    ckpt = out / "checkpoints" / "last.pt"
    before = sha(ckpt)

    def disk_full(payload, f):  # half a file written, then the disk is full
        f.write(b"\x00" * 4096)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(checkpoint_module.torch, "save", disk_full)
    with pytest.raises(CheckpointError, match=r"could not write the checkpoint \(No space left on device\); "
                                              r"the previous checkpoint is kept"):
        Trainer(None, out, resume=True, progress=False).run(steps=4)
    monkeypatch.undo()
    assert sha(ckpt) == before and load_checkpoint(ckpt)["step"] == 2
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["last.pt"]  # no temp file left


FSIZE_SCRIPT = textwrap.dedent(r"""
    import resource, signal, sys
    from undeepvo.errors import CheckpointError
    from undeepvo.models.checkpoint import load_checkpoint, save_checkpoint
    path = sys.argv[1]
    payload = load_checkpoint(path)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    limit = int(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    try:
        save_checkpoint(path, {k: v for k, v in payload.items() if k not in ("format", "format_version")})
    except CheckpointError as exc:
        print(exc)
        sys.exit(3)
""")


def test_a_file_size_limit_during_a_real_write_keeps_the_previous_checkpoint(tmp_path):
    """The kernel refuses the write (RLIMIT_FSIZE, EFBIG): a real failing write, not a patched one."""
    from undeepvo.geometry.camera import Camera
    from undeepvo.models import build_models
    from undeepvo.models.checkpoint import save_model_checkpoint

    config = resolve_config("cpu", overrides=["data.size=[64, 32]", "model.width=0.125"])
    ckpt = save_model_checkpoint(tmp_path / "last.pt", config, *build_models(config), Camera(37, 37, 31.5, 15.5, 64, 32))
    before, size = sha(ckpt), ckpt.stat().st_size
    script = tmp_path / "fill.py"
    script.write_text(FSIZE_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(ckpt), str(size // 2)], env=ENV, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "could not write the checkpoint (File too large); the previous checkpoint is kept" in proc.stdout
    assert sha(ckpt) == before and load_checkpoint(ckpt)["step"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fill.py", "last.pt"]


def test_save_checkpoint_into_a_file_path_is_a_checkpoint_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="could not write the checkpoint"):
        save_checkpoint(tmp_path / "file" / "last.pt", {"config": {}, "models": {}})
