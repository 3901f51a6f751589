"""One commented default configuration, small presets on top, and overrides.

Resolution order: ``DEFAULT_CONFIG`` <- preset <- ``--config FILE`` (JSON) <- ``--set key=value``.
Keys are dotted paths (``train.batch_size=4``); values given with ``--set`` are parsed as JSON
when possible (``true``, ``3``, ``[256, 80]``) and kept as strings otherwise. Unknown keys are an
error, so a typo never silently trains the wrong model. The resolved config is written beside every
run (``RUN_DIR/config.json``) and stored inside every checkpoint.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

from undeepvo.errors import ConfigError

DEFAULT_CONFIG: dict = {
    "data": {
        "root": None,  # dataset root in KITTI odometry layout (holds sequences/ and poses/)
        # Sequences to train / validate on. None: taken from the synth manifest (synth.json) when
        # present, else every sequence except the validation ones.
        "train_sequences": None,
        "val_sequences": None,
        "size": [416, 128],  # network input (W, H); intrinsics are scaled to match
        "cameras": [2, 3],  # left, right camera indices: (2, 3) colour, (0, 1) grey
        "augment": True,
        "photometric_prob": 0.2,  # the paper: brightness, gamma, colour shift on 20% of samples
        "rotation_aug": True,  # raise the share of turning pairs (criterion reads no GT)
        "turn_fraction": 0.4,
        # Time reversal (swap k and k+1) also balances left and right turns. Off by default: with
        # it, the pose network must first tell forward from backward motion before any gradient
        # agrees on the sign of t_z, and the scale of translation was learned far more slowly.
        "reverse_prob": 0.0,
        # Mirror samples (flip images, swap cameras): balances left and right turns without the
        # direction ambiguity of time reversal. The demo's 4-sequence world has 487 deg of right
        # turns and 90 deg of left; trained without mirroring, its pose network called every
        # turn a right turn.
        "flip_prob": 0.5,
        "cache": True,  # keep resized images in memory (PNG decoding dominates on small CPUs)
        "num_workers": 0,
    },
    "model": {
        "width": 1.0,  # channel multiplier of the depth network (1.0 = the paper)
        # Channel multiplier of the pose network; None: same as "width". The pose network is cheap
        # (a 6-channel input, 1/128 resolution at the end), and a thin first layer starves it of
        # motion cues, so small presets keep it wider than the depth network.
        "pose_width": None,
        "norm": "none",  # "none" (the paper) or "batch": BatchNorm after the convolutions
        # Convolution padding: "zeros" (the paper) or "replicate" (edge values; see models/layers.py).
        "padding": "zeros",
        "min_depth": 0.5,  # metres; depth = min * (max/min) ** sigmoid(x), see models/depth_net.py
        "max_depth": 100.0,
        # Pose output scaling (metres, radians per unit of raw output). Adam moves every weight by
        # about lr per step, so these set how fast the heads can reach ~1 m and ~0.05 rad.
        "translation_scale": 1.0,
        "rotation_scale": 0.02,
    },
    "loss": {
        "ssim_weight": 0.85,  # lambda_s: photometric = l_s (1 - SSIM) / 2 + (1 - l_s) L1
        "num_scales": 4,  # depth scales that receive the image losses
        "spatial_photometric": 1.0,  # left-right photometric consistency, both directions
        "disparity_consistency": 1.0,  # L1 between each disparity map and the other one warped to it
        "pose_consistency": 1.0,  # |x_l - x_r| * lambda_p + |phi_l - phi_r| * lambda_o
        "pose_lambda_p": 1.0,
        "pose_lambda_o": 10.0,
        "temporal_photometric": 1.0,  # frames k <-> k+1, both directions
        "geometric_registration": 0.1,  # 3D point registration, both directions
        "relative_registration": True,  # residual / mean z (False: metres, as printed in the paper)
        "smoothness": 0.001,  # edge-aware smoothness of mean-normalised depth, / 2**scale
        "temporal_both_sides": True,  # temporal terms on the right sequence too
    },
    "train": {
        "batch_size": 8,
        "lr": 1e-3,  # Adam, halved every fifth of the total iterations (the paper)
        "betas": [0.9, 0.99],
        "lr_halvings_every": 0.2,  # fraction of total steps between halvings
        "epochs": 25,  # used when neither --steps nor --minutes is given
        "steps": None,
        "minutes": None,  # wall-clock budget; the schedule is then planned from measured speed
        "precision": "fp32",  # fp32 | bf16 (CPU/GPU autocast) | fp16 (GPU, with GradScaler)
        "channels_last": False,
        "seed": 0,
        "grad_clip": 10.0,  # max global grad norm; None disables
        "max_bad_steps": 20,  # consecutive non-finite steps before training stops
        "checkpoint_every": 200,  # steps
        "log_every": 20,
        "image_every": 500,
        "val_every": 1000,
        "val_frames": 60,  # frames per validation sequence (0: all)
        "threads": None,  # torch intra-op threads on CPU (None: torch's default)
    },
}

PRESETS: dict[str, dict] = {
    # The paper: 416x128, full width, batch 8, Adam 1e-3, ~25 epochs on KITTI.
    "paper": {},
    # Learns metric depth and scale on 2 CPU cores within an hour on the synthetic world.
    # BatchNorm (not in the paper): from scratch on 2 cores it was the difference between a network
    # that still predicted one average scene after 400 steps (val Abs Rel 0.38, translation ratio
    # 0.17) and one that used the image (Abs Rel 0.27, ratio 0.96 after 200 steps).
    "cpu": {
        "data": {"size": [256, 80]},
        "model": {"width": 0.25, "pose_width": 0.5, "norm": "batch", "padding": "replicate"},
        "train": {"batch_size": 4, "precision": "fp32", "checkpoint_every": 100, "val_every": 500, "image_every": 250},
    },
}


def deep_merge(base: dict, override: dict, path: str = "") -> dict:
    """Return ``base`` updated by ``override``; unknown keys raise :class:`ConfigError`."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        full = f"{path}{key}"
        if key not in out:
            raise ConfigError(f"unknown config key '{full}' (known: {', '.join(sorted(out))})")
        if isinstance(out[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{full}' is a section; give '{full}.<key>=...'")
            out[key] = deep_merge(out[key], value, full + ".")
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_override(item: str) -> dict:
    """``"train.batch_size=4"`` -> ``{"train": {"batch_size": 4}}``."""
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got '{item}'")
    key, raw = item.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    node: dict = {}
    parts = key.strip().split(".")
    cursor = node
    for part in parts[:-1]:
        cursor = cursor.setdefault(part, {})
    cursor[parts[-1]] = value
    return node


def resolve_config(preset: str = "paper", config_file=None, overrides=(), base: dict | None = None) -> dict:
    """Build the resolved config dict (see module docstring)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    config = deep_merge(DEFAULT_CONFIG if base is None else base, PRESETS[preset])
    if config_file is not None:
        path = Path(config_file)
        try:
            loaded = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
        config = deep_merge(config, loaded)
    for item in overrides:
        config = deep_merge(config, parse_override(item))
    validate_config(config)
    return config


def validate_config(config: dict) -> None:
    """Check value ranges that would otherwise fail deep inside training."""
    size = config["data"]["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s >= 16 for s in size)):
        raise ConfigError(f"data.size must be [W, H] with integers >= 16, got {size!r}")
    if config["train"]["precision"] not in ("fp32", "bf16", "fp16"):
        raise ConfigError(f"train.precision must be fp32, bf16 or fp16, got {config['train']['precision']!r}")
    if not (isinstance(config["train"]["batch_size"], int) and config["train"]["batch_size"] >= 1):
        raise ConfigError(f"train.batch_size must be a positive integer, got {config['train']['batch_size']!r}")
    if not 1 <= config["loss"]["num_scales"] <= 4:
        raise ConfigError(f"loss.num_scales must be 1..4, got {config['loss']['num_scales']!r}")
    if config["model"]["width"] <= 0:
        raise ConfigError(f"model.width must be positive, got {config['model']['width']!r}")
