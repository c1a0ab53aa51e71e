"""Model configurations: typed, frozen dataclasses, one default and each variant a JSON override of it.

A variant is a config, not a copy of the network: ``model/configs/<variant>.json`` names the variant
and lists only the keys that differ from ``ModelConfig()`` (the paper's full PRFusion++, by name
``prfusion++-paper``; the shipped ``prfusion++`` adds zero-initialised gates and fusion branches to it).
The variants are the JSON files in that folder, found at import. ``load_config`` reads one, applies
caller overrides and builds a ``ModelConfig``, whose construction checks every field (unknown keys,
wrong types, values outside their choices, inconsistent sizes), so training, serving and the benchmark
all build the same network from the same checked object. Checkpoints store ``to_dict()``, a plain dict.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from model.preprocess import PreprocessConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

Head = Literal["fusion", "late", "image", "points"]
# Fixed-step torchdiffeq solvers only: adaptive ones have unbounded inference cost.
# The sensors of a query frame (``ModelConfig.sensor_sets``).
CAMERA, LIDAR = "camera", "lidar"
FIXED_STEP_SOLVERS = ("euler", "midpoint", "rk4", "explicit_adams", "implicit_adams")


def _check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` converted to ``hint`` (JSON lists -> tuples, dicts -> dataclasses, ints -> floats);
    ValueError naming ``where`` when it does not fit."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _check_value(value, inner, where)
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where} must be one of {args}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            if not isinstance(value, _Section):  # a dataclass of another module (PreprocessConfig)
                _check_fields(value, f"{where}.")
            return value
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a mapping of {hint.__name__} fields, got {value!r}")
        return _from_mapping(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where} must have {len(args)} entries, got {value!r}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_check_value(v, a, f"{where}[{i}]") for i, (v, a) in pairs)
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a mapping, got {value!r}")
        key_hint, value_hint = args
        return {
            _check_value(k, key_hint, f"{where} key"): _check_value(v, value_hint, f"{where}[{k!r}]")
            for k, v in value.items()
        }
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"{where} must be an integer, got {value!r}")
    if hint in (bool, str) and not isinstance(value, hint):
        raise ValueError(f"{where} must be a {hint.__name__}, got {value!r}")
    return value


def _from_mapping(cls: type, data: dict, where: str = "config") -> Any:
    """``cls`` built from a (partial) mapping: keys it lacks take their defaults, unknown keys fail."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)} in {where}; known: {sorted(names)}")
    hints = typing.get_type_hints(cls)
    prefix = "" if where == "config" else f"{where}."
    return cls(**{k: _check_value(v, hints[k], f"{prefix}{k}") for k, v in data.items()})


def _check_fields(obj: Any, where: str) -> None:
    """Each field of a dataclass instance matches its annotation (for instances built without from_dict)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        checked = _check_value(value, hints[f.name], f"{where}{f.name}")
        if checked != value or type(checked) is not type(value):
            object.__setattr__(obj, f.name, checked)  # a list given for a tuple field, an int for a float


def _plain(value: Any) -> Any:
    """JSON-ready form: dataclasses -> dicts, tuples -> lists."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


class _Section:
    """Shared from_dict / to_dict and the field check of every config dataclass."""

    def __post_init__(self) -> None:
        _check_fields(self, f"{type(self).__name__}.")

    @classmethod
    def from_dict(cls, data: dict):
        return _from_mapping(cls, data, "config" if cls is ModelConfig else cls.__name__)

    def to_dict(self) -> dict:
        return _plain(self)


@dataclass(frozen=True)
class ImageBackboneConfig(_Section):
    widths: tuple[int, ...] = (32, 64, 128)
    out_norm: bool = False


@dataclass(frozen=True)
class PointBackboneConfig(_Section):
    point_width: int = 48
    voxel_width: int = 96
    knn: int = 8
    message_layers: int = 2


@dataclass(frozen=True)
class AttentionConfig(_Section):
    """The metric attention of GFM and LFM."""

    heads: int = 4
    # "ode": G_i from dg/dt = act(g W_g), g(0) = F_i; "direct": G_i = F_i W_g; "ones": vanilla attention.
    metric: Literal["ode", "direct", "ones"] = "ode"
    activation: Literal["relu", "identity"] = "relu"
    solver: str = "rk4"
    steps: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_solver("attention", self.solver)


