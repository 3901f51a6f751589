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
import re
import math
from dataclasses import dataclass
from pathlib import Path

from undeepvo.errors import ConfigError
from undeepvo.utils.precision import TRAIN_PRECISIONS

DEFAULT_CONFIG: dict = {
    "data": {
        "root": None,  # dataset root in KITTI odometry layout (holds sequences/ and poses/)
        # Sequences to train / validate on. None: taken from the synth manifest (synth.json) when
        # present, else every sequence except the validation ones.
        "train_sequences": None,
        "val_sequences": None,
        # Train on the pairs (k, k+1) of a split list instead of whole sequences: a packaged split name
        # ("eigen_zhou", "odom"; see undeepvo/data/splits), a folder holding train_files.txt, or a list
        # file. Its lines name KITTI raw drives (DATE/DATE_drive_NNNN_sync under data.root) or odometry
        # sequences. val_sequences then still names odometry sequences under data.root (raw: leave None).
        "split": None,
        # KITTI raw drives to train on when data.root is a raw root (DATE folders, e.g. 2011_09_26/):
        # "DATE/DATE_drive_NNNN_sync" or "DATE_drive_NNNN_sync", every consecutive pair of each. None:
        # every drive under data.root that has both cameras. val_sequences may then name drives too:
        # their oxts GPS/IMU, where present, gives the GT poses that validation reports.
        "drives": None,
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
        # Pairs whose median absolute grey difference (0-255, at the network size) is below this are
        # stationary: the car stands (0: no pair is). Measured on the synthetic world: standing pairs
        # 0.3-1.0, pairs moving >= 0.2 m at least 2.0; KITTI drive 2011_09_26_0001 (0.56-1.32 m a
        # frame) 4.3-8. Of each stop, training samples only static_keep of its pairs (the first,
        # then evenly): a long stop would fill the epoch with copies of one frame, while a few of
        # its pairs still show the pose network that a standing car does not move.
        "static_threshold": 1.5,
        "static_keep": 0.1,
        # Share of the image rows, from the bottom, where the car's own bonnet is in view (0-1);
        # they are left out of the image losses like the black borders of rectified images, which
        # are found by themselves (undeepvo/data/masks.py). KITTI's cameras do not see the bonnet.
        "mask_bottom": 0.0,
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
        # Mirror-equivariant pose network (models/pose_net.py): mirrored input, mirrored output, so it
        # cannot fall into "every turn the same way". With exact depth and fp32, the plain network
        # took 0 of 30 right turns of a held-out sequence the right way after 600 steps (all 78 left
        # turns right); the equivariant one took all 108 right (benchmarks/turn_sign_experiment.py).
        "pose_mirror_equivariant": True,
        # Activation of the pose network's fully connected layers: "relu" (the paper) or "elu".
        "pose_head_activation": "relu",
    },
    "loss": {
        "ssim_weight": 0.85,  # lambda_s: photometric = l_s (1 - SSIM) / 2 + (1 - l_s) L1
        "num_scales": 4,  # depth scales that receive the image losses
        # Upsample every scale's depth to the input size and compute the image losses there (the
        # paper's last stage, used for fine-tuning: `undeepvo train --finetune CKPT`). Off: each
        # scale is compared with images downsampled to its own size.
        "full_resolution": False,
        "spatial_photometric": 1.0,  # left-right photometric consistency, both directions
        "disparity_consistency": 1.0,  # L1 between each disparity map and the other one warped to it
        "pose_consistency": 1.0,  # |x_l - x_r| * lambda_p + |phi_l - phi_r| * lambda_o
        "pose_lambda_p": 1.0,
        "pose_lambda_o": 10.0,
        "temporal_photometric": 1.0,  # frames k <-> k+1, both directions
        "geometric_registration": 0.1,  # 3D point registration, both directions
        "relative_registration": True,  # residual / mean z (False: metres, as printed in the paper)
        "smoothness": 0.001,  # edge-aware smoothness, / 2**scale
        # What the smoothness term smooths (losses/terms.py): mean-normalised "depth" or "disparity"
        # (Monodepth2). Measured on the cpu preset (2,000 steps, world seed 0, held-out 09 / 10): Abs Rel
        # 0.149 / 0.148 in depth, 0.149 / 0.149 in disparity, and the 40-80 m band 24 % too near in both.
        "smoothness_space": "depth",
        "temporal_both_sides": True,  # temporal terms on the right sequence too
        # Whether the temporal terms (photometric, registration) also train the depth network (the
        # paper), or only the pose network, with depth detached in their warps. The cpu preset sets
        # false: a pose network still learning pulls depth towards its own motion errors (measured
        # there; see the preset below and the README's "Deliberate choices").
        "temporal_trains_depth": True,
        # Scale each synthesised view by the per-channel gain that matches its mean to the target's
        # before comparing (losses/photometric.exposure_gain): real cameras differ in exposure (KITTI's
        # left and right colour images by 0.4-3 %), and auto exposure changes it between frames.
        "exposure_compensation": True,
    },
    "train": {
        "batch_size": 8,
        "lr": 1e-3,  # Adam, halved every fifth of the total iterations (the paper)
        "betas": [0.9, 0.99],
        "lr_halvings_every": 0.2,  # fraction of total steps between halvings
        "epochs": 25,  # used when neither --steps nor --minutes is given
        "steps": None,
        "minutes": None,  # wall-clock budget; the schedule is then planned from measured speed
        # fp32 | bf16 (CPU/GPU autocast) | fp16 (GPU, with GradScaler) | auto (bf16 where the device
        # has native bf16, else fp32; utils/precision.py). The run's summary.json records the choice.
        "precision": "fp32",
        "channels_last": False,
        # torch.compile the loss and the networks (training/step.py): "auto" (runs of at least 3000
        # steps or 30 minutes: compiling takes 2-5 minutes on 2 cores with a cold cache, and a
        # cpu-preset step is 1.2-1.4x faster than eager), true or false.
        "compile": "auto",
        # Folder of the compile cache kept between runs (inductor's FX graph, AOT autograd and kernel
        # caches; training/step.py). None: $XDG_CACHE_HOME/undeepvo/inductor (~/.cache/undeepvo/inductor).
        # A TORCHINDUCTOR_CACHE_DIR set in the environment wins.
        "compile_cache": None,
        "seed": 0,
        "grad_clip": 10.0,  # max global grad norm; None disables
        "max_bad_steps": 20,  # consecutive non-finite steps before training stops
        "checkpoint_every": 200,  # steps
        "log_every": 20,
        "image_every": 500,
        "val_every": 1000,
        "val_frames": 60,  # frames per validation sequence whose depth is scored (0: all)
        # Frames per validation sequence whose trajectory is estimated and scored (0: all): turns
        # and drift only show over a whole drive, and the pose network is cheap.
        "val_pose_frames": 0,
        "threads": None,  # torch intra-op threads on CPU (None: torch's default)
        # Checkpoint whose network weights start this run (fine-tuning: the optimizer, schedule and
        # step start afresh). `undeepvo train --finetune CKPT` sets it and takes CKPT's config.
        "init_from": None,
    },
}

