"""Model configurations: one default, and each variant as a small JSON override of it.

A variant is a config, not a copy of the network: ``model/configs/<variant>.json`` names the variant
and lists only the keys that differ from ``DEFAULT_CONFIG`` (the paper's full PRFusion++, by name
``prfusion++-paper``; the shipped ``prfusion++`` adds zero-initialised gates and fusion branches to it,
docs/MODEL.md § session 8). ``load_config`` deep-merges it, applies caller overrides and checks the
result, so training, serving and the benchmark all build the same network from the same dictionary.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

MAIN_VARIANTS = ("image-gem", "points", "late-fusion", "prfusion", "prfusion++")
ABLATION_VARIANTS = (
    "prfusion++-paper",  # DEFAULT_CONFIG itself: the reference the other ablations change one thing of
    "prfusion++-no-gfm",
    "prfusion++-no-ndm",
    "prfusion++-no-lfm",
    "prfusion++-vanilla-attn",
    "prfusion++-metric-no-ode",
    "prfusion++-no-activation",
    "prfusion++-gfm-add",
)
VARIANTS = MAIN_VARIANTS + ABLATION_VARIANTS

DEFAULT_CONFIG: dict[str, Any] = {
    "variant": "prfusion++",
    # Which branches exist and how the descriptor is assembled.
    #   "fusion": full cascade GFM -> (LFM) -> NDM -> GFM; "late": concat of pooled descriptors;
    #   "image" / "points": one modality with GeM.
    "head": "fusion",
    "gfm": True,
    "lfm": True,
    "ndm": True,
    "normalize_descriptor": True,
    "channels": 128,
    "preprocess": {
        "image_width": 160,
        "image_height": 120,
        "image_mean": [0.45, 0.45, 0.45],
        "image_std": [0.25, 0.25, 0.25],
        "feature_stride": 8,
        "max_range_m": 60.0,
        "voxel_size_m": 1.0,
        "token_voxel_size_m": 4.0,
        "max_points": 16384,
        "max_tokens_3d": 384,
    },
    "image_backbone": {"widths": [32, 64, 128], "out_norm": False},
    # "cnn": the small CNN above, trained from scratch (every shipped checkpoint). "efficientnet-lite0": the
    # ImageNet-pretrained EfficientNet-Lite0 of model/efficientnet.py cut at ``image_cut_stride`` (8 or 16)
    # and projected to ``channels``; it expects preprocess image_mean / image_std 0.5 (its [-1, 1] input).
    "image_backbone_kind": "cnn",
    "image_cut_stride": 8,
    "point_backbone": {"point_width": 48, "voxel_width": 96, "knn": 8, "message_layers": 2},
    "attention": {
        "heads": 4,
        # "ode": G_i from dg/dt = act(g W_g), g(0) = F_i; "direct": G_i = F_i W_g; "ones": vanilla attention.
        "metric": "ode",
        "activation": "relu",
        "solver": "rk4",
        "steps": 1,
    },
    "gfm_tokens_2d": 16,
    "gfm_tokens_3d": 16,
    # False: f_GFM is broadcast-added as in the paper. True: added through learnable scalar gates
    # initialised at 0, so training starts from the per-modality features (an experiment, not a variant).
    "gfm_gate": False,
    # How F ⊕ f_GFM enters the per-modality MLP (paper eq. mlp2d/mlp3d). "context": F' = F + MLP_delta(F +
    # f_GFM), the global context reaches the tokens only through the MLP branch. "add": F' = MLP(F + f_GFM)
    # with the residual MLP, so f_GFM also rides the skip path and is added raw to every token and hence to
    # the GeM pools; at equal budget it cost 14 AR@1 points here (docs/MODEL.md), so "context" is the
    # default and "add" the ablation `prfusion++-gfm-add`. Checkpoints without the key were trained "add".
    "gfm_merge": "context",
    # True: the GFM's sampled and pooled tokens are L2-normalised before its attention (the authors'
    # use_l2norm_before_fusion), so f_GFM summarises unit-length tokens. False (the shipped models): raw
    # tokens, and the trained f_GFM outweighs the image tokens it is added to (|f_GFM| 8 against 5.6).
    "gfm_unit_tokens": False,
    # True: the descriptor is f_GFM || GeM(F2D) || GeM(F3D) as in the paper; False drops f_GFM (experiment).
    "descriptor_gfm": True,
    # True: the last layer of every fusion residual branch (GFM / LFM attention outputs and MLPs, NDM's W_X)
    # starts at zero, so an untrained fusion network equals late fusion plus f_GFM and the fusion modules
    # learn only what they add to the per-modality features.
    "fusion_zero_init": False,
    # True: each pooled block (2D / 3D GeM) goes through its own linear layer before concatenation.
    "descriptor_fc": False,
    # None: the descriptor is the concatenated blocks as pooled, so training sets each block's share (and
    # switched the image block of every fused model off). {"f_gfm": w, "2d": w, "3d": w}: each block is
    # L2-normalised and scaled by its weight before concatenation, so squared descriptor distances are the
    # weighted sum of the blocks' own (unit) distances; a block missing from the dict gets weight 0.
    "block_weights": None,
    # True: the network has learned stand-ins for a missing camera (image tokens) and a missing LiDAR (one
    # 3D token), trained with modality dropout (training setting ``modality_dropout``), so a fused model
    # answers camera-only and LiDAR-only queries. False: a fused model needs both sensors.
    "missing_sensor_path": False,
    "lfm_window": [1, 1],
    "diffusion": {"k": 25, "solver": "rk4", "steps": 1, "key_dim": 32},
}

# Keys added after checkpoints were shipped, with the behaviour those checkpoints were trained with.
LEGACY_DEFAULTS: dict[str, Any] = {
    "gfm_gate": False,
    "gfm_merge": "add",
    "descriptor_gfm": True,
    "descriptor_fc": False,
    "fusion_zero_init": False,
    "block_weights": None,
    "gfm_unit_tokens": False,
    "image_backbone_kind": "cnn",
    "image_cut_stride": 8,
    "missing_sensor_path": False,
}

_HEADS = ("fusion", "late", "image", "points")
_METRICS = ("ode", "direct", "ones")
_ACTIVATIONS = ("relu", "identity")
_GFM_MERGES = ("add", "context")
_IMAGE_BACKBONES = ("cnn", "efficientnet-lite0")
_FIXED_STEP_SOLVERS = ("euler", "midpoint", "rk4", "explicit_adams", "implicit_adams")


def deep_merge(base: dict, override: dict) -> dict:
    """A new dict: ``base`` with ``override`` merged in, recursing into nested dicts."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def variant_config_path(variant: str) -> Path:
    return CONFIG_DIR / f"{variant}.json"


