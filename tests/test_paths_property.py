"""Every command, every path argument, pointed at what it must never damage (issue 15).

Each path argument of each command is pointed, in turn, at (the matrix's columns):

* ``input``: an input of the same command (an output argument: the command's first input; an
  input argument: another of its inputs). Commands without a second input skip this column;
* ``file``: an existing file the user owns;
* ``read-only``: an empty read-only folder (mode 0555, which is read-only even for root here);
* ``foreign``: a non-empty folder of the user's files;
* ``in-read-only`` (output arguments only): a new path inside a read-only folder.

Every other argument keeps a valid value, so the one wrong path is what the command must refuse.
Each run must exit non-zero with exactly one line on stderr (warnings count as lines), and the
sandbox must be unchanged afterwards: the same paths, modes and bytes, so nothing outside the
command's own output changed (and, refused, it wrote no output either). The commands run in
process through :func:`undeepvo.cli.main`, as ``undeepvo ...`` would run them.

``test_every_base_invocation_works`` runs the valid invocations once (in a copy of the sandbox),
so a refusal is never the accident of a broken base command.
"""

from __future__ import annotations

import hashlib
import shutil
import stat
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_tiny_kitti, tiny_config
from undeepvo.cli import main

KINDS = ("input", "file", "read-only", "foreign", "in-read-only")


@dataclass(frozen=True)
class Command:
    """A valid invocation: ``argv`` with ``{name}`` placeholders for its path arguments."""

    label: str
    argv: tuple[str, ...]
    inputs: dict = field(default_factory=dict)  # placeholder -> sandbox-relative path
    outputs: dict = field(default_factory=dict)
    fixed: tuple = ()  # placeholders this row does not vary (another row does)

    def render(self, root: Path, values: dict) -> list[str]:
        paths = {**self.inputs, **self.outputs, **values}
        return [a.format(**{k: str(root / v) for k, v in paths.items()}) for a in self.argv]


COMMANDS = [
    Command("synth", ("synth", "--out", "{out}", "--sequences", "00", "--frames", "2", "--size", "64x32"),
            outputs={"out": "new/synth"}),
    Command("synth-raw", ("synth-raw", "--out", "{out}", "--frames", "2", "--size", "64x32", "--no-lidar"),
            outputs={"out": "new/raw"}),
    Command("demo", ("demo", "--out", "{out}", "--quick", "--no-video", "--no-progress"), outputs={"out": "new/demo"}),
    Command("train", ("train", "--data", "{data}", "--preset", "cpu", "--config", "{config}", "--out", "{out}",
                      "--steps", "1", "--no-progress", "--set", "data.size=[64, 32]", "--set", "model.width=0.125",
                      "--set", "train.batch_size=2", "--set", "train.compile=false", "--set", "train.val_every=0",
                      "--set", 'data.train_sequences=["00"]', "--set", "data.val_sequences=[]"),
            inputs={"data": "data", "config": "config.json"}, outputs={"out": "new/run"}),
    Command("infer", ("infer", "{source}", "--checkpoint", "{checkpoint}", "--calib", "{calib}", "--out", "{out}",
                      "--video", "{video}", "--device", "cpu", "--no-progress"),
            inputs={"source": "data/sequences/00", "checkpoint": "tiny.pt", "calib": "data/sequences/00/calib.txt"},
            outputs={"out": "new/infer", "video": "new/infer.mp4"}),
    Command("eval odom", ("eval", "odom", "--gt", "{gt}", "--est", "{est}", "--json", "{json}", "--plots", "{plots}",
                          "--html", "{html}"),
            inputs={"gt": "data/poses/00.txt", "est": "est.txt"},
            outputs={"json": "new/odom.json", "plots": "new/plots", "html": "new/odom.html"}),
    Command("eval depth", ("eval", "depth", "--gt", "{gt}", "--pred", "{pred}", "--json", "{json}", "--html", "{html}"),
            inputs={"gt": "data/sequences/00/depth_2", "pred": "pred"},
            outputs={"json": "new/depth.json", "html": "new/depth.html"}),
    Command("eval depth --checkpoint", ("eval", "depth", "--gt", "{gt}", "--checkpoint", "{checkpoint}", "--images",
                                        "{images}", "--calib", "{calib}", "--json", "{json}"),
            inputs={"gt": "data/sequences/00/depth_2", "checkpoint": "tiny.pt", "images": "data/sequences/00/image_2",
                    "calib": "data/sequences/00/calib.txt"},
            outputs={"json": "new/depth_ckpt.json"}),
    Command("eval export-gt", ("eval", "export-gt", "--split", "{split}", "--data", "{data}", "--source", "annotated",
                               "--out", "{out}"),
            inputs={"split": "raw/splits/synth_0001", "data": "raw"}, outputs={"out": "new/gt.npz"}),
    # With --annotated, the annotated maps come from there (--data is then not read).
    Command("eval export-gt --annotated", ("eval", "export-gt", "--split", "{split}", "--data", "{data}", "--annotated",
                                           "{annotated}", "--source", "annotated", "--out", "{out}"),
            inputs={"split": "raw/splits/synth_0001", "annotated": "raw", "data": "raw"},
            outputs={"out": "new/gt_annotated.npz"}, fixed=("split", "data", "out")),
    Command("prepare", ("prepare", "--left", "{left}", "--right", "{right}", "--calib", "{calib}", "--out", "{out}",
                        "--check-frames", "0"),
            inputs={"left": "raw/2000_01_01/2000_01_01_drive_0001_sync/image_00/data",
                    "right": "raw/2000_01_01/2000_01_01_drive_0001_sync/image_01/data",
                    "calib": "raw/2000_01_01/calib_cam_to_cam.txt"},
            outputs={"out": "new/prepared"}),
    Command("export", ("export", "--checkpoint", "{checkpoint}", "--format", "torchscript", "--out", "{out}",
                       "--no-verify"),
            inputs={"checkpoint": "tiny.pt"}, outputs={"out": "new/export"}),
    Command("bench", ("bench", "--checkpoint", "{checkpoint}", "--json", "{json}", "--quick", "--no-compare",
                      "--no-train", "--threads", "1"),
            inputs={"checkpoint": "tiny.pt"}, outputs={"json": "new/bench.json"}),
]


