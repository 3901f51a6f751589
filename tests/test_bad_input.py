"""Issue 15, case by case: nothing a user owns is ever destroyed, and every bad value gets one line.

A data-loss test compares every byte of the user's files before and after. A message test checks
the exit code, that stderr is exactly one line, and what that line says. SIGINT/SIGTERM and the
full-disk checkpoint are in ``test_interrupt.py``; every command against every hostile path is in
``test_paths_property.py``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_tiny_kitti
from undeepvo.cli import main
from undeepvo.data.kitti import write_image, write_poses
from undeepvo.models.checkpoint import load_checkpoint

TINY = ["data.size=[64, 32]", "model.width=0.125", "train.batch_size=2", "train.threads=1", "train.compile=false",
        "train.val_every=0", "train.log_every=1", 'data.train_sequences=["00"]', "data.val_sequences=[]"]
SETS = [arg for item in TINY for arg in ("--set", item)]


def tree(root: Path) -> dict:
    """``{relative path: sha256}`` of every file under ``root`` (folders as None)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(root.rglob("*"))}


def run(argv, capsys) -> tuple[int, str, str]:
    """``undeepvo ARGV`` in process: exit code, stdout, and stderr, which must be one line."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()] + [str(w.message) for w in caught]
    if code != 0:
        assert len(lines) == 1, f"stderr of undeepvo {' '.join(map(str, argv))} is not one line: {lines}"
    return code, out, lines[0] if lines else ""


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_tiny_kitti(tmp_path_factory.mktemp("tiny") / "data", sequences=("00",), frames=6)


@pytest.fixture(scope="module")
def trained_run(data, tmp_path_factory) -> Path:
    """A finished 2-step run (with TensorBoard events), trained once for the module."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["train", "--data", str(data), "--preset", "cpu", "--out", str(out), "--steps", "2", "--no-progress",
                 *SETS]) == 0
    return out


# ---------------------------------------------------------------------------------------------
# The data-loss cases
# ---------------------------------------------------------------------------------------------