def load_config(name_or_path: str | Path, overrides: dict | None = None) -> dict:
    """The full config of a variant name (``prfusion++``) or a JSON file path, with ``overrides``."""
    path = Path(name_or_path)
    if path.suffix != ".json":
        path = variant_config_path(str(name_or_path))
        if not path.is_file():
            raise FileNotFoundError(f"unknown model variant {name_or_path!r}; known: {', '.join(VARIANTS)}")
    elif not path.is_file():
        raise FileNotFoundError(f"model config {path} does not exist")
    raw = json.loads(path.read_text())
    raw.pop("comment", None)
    config = deep_merge(DEFAULT_CONFIG, raw)
    if overrides:
        config = deep_merge(config, overrides)
    validate_config(config)
    return config


def with_legacy_defaults(config: dict) -> dict:
    """A stored config completed with the keys it predates (``LEGACY_DEFAULTS``), so code can index it."""
    return {**LEGACY_DEFAULTS, **config}


def validate_config(config: dict) -> None:
    """Raise ValueError naming the bad key, so a typo in a config fails at load, not mid-training."""
    unknown = set(config) - set(DEFAULT_CONFIG) - {"training"}
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)}")
    if config["head"] not in _HEADS:
        raise ValueError(f"head must be one of {_HEADS}, got {config['head']!r}")
    att = config["attention"]
    if att["metric"] not in _METRICS:
        raise ValueError(f"attention.metric must be one of {_METRICS}, got {att['metric']!r}")
    if att["activation"] not in _ACTIVATIONS:
        raise ValueError(f"attention.activation must be one of {_ACTIVATIONS}, got {att['activation']!r}")
    for where, solver in (("attention", att["solver"]), ("diffusion", config["diffusion"]["solver"])):
        if solver not in _FIXED_STEP_SOLVERS:
            raise ValueError(
                f"{where}.solver {solver!r} is not a fixed-step torchdiffeq solver ({_FIXED_STEP_SOLVERS}); "
                "adaptive solvers have unbounded inference cost"
            )
    if config["gfm_merge"] not in _GFM_MERGES:
        raise ValueError(f"gfm_merge must be one of {_GFM_MERGES}, got {config['gfm_merge']!r}")
    weights = config["block_weights"]
    if weights is not None:
        names = descriptor_blocks(config)
        if set(weights) - set(names) or any(w < 0 for w in weights.values()):
            raise ValueError(f"block_weights {weights} must map some of {names} to weights >= 0")
        if not any(weights.get(n, 0) > 0 for n in names):
            raise ValueError(f"block_weights {weights} give every block weight 0")
    if config["channels"] % att["heads"]:
        raise ValueError(f"channels {config['channels']} must be divisible by heads {att['heads']}")
    pre = config["preprocess"]
    if pre["token_voxel_size_m"] < pre["voxel_size_m"]:
        raise ValueError("preprocess.token_voxel_size_m must be >= voxel_size_m")
    kind = config["image_backbone_kind"]
    if kind not in _IMAGE_BACKBONES:
        raise ValueError(f"image_backbone_kind must be one of {_IMAGE_BACKBONES}, got {kind!r}")
    if config["image_cut_stride"] not in (8, 16):
        raise ValueError(f"image_cut_stride must be 8 or 16, got {config['image_cut_stride']!r}")
    if kind == "cnn" and config["image_backbone"]["widths"][-1] != config["channels"]:
        raise ValueError("image_backbone.widths[-1] must equal channels")


