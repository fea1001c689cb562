"""Frozen configuration of a NeRF run, with named presets.

Every switch of the paper's ablation (Table 2) is a field here, never a code edit:
no positional encoding (``field.positional_encoding``), no view dependence
(``field.view_dependence``), no hierarchical sampling (``sampling.hierarchical``), the number of
frequencies L (``field.pos_freqs``), N_c / N_f (``sampling.n_coarse`` / ``n_fine``) and the number of
training images (``data.n_train_images``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from pipeline.core.errors import ConfigError


@dataclass(frozen=True)
class FieldConfig:
    kind: Literal["mlp", "hashgrid"] = "mlp"  # the paper's MLP, or the fast hash-grid field
    depth: int = 8  # layers in the trunk
    width: int = 256  # units per trunk layer
    skips: tuple[int, ...] = (4,)  # the encoded input is concatenated to the output of these layers
    pos_freqs: int = 10  # L for positions: frequencies 2^0 .. 2^(L-1)
    dir_freqs: int = 4  # L for view directions
    positional_encoding: bool = True  # False: raw coordinates into the MLP (ablation row 2; hashgrid: no grid)
    include_input: bool = True  # gamma(p) also carries p itself, as the reference code does
    view_dependence: bool = True  # False: colour from position features only (ablation row 3)
    color_width: int = 128  # hidden units of the colour head
    density_activation: Literal["softplus", "relu"] = "softplus"  # see nerf.fields
    # hashgrid only (nerf.encodings / nerf.fast):
    levels: int = 16  # L resolution levels
    features_per_level: int = 2  # F features per level
    log2_table_size: int = 19  # T = 2^log2_table_size entries per level
    base_resolution: int = 16  # N_min, coarsest level
    finest_resolution: int = 1024  # N_max, finest level (the adaptive rule derives it from the pixel footprint)
    hidden_width: int = 64  # width of the tiny density and colour MLPs
    sh_degree: int = 4  # spherical-harmonics degree of the view direction (colour MLP input)


@dataclass(frozen=True)
class SamplingConfig:
    n_coarse: int = 64  # N_c stratified samples per ray
    n_fine: int = 128  # N_f extra samples from the coarse weights (hierarchical only)
    hierarchical: bool = True  # False: a single network with n_coarse samples (ablation row 4);
    # hashgrid: False keeps the occupancy grid all-occupied (no empty-space skipping)
    perturb: bool = True  # stratified jitter during training (rendering is always deterministic)
    # hashgrid only (nerf.fast): occupancy-grid ray marching
    march_steps: int = 512  # marching steps along the box diagonal (step = 2 sqrt(3) / march_steps)
    occupancy_resolution: int = 64  # occupancy grid cells per side
    occupancy_update_every: int = 16  # steps between occupancy updates
    occupancy_warmup: int = 16  # first update at this step (all cells occupied before)
    occupancy_decay: float = 0.95  # running-max decay per update
    alpha_threshold: float = 0.01  # a cell is empty when a step through it has less opacity
    early_stop_eps: float = 1e-4  # drop samples behind transmittance below this
    early_stop_in_training: bool = False  # the density pre-pass costs more than it saves while training
    # (measured: fast preset, 0.11 s/step without vs 0.13 s/step with); rendering always uses it


@dataclass(frozen=True)
class DataConfig:
    downscale: int = 1  # image downscale factor (1, 2, 4, 8)
    n_train_images: int | None = None  # use only the first K training images (ablation rows 5-6)
    background: Literal["auto", "white", "black", "learned"] = "auto"  # auto: white for RGBA images, else
    # black; learned: a direction -> colour model behind the volume (visible environments, fast model)
    box_padding: float = 0.05  # the scene box is the dataset AABB grown by this fraction per side


@dataclass(frozen=True)
class TrainConfig:
    iters: int = 200_000  # optimisation steps (the run also stops after ``minutes`` if set)
    minutes: float | None = None  # wall-clock budget
    batch_rays: int = 1024  # rays per step, drawn across all training images
    lr: float = 5e-4  # Adam learning rate at step 0
    lr_final: float = 5e-5  # ... decaying exponentially to this at ``lr_decay_steps``
    lr_decay_steps: int = 500_000
    lr_schedule: Literal["steps", "time"] = "steps"  # time: decay over the ``minutes`` budget instead of
    # ``lr_decay_steps`` (a wall-clock-budgeted run ends at lr_final; not bit-for-bit reproducible)
    adam_eps: float = 1e-7
    adam_beta2: float = 0.999
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 autocast where the CPU/GPU has bf16 units
    chunk_rays: int = 2048  # rays per forward pass when rendering images (bounds memory)
    log_every: int = 25  # steps between metrics-log lines
    val_every: int = 500  # steps between validation renders (0: never)
    val_max_side: int = 64  # validation view is downscaled to at most this many pixels per side
    ckpt_every: int = 1000  # steps between checkpoints
    keep_checkpoints: int = 2  # older periodic checkpoints are deleted
    ckpt_at_seconds: tuple[float, ...] = ()  # also checkpoint when training time passes these (trade-off curves)
    seed: int = 0
    threads: int | None = None  # torch CPU threads (None: torch's default)


@dataclass(frozen=True)
class RunConfig:
    preset: str = "paper"
    adaptive: bool = False  # derive capacity, sampling, view dependence and background from the data
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


# Optimiser and rendering settings shared by the hash-grid presets (Instant NGP's Adam: lr 1e-2,
# beta2 0.99, eps 1e-15); fp32 because their tiny MLPs gain nothing from bf16 here.
_HASHGRID_TRAIN = dict(lr=1e-2, lr_final=1e-3, adam_eps=1e-15, adam_beta2=0.99, precision="fp32", chunk_rays=8192,
                       val_max_side=256)

PRESETS: dict[str, RunConfig] = {
    # The paper's model and schedule (Mildenhall et al. 2020): 8x256 MLP, L = 10 / 4,
    # 64 coarse + 128 fine samples, 4096 rays per batch in the paper (1024 here by default).
    # Measured as above: 4.3 s/step (bf16), 15.3 dB after 60 s; the paper trains 1e5-3e5 steps (GPU).
    "paper": RunConfig(preset="paper"),
    # The same model, sized for CPU runs: 4x128 trunk, 32 + 64 samples, a short schedule.
    # Measured as above: 0.37 s/step (bf16), 19.9 / 21.3 dB after 60 / 240 s, ~7 s per view.
    "paper-small": RunConfig(
        preset="paper-small",
        field=FieldConfig(depth=4, width=128, skips=(2,), color_width=64),
        sampling=SamplingConfig(n_coarse=32, n_fine=64),
        train=TrainConfig(iters=3000, lr_decay_steps=6000, val_every=250, ckpt_every=500),
    ),
    # Hash grid + occupancy grid, sized for 2 CPU cores. Measured (make tradeoff, default scene, 200x200,
    # 2 cores): 0.15 s/step, test PSNR 25.7 / 27.8 / 29.4 dB after 30 / 60 / 120 s, ~1 s per rendered view.
    "fast": RunConfig(
        preset="fast",
        adaptive=True,
        field=FieldConfig(kind="hashgrid", levels=12, features_per_level=2, log2_table_size=17, base_resolution=16,
                          finest_resolution=512, hidden_width=32, sh_degree=3),
        sampling=SamplingConfig(march_steps=384, occupancy_resolution=64),
        train=TrainConfig(iters=1500, batch_rays=2048, lr_decay_steps=1500, val_every=500, ckpt_every=500,
                          **_HASHGRID_TRAIN),
    ),
    # More levels, a larger table and finer marching: slower per step; overtakes fast only after minutes.
    # Measured as above: 0.74 s/step, 21.9 / 23.0 / 28.1 dB after 60 / 120 / 240 s, ~3 s per view.
    "balanced": RunConfig(
        preset="balanced",
        adaptive=True,
        field=FieldConfig(kind="hashgrid", levels=16, features_per_level=2, log2_table_size=19, base_resolution=16,
                          finest_resolution=1024, hidden_width=64, sh_degree=4),
        sampling=SamplingConfig(march_steps=768, occupancy_resolution=128),
        train=TrainConfig(iters=5000, batch_rays=4096, lr_decay_steps=5000, val_every=1000, ckpt_every=1000,
                          **_HASHGRID_TRAIN),
    ),
}


def get_preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def to_dict(cfg: RunConfig) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> RunConfig:
    """Inverse of :func:`to_dict` (tuples restored); unknown keys are an error."""
    def build(cls, data):
        names = {f.name: f for f in dataclasses.fields(cls)}
        extra = set(data) - set(names)
        if extra:
            raise ConfigError(f"unknown config keys for {cls.__name__}: {sorted(extra)}")
        kw = {}
        for k, v in data.items():
            sub = {"field": FieldConfig, "sampling": SamplingConfig, "data": DataConfig, "train": TrainConfig}
            if cls is RunConfig and k in sub:
                kw[k] = build(sub[k], v)
            elif isinstance(v, list):
                kw[k] = tuple(v)
            else:
                kw[k] = v
        return cls(**kw)

    return build(RunConfig, d)


def replace(cfg: RunConfig, **sections) -> RunConfig:
    """``replace(cfg, train={"iters": 10}, field={"width": 64})``: a copy with fields overridden."""
    out = cfg
    for name, changes in sections.items():
        if name == "preset":
            out = dataclasses.replace(out, preset=changes)
            continue
        out = dataclasses.replace(out, **{name: dataclasses.replace(getattr(out, name), **changes)})
    return out
