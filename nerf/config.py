"""Frozen configuration of a NeRF run, with named presets.

Every switch of the paper's ablation (Table 2) is a field here, never a code edit:
no positional encoding (``field.positional_encoding``), no view dependence
(``field.view_dependence``), no hierarchical sampling (``sampling.hierarchical``), the number of
frequencies L (``field.pos_freqs``), N_c / N_f (``sampling.n_coarse`` / ``n_fine``) and the number
of training images (``data.n_train_images``).

The field is one of two config types, told apart by ``kind`` (``FieldConfig = MlpFieldConfig |
HashGridFieldConfig``): each holds only the settings its field reads, so a setting of the other
kind is an error (:func:`replace`, :func:`from_dict`) instead of being silently ignored.
Sampling is one type for both models (docs/decisions.md#nerf-one-sampling-config): the field's
kind decides which sampler runs (the MLP model samples stratified + hierarchical, the hash-grid
model marches an occupancy grid), ``hierarchical`` and ``perturb`` are read by both, and each
sampler's own settings carry a comment naming the model that reads them.

:func:`from_dict` also reads the legacy flat ``field`` table of older config.json files (the keys
of both kinds): it picks the class by its ``kind`` and drops the other kind's keys whatever their
values (docs/decisions.md#nerf-legacy-config-files).

Entry points: :data:`PRESETS` and :func:`get_preset`, :func:`replace`, :func:`to_dict` and
:func:`from_dict`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Literal

from pipeline.core.errors import ConfigError
from pipeline.core.parse import dataclass_from_dict

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MlpFieldConfig:
    """The paper's MLP field (nerf.fields.mlp.NerfMLP), with positional encoding."""

    kind: Literal["mlp"] = "mlp"  # discriminator of the field config union
    depth: int = 8  # layers in the trunk
    width: int = 256  # units per trunk layer
    skips: tuple[int, ...] = (4,)  # the encoded input is concatenated to the output of these layers
    pos_freqs: int = 10  # L for positions: frequencies 2^0 .. 2^(L-1)
    dir_freqs: int = 4  # L for view directions
    positional_encoding: bool = True  # False: raw coordinates into the MLP (ablation row 2)
    include_input: bool = True  # gamma(p) also carries p itself, as the reference code does
    view_dependence: bool = True  # False: colour from position features only (ablation row 3)
    color_width: int = 128  # hidden units of the colour head
    density_activation: Literal["softplus", "relu"] = "softplus"  # see nerf.fields.mlp
    # pe: the paper's positional encoding of sample points; ipe: mip-NeRF's integrated positional
    # encoding of each sample's conical frustum (from the rays' pixel radii; rays without them are
    # cones of radius 0: the frustum's variance along the ray only)
    encoding: Literal["pe", "ipe"] = "pe"


@dataclass(frozen=True)
class HashGridFieldConfig:
    """The fast field (nerf.models.fast.FastField): multi-resolution hash grid, tiny MLPs, SH
    directions."""

    kind: Literal["hashgrid"] = "hashgrid"  # discriminator of the field config union
    # False: no grid, raw coordinates into the density MLP (ablation row 2)
    positional_encoding: bool = True
    view_dependence: bool = True  # False: the colour MLP gets no view direction (ablation row 3)
    levels: int = 16  # L resolution levels
    features_per_level: int = 2  # F features per level
    log2_table_size: int = 19  # T = 2^log2_table_size entries per level
    # the adaptive rule may grow the table past log2_table_size to what the images hold, while the
    # table's training memory (weights, gradients, Adam moments) stays within this (MB)
    table_budget_mb: float = 256.0
    base_resolution: int = 16  # N_min, coarsest level
    # N_max, finest level (the adaptive rule derives it from the pixel footprint)
    finest_resolution: int = 1024
    hidden_width: int = 64  # width of the tiny density and colour MLPs
    sh_degree: int = 4  # spherical-harmonics degree of the view direction (colour MLP input)
    # the direction's SH bands fade in over this many steps (coarse to fine, band 0 first): the
    # colour starts view-independent, so the geometry settles before the direction can explain its
    # errors (0: every band from the start)
    dir_warmup_steps: int = 0
    # joint: one colour MLP of [features, SH(d)]; residual: a view-independent colour plus a
    # view-dependent residual whose last layer starts at zero, so the field starts Lambertian and
    # uses the direction only where it lowers the loss (nerf.models.fast)
    color_model: Literal["joint", "residual"] = "joint"
    # the colour MLP's last layer: rgb: one output per channel; opponent: luminance and two chroma
    # outputs, rotated to RGB logits (nerf.components.colour.OPPONENT, nerf.fields.hashgrid)
    color_basis: Literal["rgb", "opponent"] = "rgb"
    # anti-aliasing by the pixel footprint (nerf.fields.hashgrid): hash levels finer than the
    # sample's footprint are down-weighted (Zip-NeRF's erf weights). auto: the adaptive rule turns
    # it on when the training views' footprints span more than FOOTPRINT_SPAN (nerf.adaptive.rules)
    footprint: Literal["auto", "on", "off"] = "off"


