"""Checks on the paths a command writes, made before it writes anything, and staged outputs.

One rule for every command: nothing a user owns is ever destroyed. An output path is refused,
with one line that names it and says what to do, when it

* is one of the command's inputs, or a folder that holds one (replacing it would delete the input);
* is a file where a folder is expected, or a folder where a file is expected;
* lies in a read-only folder (a folder with no write bit counts as read-only even for root, who
  could write into it anyway: the owner said "do not change this");
* already exists and was not written by undeepvo (a file), or is a non-empty folder that is not an
  earlier output of the same command (the command's ``ours`` test decides).

An earlier output of the same command may be replaced: rerunning a command is how results are
refreshed. Outputs that take long to write are *staged*: written into a hidden temporary sibling
(:func:`staged_folder`, :func:`staged_file`) and renamed into place only when complete, so a
failed or interrupted run never leaves a result that looks finished, nor mixes stale and new files.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Mapping

from undeepvo.errors import OutputPathError

Recogniser = Callable[[Path], bool]

# How many foreign entries a refusal names before "...".
_NAMED_ENTRIES = 3


# ---------------------------------------------------------------------------------------------
# Facts about paths
# ---------------------------------------------------------------------------------------------


def absolute(path) -> Path:
    """``path`` made absolute and free of ``..`` and symlinks (as far as it exists)."""
    return Path(os.path.realpath(os.path.expanduser(os.fspath(path))))


def is_within(path, folder) -> bool:
    """Whether ``path`` is ``folder`` or lies inside it (both resolved)."""
    path, folder = absolute(path), absolute(folder)
    return path == folder or folder in path.parents


def nearest_existing(path) -> Path:
    """``path`` itself if it exists, else its closest existing ancestor."""
    path = absolute(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def is_read_only(folder) -> bool:
    """Whether ``folder`` may not be written into.

    A folder without any write bit is read-only also for root, for whom the kernel would allow the
    write: the mode is the owner's statement of intent, and root-run containers are common.
    """
    folder = Path(folder)
    if not folder.stat().st_mode & 0o222:
        return True
    return not os.access(folder, os.W_OK | os.X_OK)


def _entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _named(names: list[str]) -> str:
    shown = ", ".join(names[:_NAMED_ENTRIES])
    return shown + (f" and {len(names) - _NAMED_ENTRIES} more" if len(names) > _NAMED_ENTRIES else "")


# ---------------------------------------------------------------------------------------------
# Recognising undeepvo's own outputs (what may be replaced)
# ---------------------------------------------------------------------------------------------

# Top-level keys by which results of earlier versions (before they carried "undeepvo_version")
# are recognised: eval odom's and eval depth's JSON.
_LEGACY_JSON_KEYS = ({"sequences", "pooled", "segment_lengths_m"}, {"metrics", "num_images"})
_HTML_SIGNATURE = b"written by undeepvo"
_GT_MEMBER = re.compile(r"^\d{6}\.npy$")


def written_json(path: Path) -> bool:
    """A JSON object that undeepvo wrote (it names ``undeepvo_version`` or an undeepvo ``format``)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    if not isinstance(data, dict):
        return False
    if "undeepvo_version" in data or str(data.get("format", "")).startswith("undeepvo"):
        return True
    return any(keys <= data.keys() for keys in _LEGACY_JSON_KEYS)


def written_html(path: Path) -> bool:
    """A page of :mod:`undeepvo.evaluation.html` (its footer says "written by undeepvo")."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, os.path.getsize(path) - 65536))
            return _HTML_SIGNATURE in f.read()
    except OSError:
        return False


def written_depth_npz(path: Path) -> bool:
    """An ``eval export-gt`` file: an .npz whose arrays are named by split line (000000, 000001, ...)."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (OSError, zipfile.BadZipFile):
        return False
    return bool(names) and all(_GT_MEMBER.match(n) for n in names)


# One number as undeepvo.data.kitti.write_poses writes it (%.9e); KITTI's own pose files use %e.
_POSE_NUMBER = re.compile(r"-?\d\.\d{9}e[+-]\d{2,3}")


def written_poses(path: Path) -> bool:
    """A KITTI pose file in undeepvo's own number format (12 ``%.9e`` numbers a line), e.g. from
    ``eval export-poses``; KITTI's and other tools' pose files (``%e``) are not."""
    try:
        lines = [line.split() for line in Path(path).read_text(encoding="ascii").splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError):
        return False
    return bool(lines) and all(len(n) == 12 and all(_POSE_NUMBER.fullmatch(v) for v in n) for n in lines)


def has_entry(name: str) -> Recogniser:
    """Recognise a folder by one entry it always holds, e.g. ``infer.json``."""
    return lambda folder: (Path(folder) / name).exists()


def only_entries(*patterns: str) -> Recogniser:
    """Recognise a folder whose entries all match one of ``patterns`` (regular expressions)."""
    compiled = [re.compile(p) for p in patterns]
    return lambda folder: all(any(c.fullmatch(n) for c in compiled) for n in _entries(Path(folder)))