PRESETS: dict[str, dict] = {
    # The paper: 416x128, full width, batch 8, Adam 1e-3, ~25 epochs on KITTI.
    "paper": {},
    # Learns metric depth and scale on 2 CPU cores within an hour on the synthetic world.
    # BatchNorm (not in the paper): from scratch on 2 cores it was the difference between a network
    # that still predicted one average scene after 400 steps (val Abs Rel 0.38, translation ratio
    # 0.17) and one that used the image (Abs Rel 0.27, ratio 0.96 after 200 steps).
    # precision "auto": bf16 on a CPU with native bf16 (AMX: a training step 0.66 -> 0.51 s eager),
    # fp32 on one without, where emulated bf16 is many times slower.
    "cpu": {
        "data": {"size": [256, 80]},
        # max_depth 400 puts the middle of the log-depth range (sigmoid 0.5) at 14 m instead of 7 m,
        # near the scenes' median depth. Measured (2,000 steps, world seed 0, same seed and threads):
        # held-out Abs Rel 0.1447 / 0.1450 against 0.1478 / 0.1474 with 100 m; run-to-run noise 0.001.
        "model": {"width": 0.25, "pose_width": 0.5, "norm": "batch", "padding": "replicate", "max_depth": 400.0},
        # Depth learns from the stereo terms, the temporal terms train the pose network only. At 2,000
        # steps from seed 0 (world seed 0, held-out 09 / 10): Abs Rel 0.132 / 0.132 against 0.143 / 0.144,
        # the 40-80 m band 0.85 / 0.85 of GT against 0.77 / 0.78. At 55 minutes (4,523 steps, fp32):
        # 0.113 / 0.116 against 0.126 / 0.127 (seed 0), 0.111 / 0.115 against 0.132 / 0.133 (seed 1,
        # 4,916 steps), with every pose criterion of issue 9 still met by the refined poses (t_rel 6.3 /
        # 5.5 %, r_rel 2.3 / 2.2, all 10 turns right on both seeds).
        "loss": {"temporal_trains_depth": False},
        # channels_last (the networks' layout; the batch and the loss stay NCHW, see training/step.py):
        # oneDNN's convolutions run NHWC natively, and contiguous (NCHW) tensors are reordered on every
        # call. Measured on 2 cores of a Zen 4 EPYC (bf16, compiled loss, one process, steps interleaved):
        # 0.597 -> 0.468 s a step; eager bf16 0.663 -> 0.581, fp32 0.746 -> 0.656.
        "train": {"batch_size": 4, "precision": "auto", "channels_last": True, "checkpoint_every": 100, "val_every": 500,
                  "image_every": 250},
    },
}


