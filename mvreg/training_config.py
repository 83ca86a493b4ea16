"""Dataclass configuration of the training stage, presets, and TOML / YAML / JSON loading.

A config file has one table per section (``[data]``, ``[detector]``, ``[sampling]``, ``[model]``,
``[loss]``, ``[optim]``, ``[train]``), each holding fields of the dataclass of the same name, e.g.::

    preset = "cpu"          # optional: start from a preset, then apply the tables below

    [train]
    steps = 2000
    batch_size = 8

    [loss]
    single_view = true

Unknown sections or keys are errors that name the key and list the valid ones. Precedence when training:
preset < config file < command-line options.

Over 500 lines: it is the training's one schema — the seven section dataclasses with their checks, the presets
and the file loaders — read top to bottom as the list of every setting; split, a setting's default, check and
preset would sit in different files.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .data.phantom import DEFAULT_FOV_MM
from .sampling import DIFFPOSE_SOD_MM, PoseDistribution

#: How a training step runs (``train.step_mode``, see :class:`TrainConfig`).
STEP_MODES = ("auto", "eager", "graph")

_DIST = PoseDistribution()  # the sampling defaults (DiffPose's spreads in our axes)

__all__ = [
    "PRESETS",
    "Config",
    "ConfigError",
    "DataConfig",
    "DetectorConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "SamplingConfig",
    "TrainConfig",
    "DIFFPOSE_STEP_FACTOR",
    "SINGLE_VIEW_RECIPES",
    "apply_overrides",
    "apply_single_view_recipe",
    "dump_toml",
    "from_dict",
    "load_config_file",
    "preset",
    "single_view_recipe",
    "to_dict",
]


class ConfigError(ValueError):
    """A configuration problem (unknown key, wrong type, invalid value)."""


#: Full DeepFluoro detector side after DiffPose's 1536 → 1436 px crop, at 0.194 mm pixels (mm).
DEEPFLUORO_DETECTOR_MM = 1436 * 0.194


@dataclass
class DataConfig:
    """Where the CT comes from and how DRRs are made from it.

    Attributes:
        volume: a CT (HU): NIfTI, or with the ``formats`` extra a DICOM series folder, NRRD or MHA / MHD
            (:func:`mvreg.data.load_ct`); ``None`` uses the built-in phantom.
        landmarks: landmarks (world mm) for the validation mTRE — CSV, JSON or 3D Slicer markups (``.mrk.json``,
            ``.fcsv``), any names (:func:`mvreg.data.load_landmarks`); the phantom has its own. Without any, mTRE
            uses the 8 corners of the central half of the volume.
        world: world axes of the CT's affine: ``"RAS"`` for every CT file ``load_ct`` reads (ITK's LPS formats
            are converted to RAS on loading); used to build the PA reference view and to convert landmark
            files that state the other frame.
        phantom_shape: phantom voxels (X, Y, Z).
        phantom_fov_mm: phantom extent (mm).
        phantom_seed: phantom anatomy seed.
        intensity: ``"diffdrr"`` — DiffDRR's bone-weighted density (DiffPose's); ``"mu"`` — linear attenuation
            (mm⁻¹) with bone (> 350 HU) scaled by the multiplier.
        bone_multiplier: (low, high) of the per-batch uniform bone contrast multiplier (DiffPose: U(1, 10)).
        val_bone_multiplier: fixed multiplier of the validation images.
        noise_max: per image, Gaussian noise of standard deviation ``U(0, noise_max) × image std`` is added to
            the network's input (the loss compares with the clean image).
        method: renderer, ``"siddon"`` (exact) or ``"trilinear"``.
        specimen: with ``volume`` a DeepFluoro HDF5 file (``.h5``), the specimen: paper number ``1``–``6`` or
            group name (``"17-1882"``); its CT (HU, LPS), landmarks and ``world = "LPS"`` come from the file.
        mask: a label volume (integer labels, any format ``volume`` may have) on the CT's voxel grid: the DRRs
            then render only the structures ``labels`` names (:func:`mvreg.data.load_structure_mask`).
        labels: the labels of ``mask`` to render; ``None`` with a mask: every nonzero label.
    """

    volume: str | None = None
    specimen: str | None = None
    landmarks: str | None = None
    world: str = "RAS"
    phantom_shape: tuple[int, int, int] = (64, 64, 64)
    phantom_fov_mm: tuple[float, float, float] = DEFAULT_FOV_MM
    phantom_seed: int = 0
    intensity: str = "diffdrr"
    bone_multiplier: tuple[float, float] = (1.0, 10.0)
    val_bone_multiplier: float = 2.5
    noise_max: float = 0.05
    method: str = "siddon"
    mask: str | None = None
    labels: tuple[int, ...] | None = None

    def validate(self) -> None:
        if self.volume is not None and self.volume.lower().endswith((".h5", ".hdf5")) and not self.specimen:
            raise ConfigError(
                f"data.volume {self.volume!r} is a DeepFluoro file: set data.specimen (1-6 or a name)"
            )
        if self.world not in ("RAS", "LPS"):
            raise ConfigError(f"data.world must be 'RAS' or 'LPS', got {self.world!r}")
        if self.intensity not in ("diffdrr", "mu"):
            raise ConfigError(f"data.intensity must be 'diffdrr' or 'mu', got {self.intensity!r}")
        if self.method not in ("siddon", "trilinear"):
            raise ConfigError(f"data.method must be 'siddon' or 'trilinear', got {self.method!r}")
        if len(self.phantom_shape) != 3 or any(int(n) < 8 for n in self.phantom_shape):
            raise ConfigError(f"data.phantom_shape must be 3 sizes >= 8, got {self.phantom_shape}")
        lo, hi = self.bone_multiplier
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ConfigError(
                f"data.bone_multiplier must be (low, high) with 0 < low <= high, got {self.bone_multiplier}"
            )
        if not self.val_bone_multiplier > 0:
            raise ConfigError(f"data.val_bone_multiplier must be positive, got {self.val_bone_multiplier}")
        if not (0 <= self.noise_max < 10):
            raise ConfigError(f"data.noise_max must be in [0, 10), got {self.noise_max}")
        if self.labels is not None:
            if self.mask is None:
                raise ConfigError("data.labels needs data.mask (the label volume they refer to)")
            labels = tuple(self.labels)
            if not labels or any(isinstance(k, bool) or not isinstance(k, int) or k < 0 for k in labels):
                raise ConfigError(f"data.labels must be non-negative integers, got {self.labels!r}")
            self.labels = labels


@dataclass
class DetectorConfig:
    """The simulated C-arm detector (square, principal point at the centre).

    Attributes:
        size: pixels per side (the network's input resolution).
        sdd: source-to-detector distance, mm (DeepFluoro: 1020).
        extent_mm: detector side, mm (DeepFluoro after DiffPose's crop: 1436 × 0.194 = 278.6 mm); the pixel
            spacing is ``extent_mm / size``.
    """

    size: int = 64
    sdd: float = 1020.0
    extent_mm: float = DEEPFLUORO_DETECTOR_MM

    def validate(self) -> None:
        if not (isinstance(self.size, int) and self.size >= 8):
            raise ConfigError(f"detector.size must be an integer >= 8, got {self.size!r}")
        if not (self.sdd > 0 and self.extent_mm > 0):
            raise ConfigError("detector.sdd and detector.extent_mm must be positive")


@dataclass
class SamplingConfig:
    """Training pose distribution (see :class:`mvreg.sampling.PoseDistribution`; iso-frame axes x columns,
    y rows, z depth; rad and mm).

    Attributes:
        views: views per training sample ``N`` (the paper: 2).
        mode: ``"temporal"`` — the paper's §3B: views near one reference, tied by sampled twists
            (``ε_i = ε_1 + ε``); ``"fixed"`` — §3C: two fixed views (PA and LAT) related by a known rotation
            ``fixed_theta`` about the patient's long axis through the CT centre, both seeing one shared patient
            twist (``ΔT_ε = T_trans``, :mod:`mvreg.fixed_views`; needs ``views = 2``; the twist spread is 0).
        fixed_theta: angle between the fixed views, rad (π/2: PA + LAT).
        reference: the reference view, ``"pa"`` (source posterior) or ``"ap"`` (source anterior).
        sod: source-to-isocentre distance of the reference view, mm.
        rot_mean, rot_std, trans_mean, trans_std, twist_variance_factor: the distribution of ``ε_1`` and of the
            inter-view twists (defaults: DiffPose's, mapped to these axes by
            :data:`mvreg.sampling.DIFFPOSE_AXES`: rotation σ 0.2 / 0.25 / 0.1 rad about columns / rows (the long
            axis) / depth (the beam)).
    """

    views: int = 2
    mode: str = "temporal"
    fixed_theta: float = math.pi / 2
    reference: str = "pa"
    sod: float = DIFFPOSE_SOD_MM
    rot_mean: tuple[float, float, float] = _DIST.rot_mean
    rot_std: tuple[float, float, float] = _DIST.rot_std
    trans_mean: tuple[float, float, float] = _DIST.trans_mean
    trans_std: tuple[float, float, float] = _DIST.trans_std
    twist_variance_factor: float = _DIST.twist_variance_factor

    def validate(self) -> None:
        if not (isinstance(self.views, int) and self.views >= 1):
            raise ConfigError(f"sampling.views must be an integer >= 1, got {self.views!r}")
        if not self.sod > 0:
            raise ConfigError(f"sampling.sod must be positive (mm), got {self.sod}")
        if self.mode not in ("temporal", "fixed"):
            raise ConfigError(f"sampling.mode must be 'temporal' or 'fixed', got {self.mode!r}")
        if self.mode == "fixed" and self.views != 2:
            raise ConfigError(
                f"sampling.mode = 'fixed' needs sampling.views = 2 (PA + LAT), got {self.views}"
            )
        if not (math.isfinite(self.fixed_theta) and abs(self.fixed_theta) <= math.pi):
            raise ConfigError(f"sampling.fixed_theta must be in [-pi, pi] rad, got {self.fixed_theta}")
        if self.reference not in ("pa", "ap"):
            raise ConfigError(f"sampling.reference must be 'pa' or 'ap', got {self.reference!r}")
        self.distribution()  # validates the numbers

    def view_angles(self) -> tuple[float, ...] | None:
        """Per-view rig angles (rad) in ``"fixed"`` mode (``(0, fixed_theta)``); ``None`` in ``"temporal"``."""
        return (0.0, float(self.fixed_theta)) if self.mode == "fixed" else None

    def distribution(self):
        """The :class:`~mvreg.sampling.PoseDistribution`; in ``"fixed"`` mode the views share one twist (the
        inter-view twist spread is 0: their relation is the known rotation, not a sampled twist)."""
        from .sampling import PoseDistribution

        try:
            return PoseDistribution(
                rot_mean=self.rot_mean,
                rot_std=self.rot_std,
                trans_mean=self.trans_mean,
                trans_std=self.trans_std,
                twist_variance_factor=0.0 if self.mode == "fixed" else self.twist_variance_factor,
            )
        except ValueError as exc:
            raise ConfigError(f"sampling: {exc}") from exc


@dataclass
class ModelConfig:
    """Pose regressor (:class:`mvreg.model.PoseRegressor`).

    Attributes:
        norm: ``"group"`` (DiffPose), ``"batch"``, ``"instance"`` or ``"none"``.
        norm_groups: GroupNorm groups.
        hidden: MLP hidden width.
        standardize_outputs: predict twists in units of the sampling σ around μ (see the model docstring).

    ``hidden = 0``: no hidden layer, one ``Linear(512, 6)`` (DiffPose's two linear heads).
    """

    norm: str = "group"
    norm_groups: int = 32
    hidden: int = 256
    standardize_outputs: bool = True

    def validate(self) -> None:
        from .model import NORMS

        if self.norm not in NORMS:
            raise ConfigError(f"model.norm must be one of {NORMS}, got {self.norm!r}")
        if not (isinstance(self.hidden, int) and self.hidden >= 0):
            raise ConfigError(f"model.hidden must be an integer >= 0 (0: one linear layer), got {self.hidden!r}")


@dataclass
class LossConfig:
    """Loss weights (the paper: β1 = 0.7, β2 = 0.3, γ = 1e-2); ``single_view`` trains the DiffPose-style
    baseline without the cross term."""

    beta_local: float = 0.7
    beta_cross: float = 0.3
    gamma: float = 1e-2
    single_view: bool = False

    def validate(self) -> None:
        for name in ("beta_local", "beta_cross", "gamma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"loss.{name} must be finite and >= 0, got {v}")


@dataclass
class OptimConfig:
    """Adam with linear warm-up then cosine decay.

    Attributes:
        lr: peak learning rate (the paper: 1e-3).
        warmup_steps: linear warm-up length.
        final_lr_ratio: learning rate at the last step, as a fraction of ``lr``.
        weight_decay: Adam's L2 weight decay.
        grad_clip: maximum global gradient norm (0 disables clipping).
    """

    lr: float = 1e-3
    warmup_steps: int = 50
    final_lr_ratio: float = 0.01
    weight_decay: float = 0.0
    grad_clip: float = 10.0

    def validate(self) -> None:
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"optim.lr must be positive, got {self.lr}")
        if self.warmup_steps < 0 or not (0 <= self.final_lr_ratio <= 1) or self.grad_clip < 0:
            raise ConfigError(
                "optim: warmup_steps >= 0, 0 <= final_lr_ratio <= 1 and grad_clip >= 0 are required"
            )


@dataclass
class TrainConfig:
    """The training loop.

    Attributes:
        steps: optimisation steps in total (each: ``batch_size`` samples of ``views`` images per process).
        batch_size: samples per step and process.
        steps_per_epoch: validation (and an epoch of logging) every this many steps.
        val_samples: fixed held-out multi-view samples for validation.
        val_seed: seed of the held-out set (independent of ``seed``).
        seed: seed of the model initialisation and of the training samples.
        device: ``"auto"`` (CUDA if available, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:K"``.
        out: output directory (checkpoints, logs, resolved config).
        log_every: progress line every this many steps.
        ckpt_every: checkpoint every this many steps (and always at the end).
        amp: bfloat16 autocast for the network on CUDA (renders stay float32).
        threads: CPU threads for torch (0 = torch's default).
        step_mode: how a training step runs (:data:`STEP_MODES`): ``"eager"`` (op by op), ``"graph"`` (CUDA
            only: the whole step captured once as a CUDA graph and replayed) or ``"auto"`` (graph on one CUDA
            process, eager otherwise; a capture that fails falls back to eager with one line saying why).
        channels_last: the network's weights and activations in channels-last memory order (CUDA only).
    """

    steps: int = 1000
    batch_size: int = 8
    steps_per_epoch: int = 100
    val_samples: int = 32
    val_seed: int = 12345
    seed: int = 0
    device: str = "auto"
    out: str = "runs/mvreg"
    log_every: int = 10
    ckpt_every: int = 500
    amp: bool = False
    threads: int = 0
    step_mode: str = "auto"
    channels_last: bool = False

    def validate(self) -> None:
        for name in ("steps", "batch_size", "steps_per_epoch", "val_samples", "log_every", "ckpt_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"train.{name} must be a positive integer, got {v!r}")
        if not (isinstance(self.threads, int) and self.threads >= 0):
            raise ConfigError(f"train.threads must be an integer >= 0, got {self.threads!r}")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ConfigError(f"train.device must be 'auto', 'cpu', 'cuda' or 'cuda:K', got {self.device!r}")
        if self.step_mode not in STEP_MODES:
            raise ConfigError(f"train.step_mode must be one of {', '.join(STEP_MODES)}, got {self.step_mode!r}")
        if self.step_mode == "graph" and self.device == "cpu":
            raise ConfigError("train.step_mode = 'graph' needs a CUDA device (use 'auto' or 'eager' on the CPU)")


@dataclass
class Config:
    """The whole training configuration; ``preset`` records which preset it started from."""

    preset: str = "cpu"
    data: DataConfig = field(default_factory=DataConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> Config:
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if hasattr(section, "validate"):
                section.validate()
        if self.model.norm == "instance" and self.detector.size < 64:
            raise ConfigError("model.norm = 'instance' needs detector.size >= 64 (ResNet18 downsamples 32x)")
        if self.sampling.views < 2 and not self.loss.single_view:
            raise ConfigError(
                "the cross-view loss needs sampling.views >= 2 (or set loss.single_view = true)"
            )
        return self


_SECTIONS = ("data", "detector", "sampling", "model", "loss", "optim", "train")

#: Preset overrides of the defaults. ``cpu``: finishes in under 10 minutes on 2 CPU cores (64² DRRs of a
#: 64³ phantom). ``gpu``: the paper's scale — 256² DRRs, batch 8 pairs, 25,000 steps = 200,000 pairs =
#: 400,000 DRRs (200k samples + 200k twisted), DiffPose's 256³-class volume.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
        "train": {"steps": 800, "batch_size": 8, "steps_per_epoch": 80, "val_samples": 32, "ckpt_every": 200},
        "optim": {"warmup_steps": 40},
    },
    "gpu": {
        "data": {"phantom_shape": (256, 256, 256)},
        "detector": {"size": 256},
        "train": {
            "steps": 25_000,
            "batch_size": 8,
            "steps_per_epoch": 500,
            "val_samples": 128,
            "ckpt_every": 2500,
            "log_every": 50,
        },
        "optim": {"warmup_steps": 1000},
    },
}


#: The single-view baselines (``mvreg.train --single-view [RECIPE]``), applied over the preset:
#:
#: ``diffpose`` — DiffPose's recipe where it differs from ours: training samples one view around the reference
#: (no twisted views: ``sampling.views = 1``); its heads, two linear layers on the 512 ResNet features (3 rotation
#: + 3 translation = one ``Linear(512, 6)``, ``model.hidden = 0``) predicting raw log coordinates
#: (``standardize_outputs = false``); its DRR budget, 8 images per step for 100 × 1000 steps = 800,000 DRRs, twice
#: the paper's 400,000, i.e. :data:`DIFFPOSE_STEP_FACTOR` × the preset's steps at 8 single views (not 8 pairs) per
#: step. Its loss is our local term alone (1 − NCC + γ·GEO). Its refinement is the ``diffpose`` registration
#: preset (``mvreg.register``).
#:
#: ``ablation`` — ours with the cross-view term off and everything else equal (pairs with twists, our heads and
#: budget).
SINGLE_VIEW_RECIPES = ("diffpose", "ablation")

#: DiffPose's steps relative to the paper's: 800,000 / 400,000 DRRs, at 8 instead of 16 target DRRs per step.
DIFFPOSE_STEP_FACTOR = 4


def apply_single_view_recipe(cfg: Config, recipe: str) -> Config:
    """Turn ``cfg`` (a preset) into a single-view baseline: ``"diffpose"`` or ``"ablation"`` (see
    :data:`SINGLE_VIEW_RECIPES`)."""
    if recipe not in SINGLE_VIEW_RECIPES:
        raise ConfigError(f"unknown single-view recipe {recipe!r}; choose one of {SINGLE_VIEW_RECIPES}")
    cfg.loss.single_view = True
    if recipe == "diffpose":
        cfg.sampling.views = 1
        cfg.model.hidden = 0
        cfg.model.standardize_outputs = False
        k = DIFFPOSE_STEP_FACTOR
        cfg.train.steps *= k
        cfg.train.steps_per_epoch *= k
        cfg.train.ckpt_every *= k
        cfg.optim.warmup_steps *= k
    return cfg


def single_view_recipe(cfg: Config) -> str | None:
    """Which baseline a config trains: ``"diffpose"``, ``"ablation"`` or ``None`` (the cross-view model)."""
    if not cfg.loss.single_view:
        return None
    if cfg.sampling.views == 1 and cfg.model.hidden == 0:
        return "diffpose"
    return "ablation"


def preset(name: str) -> Config:
    """A fresh :class:`Config` of the named preset (``"cpu"`` or ``"gpu"``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    cfg = Config(preset=name)
    apply_overrides(cfg, PRESETS[name], source=f"preset {name!r}")
    return cfg


def _coerce(value: Any, default: Any, annotation: str, where: str) -> Any:
    """Convert a value read from a file or the command line to the type of the field's default."""
    optional = "None" in annotation
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where} cannot be empty")
    if isinstance(default, bool) or annotation == "bool":
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    if annotation.startswith("tuple[int, ...]"):  # a list of any length, e.g. data.labels
        if isinstance(value, (int, str)) and not isinstance(value, bool):
            value = [v for v in str(value).replace("(", "").replace(")", "").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list of integers, got {value!r}")
        return tuple(_coerce(v, 0, "int", where) for v in value)
    if isinstance(default, tuple):
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ConfigError(f"{where} must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_coerce(v, d, type(d).__name__, where) for v, d in zip(value, default))
    if isinstance(default, int) or annotation == "int":
        if isinstance(value, bool):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    if isinstance(default, float) or annotation == "float":
        if isinstance(value, bool):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where} must be a number, got {value!r}") from None
    if isinstance(value, (str, Path)):
        return str(value)
    if "str" in annotation and isinstance(value, int) and not isinstance(value, bool):
        return str(value)  # e.g. `specimen = 1` in a TOML file
    raise ConfigError(f"{where} must be a string, got {value!r}")


def apply_overrides(cfg: Config, overrides: dict[str, Any], source: str = "overrides") -> Config:
    """Apply ``{section: {key: value}}`` (and an optional top-level ``preset``, ignored here) onto ``cfg``.

    Raises:
        ConfigError: an unknown section or key (naming it and the valid ones), or a value of the wrong type.
    """
    if not isinstance(overrides, dict):
        raise ConfigError(f"{source}: expected a table of sections, got {type(overrides).__name__}")
    for section, table in overrides.items():
        if section == "preset":
            continue
        if section not in _SECTIONS:
            raise ConfigError(
                f"{source}: unknown section {section!r}; valid sections: {', '.join(_SECTIONS)}"
            )
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table of keys, got {table!r}")
        target = getattr(cfg, section)
        fields = {f.name: f for f in dataclasses.fields(target)}
        for key, value in table.items():
            if key not in fields:
                raise ConfigError(
                    f"{source}: unknown key {section}.{key}; valid keys in [{section}]: {', '.join(fields)}"
                )
            f = fields[key]
            default = getattr(target, key)
            if default is None:
                default = f.default
            setattr(target, key, _coerce(value, default, str(f.type), f"{source}: {section}.{key}"))
    return cfg


def load_config_file(path) -> dict[str, Any]:
    """Read a config file (``.toml``, ``.yaml`` / ``.yml`` or ``.json``) into ``{section: {key: value}}``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    suffix = path.suffix.lower()
    text = path.read_text(encoding="utf-8")
    try:
        if suffix == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                try:
                    import tomli as tomllib
                except ModuleNotFoundError:
                    raise ConfigError("reading TOML on Python 3.10 needs the 'tomli' package") from None
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ModuleNotFoundError:
                raise ConfigError(
                    f"{path}: YAML configs need PyYAML (pip install pyyaml), or use TOML"
                ) from None
            data = yaml.safe_load(text) or {}
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"{path}: config files must be .toml, .yaml, .yml or .json, got {suffix!r}")
    except ConfigError:
        raise
    except Exception as exc:  # tomllib / yaml / json parse errors
        raise ConfigError(f"could not parse config file {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table of sections")
    return data


def to_dict(cfg: Config) -> dict[str, Any]:
    """Plain ``{preset, section: {key: value}}`` (tuples as lists), e.g. for checkpoints and JSON."""
    out: dict[str, Any] = {"preset": cfg.preset}
    for name in _SECTIONS:
        out[name] = {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(getattr(cfg, name)).items()
        }
    return out


def from_dict(data: dict[str, Any]) -> Config:
    """Inverse of :func:`to_dict` (starting from the preset it names), validated."""
    cfg = preset(data.get("preset", "cpu"))
    return apply_overrides(
        cfg, {k: v for k, v in data.items() if k != "preset"}, source="saved config"
    ).validate()


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def dump_toml(cfg: Config) -> str:
    """The config as TOML text that :func:`load_config_file` reads back to an equal config (``None`` values,
    which TOML cannot hold, are written as comments and read back as the default ``None``)."""
    d = to_dict(cfg)
    lines = [f"preset = {_toml_value(d['preset'])}", ""]
    for name in _SECTIONS:
        lines.append(f"[{name}]")
        for k, v in d[name].items():
            lines.append(f"# {k} = (none)" if v is None else f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)