def real_dataset(root: Path, frames: int = 20) -> Path:
    """``root/sequences/00`` with ``frames`` PNGs, calib.txt and poses/00.txt: the user's own data."""
    rng = np.random.default_rng(7)
    (root / "sequences" / "00" / "image_2").mkdir(parents=True)
    (root / "poses").mkdir(exist_ok=True)
    for k in range(frames):
        write_image(root / "sequences" / "00" / "image_2" / f"{k:06d}.png", rng.integers(0, 256, (32, 64, 3), np.uint8))
    (root / "sequences" / "00" / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    write_poses(root / "poses" / "00.txt", np.tile(np.eye(4), (frames, 1, 1)))
    return root


def test_1_synth_refuses_a_dataset_it_did_not_make(tmp_path, capsys):
    v = real_dataset(tmp_path / "v")
    before = tree(v)
    code, _, err = run(["synth", "--out", v, "--sequences", "00", "--frames", "3", "--size", "64x32"], capsys)
    assert code == 2 and "not an undeepvo synthetic dataset" in err and "--force" in err
    assert tree(v) == before


def test_1_synth_never_overwrites_a_sequence_its_manifest_does_not_list(tmp_path, capsys):
    from undeepvo.synth.writer import synthesize

    root = tmp_path / "v"
    synthesize(root, sequences=["01"], frames=2, size=(32, 16), progress=False)
    real_dataset(root)  # the user adds their own sequence 00 beside the synthetic 01
    before = tree(root)
    code, _, err = run(["synth", "--out", root, "--sequences", "00", "--frames", "2", "--size", "32x16"], capsys)
    assert code == 2 and "sequences/00" in err and "synth.json does not list it" in err
    assert tree(root) == before
    # An interrupted synth (no manifest yet, only its partial marker) is still recognised as ours.
    (root / "synth.json").rename(root / "synth.partial.json")
    code, _, _ = run(["synth", "--out", root, "--sequences", "01", "--frames", "2", "--size", "32x16"], capsys)
    assert code == 0 and (root / "synth.json").is_file() and not (root / "synth.partial.json").exists()


def test_1_synth_force_writes_into_a_foreign_folder(tmp_path, capsys):
    v = tmp_path / "v"
    v.mkdir()
    (v / "notes.txt").write_text("mine\n")
    code, _, _ = run(["synth", "--out", v, "--sequences", "00", "--frames", "2", "--size", "32x16", "--force"], capsys)
    assert code == 0 and (v / "synth.json").is_file() and (v / "notes.txt").read_text() == "mine\n"


def test_2_train_refuses_an_existing_run_and_names_resume_and_overwrite(data, trained_run, capsys):
    before = tree(trained_run)
    code, _, err = run(["train", "--data", data, "--preset", "cpu", "--out", trained_run, "--steps", "1",
                        "--no-progress", *SETS], capsys)
    assert code == 2 and "--resume" in err and "--overwrite" in err and "step 2" in err
    assert tree(trained_run) == before


def test_2_train_overwrite_replaces_the_run_and_its_tensorboard_events(data, trained_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    (run_dir / "my_notes.txt").write_text("keep me\n")
    old_events = {p.name for p in (run_dir / "tensorboard").iterdir()}
    code, _, _ = run(["train", "--data", data, "--preset", "cpu", "--out", run_dir, "--steps", "1", "--no-progress",
                      "--overwrite", *SETS], capsys)
    assert code == 0 and load_checkpoint(run_dir / "checkpoints" / "last.pt")["step"] == 1
    assert not old_events & {p.name for p in (run_dir / "tensorboard").iterdir()}  # no events of the old run
    assert (run_dir / "my_notes.txt").read_text() == "keep me\n"  # only the run's own files were replaced
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine\n")
    code, _, err = run(["train", "--data", data, "--preset", "cpu", "--out", foreign, "--overwrite", *SETS], capsys)
    assert code == 2 and "not a training run folder" in err and (foreign / "thesis.tex").read_text() == "mine\n"


@pytest.mark.parametrize("item, key", [
    ("train.checkpoint_every=0", "train.checkpoint_every"),
    ("train.log_every=0", "train.log_every"),
    ("train.lr=-1", "train.lr"),
    ("train.lr=nan", "train.lr"),
    ("train.lr=NaN", "train.lr"),
    ("train.lr=inf", "train.lr"),
    ("train.lr=null", "train.lr"),
    ("model.width=abc", "model.width"),
    ("train.batch_size=2.5", "train.batch_size"),
    ("train.compile=1", "train.compile"),
    ("data.size=[64]", "data.size"),
    ("data.flip_prob=1.5", "data.flip_prob"),
    ("model.min_depth=1000", "model.min_depth"),  # above max_depth of every preset (cpu: 400)
    ("model.pose_head_activation=tanh", "model.pose_head_activation"),
])
def test_4_bad_set_values_are_refused_before_anything_is_written(data, tmp_path, capsys, item, key):
    out = tmp_path / "run"
    code, _, err = run(["train", "--data", data, "--preset", "cpu", "--out", out, *SETS, "--set", item], capsys)
    assert code == 2 and err.startswith(f"undeepvo train: error: {key} must be")
    assert not out.exists()


def test_4_every_config_key_has_a_schema_entry():
    from undeepvo.config import DEFAULT_CONFIG, SCHEMA, resolve_config

    assert {s: set(v) for s, v in SCHEMA.items()} == {s: set(v) for s, v in DEFAULT_CONFIG.items()}
    null_switches_off = {"train.grad_clip"}  # documented: None disables clipping
    for section, values in SCHEMA.items():  # null allowed exactly where the default is None
        for key, spec in values.items():
            expected = DEFAULT_CONFIG[section][key] is None or f"{section}.{key}" in null_switches_off
            assert spec.nullable == expected, f"{section}.{key}"
    for preset in ("paper", "cpu"):
        resolve_config(preset)  # the defaults pass their own schema


def infer_argv(source, checkpoint, out):
    return ["infer", source, "--checkpoint", checkpoint, "--out", out, "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def checkpoint(trained_run) -> Path:
    return trained_run / "checkpoints" / "last.pt"


def test_5_a_failed_infer_leaves_the_earlier_result_untouched(data, checkpoint, tmp_path, capsys):
    out = tmp_path / "X"
    assert run(infer_argv(data / "sequences" / "00", checkpoint, out), capsys)[0] == 0  # "another sequence"
    before = tree(out)
    broken = tmp_path / "broken" / "sequences" / "07"
    shutil.copytree(data / "sequences" / "00", broken)
    png = broken / "image_2" / "000004.png"
    png.write_bytes(png.read_bytes()[:120])  # its header still reads; the pixels fail at frame 4
    code, _, err = run(infer_argv(broken, checkpoint, out), capsys)
    assert code == 2 and "000004.png" in err
    assert tree(out) == before  # the old result, complete, no new depth maps among its files
    assert json.loads((out / "infer.json").read_text())["status"] == "complete"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X", "broken"]  # no temporary folder left


def test_5_ctrl_c_during_infer_leaves_no_partial_result(data, checkpoint, tmp_path, monkeypatch, capsys):
    from undeepvo.inference import odometry

    out = tmp_path / "X"
    assert run(infer_argv(data / "sequences" / "00", checkpoint, out), capsys)[0] == 0
    before = tree(out)
    written = []

    def interrupted_after_two(depth_dir, png_dir, stem, depth):
        if len(written) == 2:
            raise KeyboardInterrupt
        written.append(stem)

    monkeypatch.setattr(odometry, "_write_depth_frame", interrupted_after_two)
    code, _, err = run(infer_argv(data / "sequences" / "00", checkpoint, out), capsys)
    assert code == 130 and err == "undeepvo infer: interrupted by SIGINT"
    assert tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["X"]


def test_5_a_rerun_replaces_the_whole_result(data, checkpoint, tmp_path, capsys):
    out = tmp_path / "X"
    assert run(infer_argv(data / "sequences" / "00", checkpoint, out), capsys)[0] == 0
    (out / "depth" / "999999.npy").write_bytes(b"stale")
    assert run([*infer_argv(data / "sequences" / "00", checkpoint, out), "--max-frames", "3"], capsys)[0] == 0
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy", "000001.npy", "000002.npy"]
    meta = json.loads((out / "infer.json").read_text())
    assert meta["status"] == "complete" and meta["paths"]["poses"] == str(out / "poses.txt")
    (out / "my_notes.txt").write_text("mine\n")  # a folder the user added to is no longer only ours
    before = tree(out)
    code, _, err = run(infer_argv(data / "sequences" / "00", checkpoint, out), capsys)
    assert code == 2 and "not an earlier `undeepvo infer` output" in err and tree(out) == before


@pytest.mark.parametrize("flag", ["--json", "--html", "--plots"])
def test_6_eval_odom_refuses_an_output_that_is_an_input(tmp_path, capsys, flag):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5.0)
    write_poses(tmp_path / "g.txt", poses)
    write_poses(tmp_path / "e.txt", poses * 1.01)
    before = tree(tmp_path)
    code, out, err = run(["eval", "odom", "--gt", tmp_path / "g.txt", "--est", tmp_path / "e.txt",
                          flag, tmp_path / "g.txt"], capsys)
    assert code == 2 and "is also the input --gt" in err and out == ""  # refused before any work
    assert tree(tmp_path) == before


def test_7_infer_refuses_its_input_folder_as_out(data, checkpoint, tmp_path, capsys):
    frames = tmp_path / "frames"
    shutil.copytree(data / "sequences" / "00" / "image_2", frames)
    before = tree(frames)
    code, _, err = run([*infer_argv(frames, checkpoint, frames), "--intrinsics", "37,37,31.5,15.5"], capsys)
    assert code == 2 and "is also the input SOURCE" in err and tree(frames) == before
    code, _, err = run([*infer_argv(frames, checkpoint, tmp_path), "--intrinsics", "37,37,31.5,15.5"], capsys)
    assert code == 2 and "holds the input SOURCE" in err and tree(frames) == before


# ---------------------------------------------------------------------------------------------
# Tracebacks and unclear messages
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("content, reason", [(b"", "(empty file)"), (None, "(truncated or corrupt: the file ends early)")])
def test_an_empty_or_truncated_checkpoint_is_one_line_everywhere(data, checkpoint, tmp_path, capsys, content, reason):
    bad_run = tmp_path / "run"
    (bad_run / "checkpoints").mkdir(parents=True)
    bad = bad_run / "checkpoints" / "last.pt"
    bad.write_bytes(checkpoint.read_bytes()[:1000] if content is None else content)
    for argv in (["train", "--out", bad_run, "--resume", "--no-progress"],
                 infer_argv(data / "sequences" / "00", bad, tmp_path / "o"),
                 ["export", "--checkpoint", bad, "--out", tmp_path / "e"]):
        code, _, err = run(argv, capsys)
        assert code == 2 and err.endswith(f"{bad}: not a loadable checkpoint {reason}")


def test_a_refused_pickle_says_it_is_not_trusted_and_never_suggests_weights_only_false(tmp_path, capsys):
    import os

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "undeepvo-checkpoint", "config": {}, "models": Exploit()}, evil)
    code, _, err = run(["export", "--checkpoint", evil, "--out", tmp_path / "e"], capsys)
    assert code == 2 and "not a trusted undeepvo checkpoint" in err and "posix.system" in err
    assert "weights_only" not in err and not (tmp_path / "pwned").exists()