@dataclass(frozen=True)
class DiffusionConfig(_Section):
    """The NDM: top-k neighbour graph, ODE solver and steps over [0, 1]."""

    k: int = 25
    solver: str = "rk4"
    steps: int = 1
    key_dim: int = 32

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_solver("diffusion", self.solver)


def _check_solver(where: str, solver: str) -> None:
    if solver not in FIXED_STEP_SOLVERS:
        raise ValueError(
            f"{where}.solver {solver!r} is not a fixed-step torchdiffeq solver ({FIXED_STEP_SOLVERS}); "
            "adaptive solvers have unbounded inference cost"
        )


@dataclass(frozen=True)
class TrainingConfig(_Section):
    """The training recipe (`prfusion train`); a config's "training" section overrides these, flags of
    the same name override both. Why each value: docs/MODEL.md § Training."""

    train_seeds: tuple[int, ...] = (1001, 1002, 1003, 1004, 1005, 1006)
    # A 120-frame (300 m) validation route, so a random guess scores far below a working model at 25 m.
    val_seed: int = 2002
    eval_seeds: tuple[int, ...] = (3001, 3002)  # reserved for evaluation: recorded, never loaded
    frames: int = 80
    val_frames: int = 120
    epochs: int = 5
    steps_per_epoch: int = 60
    pairs: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    margin: float = 0.2
    positive_m: float = 10.0
    negative_m: float = 50.0
    calib_dropout: float = 0.1
    # Weight of an extra batch-hard triplet loss on each modality block (2D, 3D GeM) of a multi-block
    # descriptor, L2-normalised on its own (MinkLoc++'s per-modality losses). With the fused loss only (0)
    # the image block of the fused models died (GeM inputs all negative).
    block_loss_weight: float = 0.5
    # Curriculum: for the first N epochs anchors and positives come from daylight runs only (sun, overcast,
    # clouds). With night / rain / snow pairs from the start (0) the image-only model collapsed.
    daylight_epochs: int = 3
    # Learning rate of the fusion modules (GFM, LFM, NDM) as a fraction of "lr". The authors train them at
    # 1e-4 against 1e-3 for the point backbone (their tools/options.py: fusion_lr, cloud_lr); 1 = one rate.
    fusion_lr_scale: float = 1.0
    # Modality dropout: the fraction of training frames with one sensor removed (camera or LiDAR, half each),
    # so the network learns its missing-sensor path (config ``missing_sensor_path``; late fusion needs none).
    modality_dropout: float = 0.0
    # The fraction of (complete) training frames with one sensor degraded (model.augment.degrade_points /
    # degrade_image, half each): fewer beams, short range, occluded sector, point loss; dark, blur, dirt.
    sensor_degradation: float = 0.0
    # Learning rate of a pretrained image body (image_backbone_kind efficientnet-lite0) as a fraction of "lr"
    # (0 = frozen); its new 1x1 projection trains at "lr".
    image_lr_scale: float = 1.0
    # Also save the resume state every N steps within an epoch (0: at epoch ends only), so a long run
    # interrupted mid-epoch loses at most N steps.
    checkpoint_every: int = 0
    # The fraction of training images darkened as at dusk or night (model.augment.darken_image: gamma,
    # gain and sensor noise of their own), on top of the photometric jitter every image gets.
    night_augment: float = 0.0
    # True: a pretrained image body's BatchNorm statistics are re-estimated on the training images (its
    # running means move at BN_MOMENTUM); False keeps ImageNet's.
    image_bn_adapt: bool = False
    # Warm start: checkpoints whose tensors start the run wherever the model has a tensor of the same name
    # and shape, later entries over earlier ones; the rest keeps its initialisation. An entry
    # "PATH|src.=dst.,..." takes only the tensors under those name prefixes, renamed (e.g. an image-gem's
    # "image_backbone.=image_backbone.,gem_2d.=gem_cam."). Recorded with what stayed fresh.
    init_from: tuple[str, ...] = ()
    # Learning rate of the block gate (config block_gate) as a fraction of "lr": a tiny MLP from zero whose
    # signal (which block to trust for a degraded frame) is weak within a batch.
    gate_lr_scale: float = 1.0
    # Weight of the block gate's own loss (model/train.py gate_loss): each block's multiplier is pulled
    # towards how well that block alone separates the frame's hardest positive from its hardest negative,
    # relative to the frame's other blocks. 0: the gate learns only through the triplet loss.
    gate_loss_weight: float = 0.0
    # What that loss pulls the gate towards: "margin" (above) or "faults": the sensor faults this batch's
    # augmentation put into each frame (a degraded or removed LiDAR / camera); FAULT_TARGETS, model/train.py.
    gate_target: Literal["margin", "faults"] = "margin"
    seed: int = 0
    # Datasets given by path (any layout `open_dataset` reads) instead of the SynthTown seeds.
    train_data: tuple[str, ...] = ()
    val_data: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        overlap = set(self.train_seeds) & ({self.val_seed} | set(self.eval_seeds))
        if overlap:
            raise ValueError(f"training seeds {sorted(overlap)} are also validation/evaluation towns")
        for name in ("modality_dropout", "sensor_degradation", "night_augment"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"training.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.image_lr_scale < 0:
            raise ValueError(f"training.image_lr_scale must be >= 0, got {self.image_lr_scale!r}")
        if self.checkpoint_every < 0:
            raise ValueError(f"training.checkpoint_every must be >= 0, got {self.checkpoint_every!r}")


@dataclass(frozen=True)
class ModelConfig(_Section):
    """One variant's network (and its training recipe). Defaults: the paper's PRFusion++."""

    variant: str = "prfusion++-paper"
    # Which branches exist and how the descriptor is assembled.
    #   "fusion": full cascade GFM -> (LFM) -> NDM -> GFM; "late": concat of pooled descriptors;
    #   "image" / "points": one modality with GeM.
    head: Head = "fusion"
    gfm: bool = True
    lfm: bool = True
    ndm: bool = True
    normalize_descriptor: bool = True
    channels: int = 128
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    image_backbone: ImageBackboneConfig = field(default_factory=ImageBackboneConfig)
    # "cnn": the small CNN above, trained from scratch (every shipped checkpoint). "efficientnet-lite0": the
    # ImageNet-pretrained EfficientNet-Lite0 of model/efficientnet.py cut at ``image_cut_stride`` (8 or 16)
    # and projected to ``channels``; it expects preprocess image_mean / image_std 0.5 (its [-1, 1] input).
    image_backbone_kind: Literal["cnn", "efficientnet-lite0"] = "cnn"
    image_cut_stride: Literal[8, 16] = 8
    point_backbone: PointBackboneConfig = field(default_factory=PointBackboneConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    gfm_tokens_2d: int = 16
    gfm_tokens_3d: int = 16
    # False: f_GFM is broadcast-added as in the paper. True: added through learnable scalar gates
    # initialised at 0, so training starts from the per-modality features.
    gfm_gate: bool = False
    # How F ⊕ f_GFM enters the per-modality MLP (paper eq. mlp2d/mlp3d). "context": F' = F + MLP_delta(F +
    # f_GFM), the global context reaches the tokens only through the MLP branch. "add": F' = MLP(F + f_GFM)
    # with the residual MLP, so f_GFM also rides the skip path and is added raw to every token and hence to
    # the GeM pools; it trained worse (docs/experiments/2026-12-14-gfm-merge.md), so "context" is the
    # default and "add" the ablation `prfusion++-gfm-add`. Checkpoints without the key were trained "add"
    # (LEGACY_DEFAULTS).
    gfm_merge: Literal["add", "context"] = "context"
    # True: the GFM's sampled and pooled tokens are L2-normalised before its attention (the authors'
    # use_l2norm_before_fusion), so f_GFM summarises unit-length tokens. False (the shipped models): raw
    # tokens, and the trained f_GFM can outweigh the image tokens it is added to (`model.gfm_stats`).
    gfm_unit_tokens: bool = False
    # True: the descriptor is f_GFM || GeM(F2D) || GeM(F3D) as in the paper; False drops f_GFM (experiment).
    descriptor_gfm: bool = True
    # True: the last layer of every fusion residual branch (GFM / LFM attention outputs and MLPs, NDM's W_X)
    # starts at zero, so an untrained fusion network equals late fusion plus f_GFM and the fusion modules
    # learn only what they add to the per-modality features.
    fusion_zero_init: bool = False
    # True: each pooled block (2D / 3D GeM) goes through its own linear layer before concatenation.
    descriptor_fc: bool = False
    # None: the descriptor is the concatenated blocks as pooled, so training sets each block's share.
    # {"f_gfm": w, "2d": w, "3d": w}: each block is L2-normalised and scaled by its weight before
    # concatenation, so squared descriptor distances are the weighted sum of the blocks' own (unit)
    # distances; a block missing from the dict gets weight 0.
    block_weights: dict[str, float] | None = None
    # True: the network has learned stand-ins for a missing camera (image tokens) and a missing LiDAR (one
    # 3D token), trained with modality dropout (training setting ``modality_dropout``), so a fused model
    # answers camera-only and LiDAR-only queries. False: a fused model needs both sensors.
    missing_sensor_path: bool = False
    # True (fusion head): a fourth block "cam", the image features GeM-pooled before fusion, so the
    # descriptor keeps a camera-only view of the place that a degraded LiDAR cannot spoil.
    camera_block: bool = False
    # True (fusion head): a last block "lidar" from a second point backbone of its own, never fused, so the
    # descriptor keeps a LiDAR-only view as good as the points model's that a degraded camera cannot spoil
    # (the fused "3d" block carries the image too). Warm-started from points.pt (docs/MODEL.md).
    lidar_block: bool = False
    # True (fusion head): a last block "image" from a second image backbone of its own, never fused, so the
    # descriptor keeps a camera-only view as good as the image-gem-lite0 model's that a degraded LiDAR cannot
    # spoil (the fused blocks carry the LiDAR, and "cam" shares their fine-tuned backbone). Warm-started
    # from image-gem-lite0.pt (docs/MODEL.md).
    image_block: bool = False
    # True (with image_block and lidar_block): no second backbones. The "image" and "lidar" blocks pool the
    # fused network's own backbone features before fusion, and both backbones are frozen at the
    # single-sensor models' weights (training.init_from: image-gem-lite0.pt, points.pt), so those two blocks
    # are those models' descriptors and only fusion is trained: one image and one point backbone per frame.
    expert_backbones: bool = False
    # True (needs block_gate): only queries are gated; a map frame (``Batch.is_map``: enrolment) takes the
    # fixed block_weights. Why: the final normalisation turns per-frame map multipliers into per-place
    # score scales that drown the small blocks a degraded query should rank by (docs/MODEL.md).
    gate_queries_only: bool = False
    # True (needs block_weights): model/gate.py's sensor-quality gate scales each unit block per frame.
    block_gate: bool = False
    # Which quality statistics the gate reads (model/gate.py FEATURE_SETS): 1, the first gate's 12; 2 adds
    # three of how much of the image is without detail where a scene has detail (a blotch, a covered lens).
    gate_features: int = 1
    lfm_window: tuple[int, int] = (1, 1)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.expert_backbones and not (self.image_block and self.lidar_block):
            raise ValueError("expert_backbones pools the backbones into the image and lidar blocks: set both")
        if self.block_weights is not None:
            names = self.descriptor_blocks
            weights = self.block_weights
            if set(weights) - set(names) or any(w < 0 for w in weights.values()):
                raise ValueError(f"block_weights {weights} must map some of {names} to weights >= 0")
            if not any(weights.get(n, 0) > 0 for n in names):
                raise ValueError(f"block_weights {weights} give every block weight 0")
        own_blocks = self.camera_block or self.lidar_block or self.image_block
        if (own_blocks or self.block_gate) and self.head != "fusion":
            raise ValueError("camera_block, lidar_block, image_block and block_gate are for the fusion head")
        if self.image_block and self.image_backbone_kind != "efficientnet-lite0":
            raise ValueError("image_block is an EfficientNet-Lite0 backbone: image_backbone_kind must match")
        if self.gate_queries_only and not self.block_gate:
            raise ValueError("gate_queries_only needs block_gate")
        if self.gate_features not in (1, 2):
            raise ValueError(f"gate_features {self.gate_features} must be 1 or 2 (see model/gate.py)")
        if self.block_gate and self.block_weights is None:
            raise ValueError("block_gate needs block_weights (it scales the unit-normalised blocks)")
        if self.channels % self.attention.heads:
            raise ValueError(f"channels {self.channels} must be divisible by heads {self.attention.heads}")
        if self.preprocess.token_voxel_size_m < self.preprocess.voxel_size_m:
            raise ValueError("preprocess.token_voxel_size_m must be >= voxel_size_m")
        if self.image_backbone_kind == "cnn" and self.image_backbone.widths[-1] != self.channels:
            raise ValueError("image_backbone.widths[-1] must equal channels")
        answers = self.sensor_sets
        if self.training.modality_dropout > 0 and not ((CAMERA,) in answers and (LIDAR,) in answers):
            raise ValueError(
                f"training.modality_dropout needs a model that answers either sensor alone (late fusion, or "
                f"a fused model with missing_sensor_path); {self.variant} answers {answers}"
            )

    @classmethod
    def from_stored(cls, data: dict) -> ModelConfig:
        """The config a checkpoint stored, completed with the keys it predates (``LEGACY_DEFAULTS``)."""
        return cls.from_dict({**LEGACY_DEFAULTS, **data})

    def merged(self, overrides: dict) -> ModelConfig:
        """A new config: this one with ``overrides`` (nested, partial) merged in."""
        return ModelConfig.from_dict(deep_merge(self.to_dict(), overrides))

    @property
    def descriptor_blocks(self) -> tuple[str, ...]:
        """The c-wide blocks of the descriptor, in the order ``PlaceNet.forward`` concatenates them."""
        if self.head in ("image", "points"):
            return ("2d",) if self.head == "image" else ("3d",)
        gfm = self.head == "fusion" and self.gfm and self.descriptor_gfm
        blocks = ("f_gfm", "2d", "3d") if gfm else ("2d", "3d")
        if self.head == "fusion":
            blocks = (*blocks, "cam") if self.camera_block else blocks
            blocks = (*blocks, "lidar") if self.lidar_block else blocks
            blocks = (*blocks, "image") if self.image_block else blocks
        return blocks

    @property
    def uses_images(self) -> bool:
        return self.head in ("fusion", "late", "image")

    @property
    def uses_points(self) -> bool:
        return self.head in ("fusion", "late", "points")

    @property
    def uses_calibration(self) -> bool:
        return self.head == "fusion" and self.lfm

    @property
    def sensor_sets(self) -> tuple[tuple[str, ...], ...]:
        """The sensor sets a model answers queries from, the full set first. A one-sensor model answers a
        frame that also has the other sensor (ignored); late fusion answers either sensor alone (the missing
        block zeroed, model/network.py); a fused model only if trained with its missing-sensor path."""
        if self.head == "image":
            return ((CAMERA, LIDAR), (CAMERA,))
        if self.head == "points":
            return ((CAMERA, LIDAR), (LIDAR,))
        if self.head == "late" or self.missing_sensor_path:
            return ((CAMERA, LIDAR), (CAMERA,), (LIDAR,))
        return ((CAMERA, LIDAR),)


# Keys added after checkpoints were shipped, with the behaviour those checkpoints were trained with. A
# stored config lacking "training" gets the defaults: the recipe a checkpoint was trained with is its
# meta["settings"] (model/checkpoint.py fills it from there).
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
    "camera_block": False,
    "lidar_block": False,
    "image_block": False,
    "expert_backbones": False,
    "gate_queries_only": False,
    "block_gate": False,
    "gate_features": 1,
}


def deep_merge(base: dict, override: dict) -> dict:
    """A new dict: ``base`` with ``override`` merged in, recursing into nested dicts."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def discover_variants(config_dir: Path = CONFIG_DIR) -> tuple[str, ...]:
    """The variant names: one per ``<variant>.json`` in ``config_dir``, sorted."""
    return tuple(sorted(p.stem for p in config_dir.glob("*.json")))


VARIANTS = discover_variants()


def variant_config_path(variant: str) -> Path:
    return CONFIG_DIR / f"{variant}.json"


def load_config(name_or_path: str | Path, overrides: dict | None = None) -> ModelConfig:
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
    return ModelConfig.from_dict(deep_merge(raw, overrides or {}))