def undeepvo_files(*patterns: str) -> Recogniser:
    """Recognise a folder of files that undeepvo wrote: each entry matches one of ``patterns``
    (regular expressions for names, e.g. plots) or is a JSON file or HTML page of undeepvo's."""
    compiled = [re.compile(p) for p in patterns]

    def recognise(folder) -> bool:
        for entry in Path(folder).iterdir():
            if any(c.fullmatch(entry.name) for c in compiled) and entry.is_file():
                continue
            if entry.suffix == ".json" and written_json(entry) or entry.suffix == ".html" and written_html(entry):
                continue
            return False
        return True

    return recognise


# ---------------------------------------------------------------------------------------------
# The checks
# ---------------------------------------------------------------------------------------------


def _inputs(inputs: Mapping[str, object] | None) -> list[tuple[str, Path]]:
    """``(flag, absolute path)`` of the inputs that are given (None entries skipped)."""
    out = []
    for flag, value in (inputs or {}).items():
        values = value if isinstance(value, (list, tuple)) else [value]
        out += [(flag, absolute(v)) for v in values if v is not None and str(v) != ""]
    return out


def _check_not_an_input(path: Path, flag: str, inputs, folder: bool) -> None:
    for input_flag, input_path in _inputs(inputs):
        if path == input_path or (path.exists() and input_path.exists() and os.path.samefile(path, input_path)):
            raise OutputPathError(f"{path}: {flag} is also the input {input_flag}; choose another output")
        if folder and path in input_path.parents:
            raise OutputPathError(
                f"{path}: {flag} holds the input {input_flag} ({input_path}), which it could overwrite; "
                "choose an output outside the inputs"
            )


def _check_parent(path: Path, flag: str) -> None:
    """The closest existing ancestor of a new ``path`` must be a writable folder."""
    base = nearest_existing(path.parent)
    if not base.is_dir():
        raise OutputPathError(f"{path}: {flag} cannot be created: {base} is a file, not a folder")
    if is_read_only(base):
        raise OutputPathError(f"{path}: {flag} is in a read-only folder ({base}); choose a writable place")


def check_output_file(path, flag: str, *, inputs: Mapping[str, object] | None = None,
                      ours: Recogniser | None = None, what: str = "a file") -> Path:
    """Check that the file ``path`` may be (over)written; return it as given.

    Args:
        flag: the option naming it, for the message (``"--json"``).
        inputs: ``{flag: path or [paths]}`` of the command's inputs; None values are skipped.
        ours: recognises an earlier output of this kind, which may be replaced. Without it, an
            existing file is always refused.
        what: what the file is, for the message (``"a JSON file"``).

    Raises:
        OutputPathError: see the module docstring.
    """
    given = Path(path)
    resolved = absolute(given)
    _check_not_an_input(resolved, flag, inputs, folder=False)
    if resolved.is_dir():
        raise OutputPathError(f"{given}: {flag} is a folder; give the name of {what} to write")
    _check_parent(resolved, flag)
    if resolved.exists():
        if ours is None or not ours(resolved):
            raise OutputPathError(
                f"{given}: {flag} exists and is not {what} written by undeepvo; refusing to overwrite it "
                "(remove it, or choose another name)"
            )
    return given


def check_output_folder(path, flag: str, *, inputs: Mapping[str, object] | None = None,
                        ours: Recogniser | None = None, what: str = "an earlier output of this command",
                        force: bool = False, force_flag: str | None = None, staged: bool = False) -> Path:
    """Check that ``path`` may be created, or written into; return it as given.

    A folder is fine when it is new, empty, or recognised by ``ours`` (an earlier output that
    the command replaces or updates). ``force`` (the command's ``force_flag``) accepts any folder
    that is not an input and is writable. ``staged``: the output is written beside the folder and
    renamed into place (:func:`staged_folder`), so the parent must be writable too.

    Raises:
        OutputPathError: see the module docstring.
    """
    given = Path(path)
    resolved = absolute(given)
    _check_not_an_input(resolved, flag, inputs, folder=True)
    if resolved.exists() and not resolved.is_dir():
        raise OutputPathError(f"{given}: {flag} is a file; give a folder")
    if not resolved.exists() or staged:
        _check_parent(resolved, flag)
    if not resolved.exists():
        return given
    if is_read_only(resolved):
        raise OutputPathError(f"{given}: {flag} is a read-only folder; choose a writable place")
    entries = _entries(resolved)
    if entries and not force and not (ours is not None and ours(resolved)):
        hint = f", or add {force_flag} to write into it anyway" if force_flag else ""
        raise OutputPathError(
            f"{given}: {flag} is a non-empty folder ({_named(entries)}) and not {what}; "
            f"choose an empty or new folder{hint}"
        )
    return given