def build_sandbox(root: Path) -> Path:
    """Valid inputs for every command, plus the user's things the matrix points at."""
    from undeepvo.data.kitti import read_poses, write_poses
    from undeepvo.geometry.camera import Camera
    from undeepvo.models import build_models
    from undeepvo.synth.raw_writer import write_raw_drive
    from undeepvo.models.checkpoint import save_model_checkpoint

    make_tiny_kitti(root / "data", sequences=("00",), frames=4)
    poses = read_poses(root / "data" / "poses" / "00.txt")
    poses[:, 0, 3] += 0.1 * np.arange(len(poses))
    write_poses(root / "est.txt", poses)
    (root / "pred").mkdir()
    for k in range(4):
        np.save(root / "pred" / f"{k:06d}.npy", np.full((32, 64), 9.0, np.float32))
    (root / "config.json").write_text('{"train": {"lr": 0.001}}\n')
    torch.manual_seed(0)
    config = tiny_config()
    depth_net, pose_net = build_models(config)
    save_model_checkpoint(root / "tiny.pt", config, depth_net, pose_net, Camera(37.0, 37.0, 31.5, 15.5, 64, 32))
    write_raw_drive(root / "raw", frames=2, size=(64, 32), lidar=False)
    (root / "notes.txt").write_text("the user's notes\n")
    (root / "foreign").mkdir()
    (root / "foreign" / "thesis.tex").write_text("\\section{mine}\n")
    (root / "foreign" / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    (root / "readonly").mkdir()
    (root / "readonly").chmod(0o555)
    (root / "new").mkdir()
    return root


def snapshot(root: Path) -> dict:
    """Every path under ``root``: its mode, and for a file the hash of its bytes."""
    state = {}
    for path in sorted(root.rglob("*")):
        info = path.lstat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if stat.S_ISREG(info.st_mode) else None
        state[path.relative_to(root).as_posix()] = (stat.S_IMODE(info.st_mode), stat.S_IFMT(info.st_mode), digest)
    return state


def cases():
    """``(command, argument, kind, sandbox-relative value)`` for the whole matrix."""
    out = []
    for command in COMMANDS:
        inputs = list(command.inputs.items())
        for name in [*command.inputs, *command.outputs]:
            if name in command.fixed:
                continue
            is_output = name in command.outputs
            for kind in KINDS:
                if kind == "in-read-only" and not is_output:
                    continue
                if kind == "input":
                    others = [path for other, path in inputs if other != name]
                    if not others:
                        continue  # no other input to point at
                    value = others[0]
                else:
                    value = {"file": "notes.txt", "read-only": "readonly", "foreign": "foreign",
                             "in-read-only": "readonly/new"}[kind]
                out.append(pytest.param(command, name, kind, value, id=f"{command.label}-{name}-{kind}"))
    return out


CASES = cases()


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    root = build_sandbox(tmp_path_factory.mktemp("sandbox"))
    yield root
    (root / "readonly").chmod(0o755)  # so that pytest can clean up


@pytest.fixture(scope="module")
def pristine(sandbox):
    return snapshot(sandbox)


def run_cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    """Exit code and the stderr lines (each warning counts as one) of ``undeepvo ARGV``."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main(argv)
    err = capsys.readouterr().err
    return code, [line for line in err.splitlines() if line.strip()] + [str(w.message) for w in caught]


@pytest.mark.parametrize("command, argument, kind, value", CASES)
def test_a_wrong_path_is_refused_with_one_line_and_changes_nothing(sandbox, pristine, capsys, command, argument,
                                                                   kind, value):
    argv = command.render(sandbox, {argument: value})
    code, lines = run_cli(argv, capsys)
    after = snapshot(sandbox)
    changed = {p for p in set(pristine) | set(after) if pristine.get(p) != after.get(p)}
    for path in sorted(set(after) - set(pristine), reverse=True):  # keep later cases independent
        target = sandbox / path
        shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink()
    assert not changed, f"undeepvo {' '.join(argv)} changed {sorted(changed)[:5]}"
    assert code != 0, f"undeepvo {' '.join(argv)} exited 0"
    assert len(lines) == 1, f"undeepvo {' '.join(argv)} printed {len(lines)} lines on stderr: {lines}"


def test_the_matrix_covers_every_command_and_path_argument():
    from undeepvo.cli import build_parser

    labels = {" ".join(c.label.split()[:2 if c.label.startswith("eval") else 1]) for c in COMMANDS}
    parser = build_parser()
    commands = set(parser._subparsers._group_actions[0].choices)  # noqa: SLF001 - argparse keeps them there
    commands = (commands - {"eval"}) | {"eval odom", "eval depth", "eval export-gt"}
    assert commands == labels, f"commands without a row in the matrix: {sorted(commands - labels)}"
    counts = {kind: sum(1 for case in CASES if case.values[2] == kind) for kind in KINDS}
    print(f"\n{len(CASES)} combinations: {counts}")
    assert len(CASES) > 100


@pytest.mark.slow
def test_every_base_invocation_works(sandbox, tmp_path, capsys):
    """The valid invocations (except the slow demo and bench) exit 0, so the refusals above are
    caused by the one wrong path each."""
    copy = tmp_path / "sandbox"
    shutil.copytree(sandbox, copy, symlinks=True)
    for command in COMMANDS:
        if command.label in ("demo", "bench"):
            continue
        argv = command.render(copy, {})
        code, lines = run_cli(argv, capsys)
        assert code == 0, f"undeepvo {' '.join(argv)}: {lines[-3:]}"
    (copy / "readonly").chmod(0o755)


# ---------------------------------------------------------------------------------------------
# The helpers themselves
# ---------------------------------------------------------------------------------------------


def test_staged_folder_is_complete_or_absent(tmp_path):
    from undeepvo.utils.paths import staged_folder

    target = tmp_path / "out"
    with pytest.raises(RuntimeError), staged_folder(target) as stage:
        (stage / "half.txt").write_text("partial")
        raise RuntimeError("fails half-way")
    assert list(tmp_path.iterdir()) == []  # nothing, not even the temporary folder
    with staged_folder(target) as stage:
        (stage / "a.txt").write_text("first")
    with staged_folder(target) as stage:  # an earlier result is replaced as a whole
        (stage / "b.txt").write_text("second")
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"] and sorted(tmp_path.iterdir()) == [target]
    empty = tmp_path / "empty"
    empty.mkdir(mode=0o750)
    with staged_folder(empty) as stage:  # an empty folder is kept, with its mode, and filled
        (stage / "c.txt").write_text("third")
    assert stat.S_IMODE(empty.stat().st_mode) == 0o750 and (empty / "c.txt").read_text() == "third"


def test_a_folder_without_write_bits_is_read_only_even_for_root(tmp_path):
    from undeepvo.errors import OutputPathError
    from undeepvo.utils.paths import check_output_file, is_read_only

    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert is_read_only(folder)
        with pytest.raises(OutputPathError, match="read-only folder"):
            check_output_file(folder / "deep" / "r.json", "--json")
    finally:
        folder.chmod(0o755)
    assert not is_read_only(folder)


def test_recognisers_tell_undeepvo_outputs_from_the_users_files(tmp_path):
    from undeepvo.utils.paths import undeepvo_files, written_depth_npz, written_html, written_json

    (tmp_path / "ours.json").write_text('{"undeepvo_version": "0.1.0", "x": 1}')
    (tmp_path / "legacy.json").write_text('{"metrics": {}, "num_images": 3}')
    (tmp_path / "theirs.json").write_text('{"lr": 0.1}')
    (tmp_path / "page.html").write_text('<p class="sub">written by undeepvo 0.1.0</p>')
    np.savez(tmp_path / "gt.npz", **{"000000": np.zeros(2)})
    np.savez(tmp_path / "other.npz", weights=np.zeros(2))
    assert written_json(tmp_path / "ours.json") and written_json(tmp_path / "legacy.json")
    assert not written_json(tmp_path / "theirs.json") and not written_json(tmp_path / "page.html")
    assert written_html(tmp_path / "page.html") and not written_html(tmp_path / "ours.json")
    assert written_depth_npz(tmp_path / "gt.npz") and not written_depth_npz(tmp_path / "other.npz")
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "trajectory_09.png").write_bytes(b"png")
    shutil.copy(tmp_path / "ours.json", plots / "odom_09.json")
    recognise = undeepvo_files(r"trajectory_.+\.png")
    assert recognise(plots)
    (plots / "holiday.png").write_bytes(b"png")
    assert not recognise(plots)