def test_resume_stores_absolute_paths_relocates_with_data_and_refuses_ignored_flags(data, tmp_path, monkeypatch,
                                                                                   capsys):
    moved_from = tmp_path / "d"
    shutil.copytree(data, moved_from)
    monkeypatch.chdir(tmp_path)
    assert run(["train", "--data", "d", "--preset", "cpu", "--out", "run", "--steps", "2", "--no-progress", *SETS],
               capsys)[0] == 0
    stored = json.loads(Path("run/config.json").read_text())["data"]["root"]
    assert stored == str(moved_from.resolve())  # absolute although --data was relative
    for extra, flags in ((["--preset", "cpu"], "--preset"), (["--set", "train.lr=0.1"], "--set"),
                         (["--config", "c.json"], "--config")):
        code, _, err = run(["train", "--out", "run", "--resume", *extra], capsys)
        assert code == 2 and f"{flags} would be ignored" in err
    moved_from.rename(tmp_path / "elsewhere")
    monkeypatch.chdir(tmp_path / "elsewhere")  # resumed from another working directory
    code, _, err = run(["train", "--out", tmp_path / "run", "--resume", "--steps", "3", "--no-progress"], capsys)
    assert code == 2 and "the dataset of this run is not there" in err and "--data" in err
    code, out, _ = run(["train", "--out", tmp_path / "run", "--resume", "--steps", "3", "--data", ".",
                        "--no-progress"], capsys)
    assert code == 0 and json.loads(out)["step"] == 3
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"]["root"] == str(tmp_path / "elsewhere")