FieldConfig = MlpFieldConfig | HashGridFieldConfig
FIELD_CONFIGS: dict[str, type] = {
    "mlp": MlpFieldConfig,
    "hashgrid": HashGridFieldConfig,
}  # by ``kind``


@dataclass(frozen=True)
class SamplingConfig:
    """Where along each ray the field is evaluated (one type for both models: module docstring)."""

    n_coarse: int = 64  # MLP model: N_c stratified samples per ray
    n_fine: int = 128  # MLP model: N_f extra samples from the coarse weights (hierarchical only)
    # MLP model: False is a single network with n_coarse samples (ablation row 4);
    # hash-grid model: False keeps the occupancy grid all-occupied (no empty-space skipping)
    hierarchical: bool = True
    perturb: bool = True  # stratified jitter during training (rendering is always deterministic)
    # hash-grid model: marching steps along the box diagonal (step = 2 sqrt(3) / march_steps)
    march_steps: int = 512
    occupancy_resolution: int = 64  # hash-grid model: occupancy grid cells per side
    occupancy_update_every: int = 16  # hash-grid model: steps between occupancy updates
    # hash-grid model: first update at this step (all cells occupied before)
    occupancy_warmup: int = 16
    # hash-grid model: running-max decay per update (instant-ngp's); the hash-grid presets forget
    # faster, 0.7 (docs/decisions.md#nerf-occupancy-decay)
    occupancy_decay: float = 0.95
    # hash-grid model: a cell is empty when a step through it has less opacity
    alpha_threshold: float = 0.01
    early_stop_eps: float = 1e-4  # hash-grid model: drop samples behind transmittance below this
    # hash-grid model: True also runs the density-only pre-pass of early termination while training
    # (it adds a pass over the samples); rendering always terminates early
    early_stop_in_training: bool = False
    # hash-grid model: once the occupancy grid settles, shrink a box that did not come from an aabb
    # to the object the field found and restart the model there, once (nerf.adaptive.refit)
    box_refit: bool = False
    # hash-grid model: on contracts the space outside the box into a bounded shell
    # (nerf.components.contraction) and marches every ray to effectively infinity, for captures
    # whose background is real; auto decides from the data (nerf.adaptive.rules.contraction); a
    # run's config.json holds on/off
    contraction: Literal["auto", "on", "off"] = "off"
    # hash-grid model, contracted: at most this many steps from the box to infinity along a ray (and
    # as many from a camera outside the box to it), uniform in disparity
    # (nerf.components.contraction)
    contraction_steps: int = 16
    # hash-grid model: mip-NeRF 360's distortion loss (Eq. 15, in the stepping coordinate), which
    # gathers each ray's weights into one compact interval, so fog and floaters cost loss
    # (nerf.components.volume.distortion_loss_packed); auto: on for a contracted (unbounded) scene
    # (nerf.adaptive.rules.distortion); a run's config.json holds on/off
    distortion: Literal["auto", "on", "off"] = "off"
    distortion_weight: float = 0.01  # its weight in the loss, when on