def descriptor_blocks(config: dict) -> tuple[str, ...]:
    """The c-wide blocks of the descriptor, in the order ``PlaceNet.forward`` concatenates them."""
    head = config["head"]
    if head in ("image", "points"):
        return ("2d",) if head == "image" else ("3d",)
    gfm = head == "fusion" and config["gfm"] and config["descriptor_gfm"]
    return ("f_gfm", "2d", "3d") if gfm else ("2d", "3d")


def uses_images(config: dict) -> bool:
    return config["head"] in ("fusion", "late", "image")


def uses_points(config: dict) -> bool:
    return config["head"] in ("fusion", "late", "points")


def uses_calibration(config: dict) -> bool:
    return config["head"] == "fusion" and bool(config["lfm"])


CAMERA, LIDAR = "camera", "lidar"


def sensor_sets(config: dict) -> tuple[tuple[str, ...], ...]:
    """The sensor sets a model answers queries from, the full set first. A one-sensor model answers a frame
    that also has the other sensor (ignored); late fusion answers either sensor alone (the missing block
    zeroed, model/network.py); a fused model only if trained with its missing-sensor path."""
    head = config["head"]
    if head == "image":
        return ((CAMERA, LIDAR), (CAMERA,))
    if head == "points":
        return ((CAMERA, LIDAR), (LIDAR,))
    if head == "late" or config.get("missing_sensor_path", False):
        return ((CAMERA, LIDAR), (CAMERA,), (LIDAR,))
    return ((CAMERA, LIDAR),)