def test_eval_json_onto_a_folder_prints_nothing_and_leaves_no_temp_file(tmp_path, capsys):
    poses = np.tile(np.eye(4), (5, 1, 1))
    write_poses(tmp_path / "g.txt", poses)
    write_poses(tmp_path / "e.txt", poses)
    (tmp_path / "results").mkdir()
    code, out, err = run(["eval", "odom", "--gt", tmp_path / "g.txt", "--est", tmp_path / "e.txt",
                          "--json", tmp_path / "results"], capsys)
    assert code == 2 and "--json is a folder" in err and out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.txt", "g.txt", "results"]
    assert not any((tmp_path / "results").iterdir())


def test_eval_rewrites_its_own_earlier_json(tmp_path, capsys):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5.0)
    write_poses(tmp_path / "g.txt", poses)
    write_poses(tmp_path / "e.txt", poses)
    argv = ["eval", "odom", "--gt", tmp_path / "g.txt", "--est", tmp_path / "e.txt", "--json", tmp_path / "r.json"]
    assert run(argv, capsys)[0] == 0
    assert "undeepvo_version" in json.loads((tmp_path / "r.json").read_text())
    assert run(argv, capsys)[0] == 0  # its own file is replaced; a foreign one is not (property test)


def test_a_text_file_as_infer_input_is_not_a_video(checkpoint, tmp_path, capsys):
    notes = tmp_path / "frames.txt"
    notes.write_text("000000.png\n")
    code, _, err = run(infer_argv(notes, checkpoint, tmp_path / "o"), capsys)
    assert code == 2 and "not a video or an image folder" in err and "imageio" not in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_without_a_gpu_and_fp16_on_the_cpu_are_one_line_each(data, checkpoint, tmp_path, capsys):
    code, _, err = run(["train", "--data", data, "--preset", "cpu", "--out", tmp_path / "a", "--device", "cuda",
                        *SETS], capsys)
    assert code == 2 and "no CUDA device is available" in err
    code, _, err = run([*infer_argv(data / "sequences" / "00", checkpoint, tmp_path / "b")[:-3], "--device", "cuda"],
                       capsys)
    assert code == 2 and "CUDA is not available" in err
    code, _, err = run(["train", "--data", data, "--preset", "cpu", "--out", tmp_path / "c", "--device", "cpu",
                        *SETS, "--set", "train.precision=fp16"], capsys)
    assert code == 2 and "fp16 needs a CUDA GPU" in err
    assert not any((tmp_path / name).exists() for name in "abc")


def test_a_trajectory_shorter_than_100_m_says_why_t_rel_is_na(tmp_path, capsys):
    poses = np.tile(np.eye(4), (40, 1, 1))
    poses[:, 2, 3] = np.arange(40.0)  # 39 m
    write_poses(tmp_path / "g.txt", poses)
    write_poses(tmp_path / "e.txt", poses)
    code, out, _ = run(["eval", "odom", "--gt", tmp_path / "g.txt", "--est", tmp_path / "e.txt"], capsys)
    assert code == 0
    assert "t_rel and r_rel of sequence" in out and "(39.0 m) is shorter than the shortest segment (100 m)" in out
