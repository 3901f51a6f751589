"""The run folder of ``undeepvo train``: never replaced by accident, resumable from anywhere.

A run folder holds ``config.json``, ``checkpoints/last.pt``, ``tensorboard/`` and, once finished,
``summary.json``. Training into a folder that already holds a run continues it (``--resume``) or
replaces it (``--overwrite``, which first removes the old run's files, so TensorBoard never mixes
the events of two runs); without either it is refused. Any other non-empty folder is refused.

Data paths are stored absolute, so a run resumes from any working directory; ``--data`` on resume
says where a moved dataset is now.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from undeepvo.errors import ConfigError, DataError, OutputPathError
from undeepvo.utils.paths import absolute, check_output_folder

CHECKPOINT = Path("checkpoints") / "last.pt"
# What a run writes at its top level (removed by --overwrite; nothing else is touched).
RUN_ENTRIES = ("checkpoints", "tensorboard", "config.json", "summary.json")


def is_run_folder(folder) -> bool:
    """Whether ``folder`` holds a training run (finished, interrupted or just started)."""
    folder = Path(folder)
    return (folder / "config.json").is_file() or (folder / "checkpoints").is_dir()


def check_run_folder(out_dir, *, resume: bool, overwrite: bool, inputs: dict | None = None) -> None:
    """Refuse a run folder that would lose or mix runs; call it before building anything.

    Args:
        out_dir: the ``--out`` run folder.
        resume: continue the run there (its checkpoint must exist).
        overwrite: replace the run there (only a run folder, never any other non-empty folder).
        inputs: ``{flag: path}`` the run reads (``--data``, ``--config``): never inside the run folder.

    Raises:
        ConfigError: ``--resume`` without a checkpoint, or with ``--overwrite``.
        OutputPathError: an existing run without ``--resume``/``--overwrite``, a foreign or
            read-only folder, a file, or a folder that holds an input.
    """
    out = Path(out_dir)
    if resume and overwrite:
        raise ConfigError("--resume continues the run and --overwrite replaces it; give one of them")
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise ConfigError(f"--resume: {out / CHECKPOINT} not found (nothing to resume)")
        return
    if out.is_dir() and is_run_folder(out):
        if not overwrite:
            step = _checkpoint_step(out / CHECKPOINT)
            held = f"a training run (checkpoint at step {step})" if step is not None else "a training run"
            raise OutputPathError(
                f"{out}: --out already holds {held}; continue it with --resume, or replace it with --overwrite"
            )
        check_output_folder(out, "--out", inputs=inputs, ours=is_run_folder)
        return
    check_output_folder(out, "--out", inputs=inputs, what="a training run folder")


def _checkpoint_step(path: Path) -> int | None:
    """The step of a checkpoint, for messages; None when it cannot be read."""
    if not path.is_file():
        return None
    try:
        from undeepvo.models.checkpoint import load_checkpoint

        return int(load_checkpoint(path).get("step", 0))
    except Exception:  # noqa: BLE001 - only a detail of a message
        return None


def clear_run_folder(out_dir) -> None:
    """Remove the files of an earlier run in ``out_dir`` (``--overwrite``); other files stay."""
    out = Path(out_dir)
    for name in RUN_ENTRIES:
        entry = out / name
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        elif entry.exists() or entry.is_symlink():
            entry.unlink()


def with_absolute_paths(config: dict, data_root=None, resumed: bool = False) -> dict:
    """``config`` with ``data.root``, ``train.init_from`` (and a ``data.split`` that names a file or folder) absolute.

    Args:
        data_root: where the dataset is now (``--data`` on resume), or None to keep the stored root.
        resumed: ``config`` comes from a checkpoint, whose dataset must still be where it was.

    Raises:
        DataError: the stored root of a resumed run is gone and no ``data_root`` was given.
    """
    config = {**config, "data": dict(config["data"])}
    data = config["data"]
    if data_root is not None:
        data["root"] = str(absolute(data_root))
    elif data.get("root"):
        root = absolute(data["root"])
        if resumed and not root.is_dir():
            raise DataError(
                f"{data['root']}: the dataset of this run is not there (moved?); give --data with its new place"
            )
        data["root"] = str(root)
    split = data.get("split")
    if split and Path(split).exists():
        data["split"] = str(absolute(split))
    if config.get("train", {}).get("init_from"):
        config["train"] = {**config["train"], "init_from": str(absolute(config["train"]["init_from"]))}
    return config