DEFAULT_SIZE = tuple(DEFAULT_CONFIG["data"]["size"])  # the paper's network input (W, H), and the synthetic world's images
MIN_SIZE = 16
_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_size(text: str, name: str = "size") -> tuple[int, int]:
    """``"416x128"`` -> ``(416, 128)`` (W, H); anything else is a :class:`ConfigError` naming ``name``."""
    match = _SIZE.match(str(text))
    if not match:
        raise ConfigError(f"{name} must look like WIDTHxHEIGHT, e.g. 416x128; got {text!r}")
    w, h = int(match.group(1)), int(match.group(2))
    if w < MIN_SIZE or h < MIN_SIZE:
        raise ConfigError(f"{name} must be at least {MIN_SIZE}x{MIN_SIZE}, got {text!r}")
    return w, h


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


# Keys added after checkpoints were first written, whose default today differs from what the code
# did before they existed: a stored config without the key gets the old behaviour, not the new
# default (other missing keys take their default, which is the old behaviour).
LEGACY_VALUES = {
    ("model", "pose_mirror_equivariant"): False,
    ("loss", "exposure_compensation"): False,
    ("data", "static_threshold"): 0.0,
}


def complete_config(config: dict) -> dict:
    """A stored (checkpoint) config with every key of today's :data:`DEFAULT_CONFIG`.

    Keys it lacks take :data:`LEGACY_VALUES` where listed, else their default; keys it has are
    kept. Unknown keys are an error, as everywhere.
    """
    base = copy.deepcopy(DEFAULT_CONFIG)
    for (section, key), value in LEGACY_VALUES.items():
        if key not in config.get(section, {}):
            base[section][key] = value
    return deep_merge(base, config)