def check_distinct(paths: Mapping[str, object]) -> None:
    """Refuse two of ``{flag: path}`` (a command's inputs, or its outputs; None skipped) that name
    the same path: ``--gt`` and ``--est`` both ``g.txt`` compare a file with itself."""
    given = [(flag, absolute(p)) for flag, p in paths.items() if p is not None]
    for i, (flag_a, a) in enumerate(given):
        for flag_b, b in given[i + 1:]:
            if a == b:
                raise OutputPathError(f"{a}: {flag_a} and {flag_b} name the same path; give each its own")


def check_absent(path, flag: str, *, instead: str, force: bool = False, force_flag: str | None = None) -> Path:
    """Refuse to overwrite ``path``, a part of an output (a sequence, a drive) that exists already
    and cannot be told apart from the user's own data. ``instead``: what to do, for the message."""
    path = Path(path)
    if path.exists() and not force:
        hint = f", or add {force_flag} to overwrite it" if force_flag else ""
        raise OutputPathError(f"{path}: {flag} already holds it; {instead}{hint}")
    return path


def partial_manifest_name(manifest: str) -> str:
    """The marker a dataset writer keeps while it works: ``synth.json`` -> ``synth.partial.json``."""
    stem, dot, suffix = manifest.rpartition(".")
    return f"{stem}.partial.{suffix}" if dot else f"{manifest}.partial"


def _listed_parts(root: Path, manifest: str, format: str) -> set[str] | None:
    """Parts (``"sequences"``) listed by the finished or partial manifest of ``format`` in ``root``;
    None when neither is there (the folder is not such a dataset)."""
    listed, found = set(), False
    for name in (manifest, partial_manifest_name(manifest)):
        try:
            data = json.loads((root / name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            continue
        if isinstance(data, dict) and data.get("format") == format:
            found = True
            listed |= {str(p) for p in data.get("sequences", [])}
    return listed if found else None


def check_dataset_output(root, flag: str, *, manifest: str, format: str, parts: Mapping[str, list[str]],
                         force: bool = False, force_flag: str = "--force", what: str = "dataset") -> Path:
    """Check a dataset root that a writer adds parts to (``synth``: sequences), before it writes.

    The root must be new, empty, or a dataset of ``format``: one whose JSON ``manifest`` (or the
    :func:`partial_manifest_name` marker of an unfinished run) has that ``format``. In such a root,
    a part that already exists on disk must be listed in the manifest's ``"sequences"``: a
    sequence the user added by hand is never overwritten. ``force`` skips both checks.

    Args:
        parts: ``{name: [paths relative to root that writing it replaces]}``, e.g.
            ``{"00": ["sequences/00", "poses/00.txt"]}``.

    Raises:
        OutputPathError: see the module docstring.
    """
    given = Path(root)
    resolved = absolute(given)
    recognised = lambda folder: _listed_parts(folder, manifest, format) is not None  # noqa: E731
    check_output_folder(given, flag, ours=recognised, force=force, force_flag=force_flag,
                        what=f"an undeepvo {what} ({manifest})")
    listed = _listed_parts(resolved, manifest, format) if resolved.is_dir() else None
    if force or listed is None:
        return given
    for name, relative in parts.items():
        present = [r for r in relative if (resolved / r).exists()]
        if present and name not in listed:
            raise OutputPathError(
                f"{given / present[0]}: {flag} already holds it and {manifest} does not list it (not written by "
                f"undeepvo); choose another folder, or add {force_flag} to overwrite it"
            )
    return given


# ---------------------------------------------------------------------------------------------
# Staged outputs: complete or absent
# ---------------------------------------------------------------------------------------------


def _sibling(target: Path, kind: str, suffix: str = "") -> Path:
    """A new hidden temporary path beside ``target`` (same file system, so a rename is atomic)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{target.name}.{kind}-"
    if suffix:  # a file: keep the suffix, tools such as ffmpeg pick the format by it
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=target.parent)
        os.close(fd)
        return Path(name)
    return Path(tempfile.mkdtemp(prefix=prefix, dir=target.parent))


@contextmanager
def staged_folder(target) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``target``; when the block succeeds, it becomes ``target``.

    An existing ``target`` (already checked to be an earlier output, see
    :func:`check_output_folder`) is replaced as a whole: the new result never mixes with stale
    files. An existing empty ``target`` is kept (it may carry the user's permissions or be a
    mount point) and the result moved into it. When the block raises (also on Ctrl-C), the
    temporary folder is removed and ``target`` is left as it was.
    """
    target = Path(target)
    stage = _sibling(target, "partial")
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if target.is_dir() and not any(target.iterdir()):
        for entry in stage.iterdir():
            shutil.move(str(entry), str(target / entry.name))
        stage.rmdir()
    elif target.exists():
        old = _sibling(target, "old")
        os.rename(target, old / target.name)
        os.rename(stage, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(stage, target)


@contextmanager
def staged_file(target) -> Iterator[Path]:
    """Yield a temporary file path beside ``target`` (same suffix); it replaces ``target`` when
    the block succeeds and is removed when it raises."""
    target = Path(target)
    stage = _sibling(target, "partial", target.suffix or ".tmp")
    try:
        yield stage
    except BaseException:
        stage.unlink(missing_ok=True)
        raise
    os.replace(stage, target)