@dataclass(frozen=True)
class DataConfig:
    # image downscale factor (1, 2, 4, 8, 16); 0: auto, from the image size (a run's config.json
    # holds the factor chosen: nerf.data.loader.downscale_of)
    downscale: int = 0
    n_train_images: int | None = None  # use only the first K training images (ablation rows 5-6)
    # auto: white for RGBA images, else black; learned: a direction -> colour model behind the
    # volume (visible environments, fast model)
    background: Literal["auto", "white", "black", "learned"] = "auto"
    # the learned background's form (fast model): sh, an MLP of the direction's spherical harmonics
    # (a smooth sky); texture, a lat-long texture pyramid of the direction (a detailed environment
    # at infinity, nerf.components.background)
    background_model: Literal["sh", "texture"] = "sh"
    # texture background: levels of its direction pyramid, from 8 x 16 texels up, each doubling
    # both sides (the adaptive rule sizes the finest level to the images' pixel angle,
    # nerf.adaptive.rules)
    background_levels: int = 5
    # the scene box (aabb, visual hull, SfM box or frustum) grows by this fraction per side
    box_padding: float = 0.05
    # on: a per-training-image affine colour transform (3x3 + bias, from identity, regularised
    # towards it) applied to the rendered colour in training, identity for novel views
    # (nerf.components.appearance); auto decides from the data (nerf.adaptive.rules.appearance);
    # config.json holds on/off
    appearance: Literal["auto", "on", "off"] = "off"
    # weight of the transforms' squared distance from identity in the loss
    appearance_reg: float = 1e-3
    # read frames whose files lie outside the dataset's root (absolute or ../ paths; refused
    # otherwise: nerf.data.frame_paths)
    allow_outside_root: bool = False


@dataclass(frozen=True)
class TrainConfig:
    iters: int = 200_000  # optimisation steps (the run also stops after ``minutes`` if set)
    minutes: float | None = None  # wall-clock budget
    # a cap on a run without ``minutes``: when its first steps show that ``iters`` would take
    # longer, it trains this many minutes instead, the decay spread over them (the ``schedule``
    # decision; nerf.engine.budget.capped_schedule). None: no cap
    max_minutes: float | None = None
    batch_rays: int = 1024  # rays per step, drawn across all training images
    lr: float = 5e-4  # Adam learning rate at step 0
    lr_final: float = 5e-5  # ... decaying exponentially to this at ``lr_decay_steps``
    lr_decay_steps: int = 500_000  # step at which the decay reaches lr_final (it goes on beyond)
    # time: decay over the ``minutes`` budget instead of ``lr_decay_steps`` (a wall-clock-budgeted
    # run ends at lr_final; not bit-for-bit reproducible)
    lr_schedule: Literal["steps", "time"] = "steps"
    adam_eps: float = 1e-7  # Adam's epsilon
    # where the photometric squared error is taken: linear RGB, or sRGB, the encoding the images
    # are stored and scored in (dark and saturated regions count as the eval's PSNR counts them;
    # nerf.components.colour)
    loss_space: Literal["linear", "srgb"] = "linear"
    # weight of the residual's two chroma components against its luminance (orthonormal opponent
    # basis, nerf.components.colour.opponent_from_rgb; 1: the plain RGB squared error)
    chroma_weight: float = 1.0
    adam_beta2: float = 0.999  # Adam's second-moment decay (beta1 is 0.9)
    # hash-grid model: rays through the SfM points the training views saw end at those points
    # (nerf.data.sparse_depth: a loss term weighted by sparse_depth_weight, sparse_depth_rays such
    # rays a step); auto: on where the dataset's SfM model matches its cameras; a run's config.json
    # holds on/off
    sparse_depth: Literal["auto", "on", "off"] = "off"
    sparse_depth_weight: float = 0.05
    sparse_depth_rays: int = 256
    # auto: bf16 autocast where the CPU/GPU has bf16 units
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    chunk_rays: int = 2048  # rays per forward pass when rendering images (bounds memory)
    log_every: int = 25  # steps between metrics-log lines
    val_every: int = 500  # steps between validation renders (0: never)
    val_max_side: int = 64  # validation view is downscaled to at most this many pixels per side
    ckpt_every: int = 1000  # steps between checkpoints
    keep_checkpoints: int = 2  # older periodic checkpoints are deleted
    # also checkpoint when training time passes these (trade-off curves)
    ckpt_at_seconds: tuple[float, ...] = ()
    seed: int = 0  # seeds initialisation, ray batches and jitter
    threads: int | None = None  # torch CPU threads (None: torch's default)
    # train even when a step is estimated to need more than the machine's available memory allows
    # (nerf.engine.budget.check_step_memory; refused by default, before anything is written)
    allow_large_memory: bool = False


@dataclass(frozen=True)
class RunConfig:
    preset: str = "paper"  # name of the preset this config started from (recorded, not read)
    # derive capacity, sampling, view dependence and background from the data
    adaptive: bool = False
    # which field, and its settings
    field: FieldConfig = dataclasses.field(default_factory=MlpFieldConfig)
    # where rays are sampled
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    # which images, how they are read
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    # optimisation, logging, checkpoints
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