def resolve_config(preset: str = "paper", config_file=None, overrides=(), base: dict | None = None) -> dict:
    """Build the resolved config dict (see module docstring); ``preset=None`` applies none to ``base``."""
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    config = deep_merge(DEFAULT_CONFIG if base is None else base, PRESETS[preset] if preset is not None else {})
    if config_file is not None:
        path = Path(config_file)
        try:
            loaded = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: --config is a folder; give a JSON file") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: config file cannot be read ({type(exc).__name__})") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: a config file holds one JSON object, e.g. {{\"train\": {{\"lr\": 0.001}}}}")
        config = deep_merge(config, loaded)
    for item in overrides:
        config = deep_merge(config, parse_override(item))
    validate_config(config)
    return config


# -- the schema: a type and a range for every key -----------------------------------------------


@dataclass(frozen=True)
class Value:
    """The type and the allowed range of one config value.

    ``kind`` is ``"int"``, ``"float"`` (finite; ints accepted), ``"bool"``, ``"str"`` (non-empty),
    ``"choice"`` (one of ``choices``, compared with type, so ``1`` is not ``true``) or ``"list"``
    (of ``item``, ``length`` long or at least ``min_length``). ``low``/``high`` bound numbers,
    excluded with ``low_open``/``high_open``. ``nullable``: ``null`` (None) is allowed, which is so
    exactly where the default is None.
    """

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple = ()
    nullable: bool = False
    item: "Value | None" = None
    length: int | None = None
    min_length: int = 0

    def describe(self, plural: bool = False) -> str:
        """What the value must be, as the end of "KEY must be ..." (``plural``: of list items)."""
        if self.kind == "choice":
            text = "one of " + ", ".join(json.dumps(c) for c in self.choices)
        elif self.kind == "list":
            count = f"{self.length}" if self.length is not None else f"at least {self.min_length}"
            text = f"a list of {count} {self.item.describe(plural=True)}" if self.item else "a list"
        else:
            nouns = {"int": ("an integer", "integers"), "float": ("a finite number", "finite numbers"),
                     "bool": ("true or false", "booleans"), "str": ("a non-empty string", "non-empty strings")}
            text = nouns[self.kind][plural]
            bounds = []
            if self.low is not None:
                bounds.append(f"{'>' if self.low_open else '>='} {self.low:g}")
            if self.high is not None:
                bounds.append(f"{'<' if self.high_open else '<='} {self.high:g}")
            if bounds:
                text += " " + " and ".join(bounds)
        return text + (", or null" if self.nullable else "")

    def accepts(self, value) -> bool:
        if value is None:
            return self.nullable
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind in ("int", "float"):
            if isinstance(value, bool) or not isinstance(value, (int, float) if self.kind == "float" else int):
                return False
            if not math.isfinite(value):
                return False
            if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
                return False
            return self.high is None or not (value > self.high or (self.high_open and value == self.high))
        if self.kind == "str":
            return isinstance(value, str) and bool(value.strip())
        if self.kind == "choice":
            return any(type(value) is type(c) and value == c for c in self.choices)
        if self.kind == "list":
            if not isinstance(value, list):
                return False
            if (self.length is not None and len(value) != self.length) or len(value) < self.min_length:
                return False
            return self.item is None or all(self.item.accepts(v) for v in value)
        raise ValueError(f"unknown schema kind {self.kind!r}")


def _int(low=None, high=None, nullable=False) -> Value:
    return Value("int", low, high, nullable=nullable)


def _float(low=None, high=None, *, low_open=False, high_open=False, nullable=False) -> Value:
    return Value("float", low, high, low_open, high_open, nullable=nullable)


_POSITIVE = _float(0, low_open=True)
_WEIGHT = _float(0)  # loss weights: 0 switches a term off
_PROBABILITY = _float(0, 1)
_BOOL = Value("bool")


def _choice(*options) -> Value:
    return Value("choice", choices=options)


def _list(item: Value, length=None, min_length=0, nullable=False) -> Value:
    return Value("list", item=item, length=length, min_length=min_length, nullable=nullable)


SCHEMA: dict[str, dict[str, Value]] = {
    "data": {
        "root": Value("str", nullable=True),
        "train_sequences": _list(Value("str"), min_length=1, nullable=True),
        "val_sequences": _list(Value("str"), nullable=True),
        "split": Value("str", nullable=True),
        "drives": _list(Value("str"), min_length=1, nullable=True),
        "size": _list(_int(16, 8192), length=2),
        "cameras": _list(_int(0, 3), length=2),
        "augment": _BOOL,
        "photometric_prob": _PROBABILITY,
        "rotation_aug": _BOOL,
        "turn_fraction": _PROBABILITY,
        "reverse_prob": _PROBABILITY,
        "flip_prob": _PROBABILITY,
        "static_threshold": _float(0, 255),
        "static_keep": _float(0, 1, low_open=True),
        "mask_bottom": _float(0, 1, high_open=True),
        "cache": _BOOL,
        "num_workers": _int(0),
    },
    "model": {
        "width": _float(0, 16, low_open=True),
        "pose_width": _float(0, 16, low_open=True, nullable=True),
        "norm": _choice("none", "batch"),
        "padding": _choice("zeros", "replicate"),
        "min_depth": _POSITIVE,
        "max_depth": _POSITIVE,
        "translation_scale": _POSITIVE,
        "rotation_scale": _POSITIVE,
        "pose_mirror_equivariant": _BOOL,
        "pose_head_activation": _choice("relu", "elu"),
    },
    "loss": {
        "ssim_weight": _PROBABILITY,
        "num_scales": _int(1, 4),
        "full_resolution": _BOOL,
        "spatial_photometric": _WEIGHT,
        "disparity_consistency": _WEIGHT,
        "pose_consistency": _WEIGHT,
        "pose_lambda_p": _WEIGHT,
        "pose_lambda_o": _WEIGHT,
        "temporal_photometric": _WEIGHT,
        "geometric_registration": _WEIGHT,
        "relative_registration": _BOOL,
        "smoothness": _WEIGHT,
        "smoothness_space": _choice("depth", "disparity"),
        "temporal_both_sides": _BOOL,
        "temporal_trains_depth": _BOOL,
        "exposure_compensation": _BOOL,
    },
    "train": {
        "batch_size": _int(1),
        "lr": _POSITIVE,
        "betas": _list(_float(0, 1, high_open=True), length=2),
        "lr_halvings_every": _float(0, 1, low_open=True),
        "epochs": _int(1),
        "steps": _int(1, nullable=True),
        "minutes": _float(0, low_open=True, nullable=True),
        "precision": _choice(*TRAIN_PRECISIONS),
        "channels_last": _BOOL,
        "compile": _choice("auto", True, False),
        "compile_cache": Value("str", nullable=True),
        "seed": _int(0),
        "grad_clip": _float(0, low_open=True, nullable=True),
        "max_bad_steps": _int(1),
        "checkpoint_every": _int(1),
        "log_every": _int(1),
        "image_every": _int(0),  # 0: no images
        "val_every": _int(0),  # 0: validate at the end only
        "val_frames": _int(0),  # 0: all frames
        "val_pose_frames": _int(0),  # 0: all frames
        "threads": _int(1, nullable=True),
        "init_from": Value("str", nullable=True),
    },
}


def _shown(value) -> str:
    """A value as the user wrote it: JSON where possible (``nan`` for NaN, ``'abc'`` for text)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return repr(value)
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def validate_config(config: dict) -> None:
    """Check every value against :data:`SCHEMA`, plus the relations between keys.

    Keys missing from ``config`` are skipped (configs stored by older versions lack newer keys).

    Raises:
        ConfigError: one line naming the key, what it must be, and the value given.
    """
    for section, values in SCHEMA.items():
        given = config.get(section, {})
        for key, spec in values.items():
            if key in given and not spec.accepts(given[key]):
                raise ConfigError(f"{section}.{key} must be {spec.describe()}, got {_shown(given[key])}")
    model, data = config.get("model", {}), config.get("data", {})
    if "min_depth" in model and "max_depth" in model and not model["min_depth"] < model["max_depth"]:
        raise ConfigError(f"model.min_depth must be < model.max_depth, got {model['min_depth']:g} and {model['max_depth']:g}")
    cameras = data.get("cameras")
    if cameras is not None and cameras[0] == cameras[1]:
        raise ConfigError(f"data.cameras must name two different cameras (left, right), got {cameras}")