# Optimiser and rendering settings shared by the hash-grid presets: Instant NGP's Adam (lr 1e-2,
# beta2 0.99, eps 1e-15), fp32, and the loss in sRGB with the residual's chroma weighted above its
# luminance (train.chroma_weight; docs/decisions.md#nerf-hash-grid-training-settings).
_HASHGRID_TRAIN = dict(
    lr=1e-2,
    lr_final=1e-3,
    adam_eps=1e-15,
    adam_beta2=0.99,
    precision="fp32",
    chunk_rays=8192,
    val_max_side=256,
    loss_space="srgb",
    chroma_weight=10.0,
)

# Seconds per step and PSNR after a time budget belong to docs/results/ and to the output of
# ``make tradeoff`` / ``make bench-nerf``, not here: they depend on the machine.

# steps over which the hash-grid presets fade the view direction in
# (nerf.components.encodings.sh_band_window)
DIR_WARMUP = 1000

# The "fast" preset: hash grid + occupancy grid, sized for 2 CPU cores: 12 levels, a 2^17 table,
# 384 marching steps.
_FAST = RunConfig(
    preset="fast",
    adaptive=True,
    field=HashGridFieldConfig(
        levels=12,
        features_per_level=2,
        log2_table_size=17,
        base_resolution=16,
        finest_resolution=512,
        hidden_width=32,
        sh_degree=3,
        dir_warmup_steps=DIR_WARMUP,
        color_basis="opponent",
        footprint="auto",
    ),
    sampling=SamplingConfig(
        march_steps=384,
        occupancy_resolution=64,
        box_refit=True,
        contraction="auto",
        distortion="auto",
        occupancy_decay=0.7,
    ),
    data=DataConfig(appearance="auto", background_model="texture"),
    train=TrainConfig(
        iters=1500,
        # a capture of real photos (contracted, 150 samples a ray) takes 0.7 s a step here, where
        # an object at 256 px takes 0.15 (docs/decisions.md#nerf-time-cap)
        max_minutes=8.0,
        sparse_depth="auto",
        batch_rays=2048,
        lr_decay_steps=1500,
        val_every=500,
        ckpt_every=500,
        **_HASHGRID_TRAIN,
    ),
)

PRESETS: dict[str, RunConfig] = {
    # The paper's model and schedule (Mildenhall et al. 2020): 8x256 MLP, L = 10 / 4,
    # 64 coarse + 128 fine samples, 4096 rays per batch in the paper (1024 here by default).
    # A GPU's schedule: the paper trains 1e5-3e5 steps.
    "paper": RunConfig(preset="paper"),
    # The same model, sized for CPU runs: 4x128 trunk, 32 + 64 samples, a short schedule.
    "paper-small": RunConfig(
        preset="paper-small",
        field=MlpFieldConfig(depth=4, width=128, skips=(2,), color_width=64),
        sampling=SamplingConfig(n_coarse=32, n_fine=64),
        train=TrainConfig(iters=3000, lr_decay_steps=6000, val_every=250, ckpt_every=500),
    ),
    "fast": _FAST,
    # The fast preset's MLPs with 16 hash-grid levels instead of 12 and higher caps on the finest
    # resolution, table size, marching steps and occupancy cells (the adaptive rules size each from
    # the data, within these caps: small images give both presets the same resolution and steps,
    # and balanced a larger table): more detail at a somewhat higher cost per step
    # (docs/decisions.md#nerf-balanced-preset). Its schedule decays over the 2000 steps a default
    # run takes.
    "balanced": dataclasses.replace(
        _FAST,
        preset="balanced",
        field=dataclasses.replace(
            _FAST.field,
            levels=16,
            log2_table_size=19,
            finest_resolution=1024,
            table_budget_mb=512.0,
        ),
        sampling=dataclasses.replace(_FAST.sampling, march_steps=512, occupancy_resolution=128),
        train=dataclasses.replace(
            _FAST.train,
            iters=2000,
            lr_decay_steps=2000,
            val_every=1000,
            ckpt_every=1000,
            max_minutes=12.0,
        ),
    ),
}


def get_preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def to_dict(cfg: RunConfig) -> dict:
    return dataclasses.asdict(cfg)


def _names(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


# The keys of the legacy flat ``field`` table of config.json (the keys of both kinds).
_LEGACY_FIELD_KEYS = frozenset(
    {  # frozen: fields added to the classes later are not legacy keys
        "kind",
        "depth",
        "width",
        "skips",
        "pos_freqs",
        "dir_freqs",
        "positional_encoding",
        "include_input",
        "view_dependence",
        "color_width",
        "density_activation",
        "levels",
        "features_per_level",
        "log2_table_size",
        "base_resolution",
        "finest_resolution",
        "hidden_width",
        "sh_degree",
    }
)


def _field_class(field: dict, where: str) -> type:
    kind = field.get("kind", "mlp")
    if kind not in FIELD_CONFIGS:
        raise ConfigError(f"{where}: field.kind must be one of {list(FIELD_CONFIGS)}, got {kind!r}")
    return FIELD_CONFIGS[kind]


def _drop_legacy_field_keys(field: dict, cls: type) -> dict:
    """A legacy flat ``field`` table (every key of both kinds) keeps only ``cls``'s keys; any other
    table is returned as it is (and parsed strictly)."""
    if not _LEGACY_FIELD_KEYS <= set(field):
        return field
    return {k: v for k, v in field.items() if k in _names(cls)}


# Settings a run's config.json may hold that this version no longer has, with the value that meant
# "off". They are dropped on load: each was a training-only loss term, so the weights render the
# same without it (a run resumed from such a config trains without the term; a warning says so
# when it was on). docs/decisions.md#nerf-removed-config-keys
_REMOVED_KEYS: dict[tuple[str, str], object] = {
    (
        "sampling",
        "sparsity_weight",
    ): 0.0,  # the random-point sparsity pull
}


def _drop_removed_keys(d: dict, where: str) -> dict:
    out = dict(d)
    for (section, key), off in _REMOVED_KEYS.items():
        table = out.get(section)
        if isinstance(table, dict) and key in table:
            if table[key] != off:
                log.warning(
                    "%s: %s.%s = %r is a setting this version no longer has; "
                    "the run loads without it",
                    where,
                    section,
                    key,
                    table[key],
                )
            out[section] = {k: v for k, v in table.items() if k != key}
    return out


def from_dict(d: dict, where: str = "<config>") -> RunConfig:
    """Inverse of :func:`to_dict`, strict (:func:`pipeline.core.parse.dataclass_from_dict`): unknown
    keys and values of the wrong type raise :class:`ConfigError` naming ``where`` and the key. The
    field's class is chosen by ``field.kind`` (default ``"mlp"``); a legacy flat field table is read
    as described in the module docstring."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: a run config must be a mapping, got {type(d).__name__}")
    field = d.get("field", {})
    if not isinstance(field, dict):
        raise ConfigError(f"{where}: field must be a table/mapping, got {type(field).__name__}")
    cls = _field_class(field, where)
    d = _drop_removed_keys(d, where)
    cfg = dataclass_from_dict(RunConfig, {k: v for k, v in d.items() if k != "field"}, where)
    return dataclasses.replace(
        cfg, field=dataclass_from_dict(cls, _drop_legacy_field_keys(field, cls), where, "field")
    )


def _replaced(section: object, name: str, changes: dict) -> object:
    """``section`` with ``changes``; a ``field`` whose ``kind`` changes becomes the new kind's
    defaults plus ``changes``. A key the section's class does not have is a :class:`ConfigError`."""
    cls = type(section)
    if name == "field" and changes.get("kind", section.kind) != section.kind:
        cls = _field_class(changes, f"replace(field={changes!r})")
        section = cls()
    unknown = sorted(set(changes) - _names(cls))
    if unknown:
        raise ConfigError(
            f"{name}: {unknown} "
            f"{'is not a setting' if len(unknown) == 1 else 'are not settings'} of "
            f"{cls.__name__} (its settings: {sorted(_names(cls))})"
        )
    return dataclasses.replace(section, **changes)


def replace(cfg: RunConfig, **sections) -> RunConfig:
    """``replace(cfg, train={"iters": 10}, field={"width": 64})``: a copy with fields overridden.

    ``preset=`` and ``adaptive=`` take a value; the other sections a dict of overrides.
    """
    out = cfg
    for name, changes in sections.items():
        if name in ("preset", "adaptive"):
            out = dataclasses.replace(out, **{name: changes})
            continue
        if name not in _names(RunConfig):
            raise ConfigError(
                f"replace: {name!r} is not a section of RunConfig "
                f"(sections: {sorted(_names(RunConfig))})"
            )
        out = dataclasses.replace(out, **{name: _replaced(getattr(out, name), name, changes)})
    return out
