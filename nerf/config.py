"""Frozen configuration of a NeRF run, with named presets.

Every switch of the paper's ablation (Table 2) is a field here, never a code edit:
no positional encoding (``field.positional_encoding``), no view dependence
(``field.view_dependence``), no hierarchical sampling (``sampling.hierarchical``), the number of
frequencies L (``field.pos_freqs``), N_c / N_f (``sampling.n_coarse`` / ``n_fine``) and the number of
training images (``data.n_train_images``).

The field is one of two config types, told apart by ``kind`` (``FieldConfig = MlpFieldConfig |
HashGridFieldConfig``): each holds only the settings its field reads, so a setting of the other
kind is an error (:func:`replace`, :func:`from_dict`) instead of being silently ignored.

Sampling stays one type on purpose. Which sampler runs is decided by the field's kind (the MLP
model samples stratified + hierarchical, the hash-grid model marches an occupancy grid), and its
switches ``hierarchical`` and ``perturb`` are read by both samplers (they are the ablation rows of
both models). A union of sampling types would need a second discriminator that has to agree with
``field.kind``, and would let a config pair the MLP with a marcher that no model implements; so each
sampler's own settings carry a comment naming the model that reads them.

config.json files written before the field was split (one flat ``field`` table holding the keys of
both kinds) still load: :func:`from_dict` recognises that layout, picks the class by its ``kind``
and drops the other kind's keys whatever their values. The old models never read those keys, so
dropping them cannot change what a run trained; comparing them with defaults would instead refuse
old runs such as a hash-grid run started with ``--pos-freqs``.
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


@dataclass(frozen=True)
class HashGridFieldConfig:
    """The fast field (nerf.models.fast.FastField): multi-resolution hash grid, tiny MLPs, SH directions."""

    kind: Literal["hashgrid"] = "hashgrid"  # discriminator of the field config union
    positional_encoding: bool = (
        True  # False: no grid, raw coordinates into the density MLP (ablation row 2)
    )
    view_dependence: bool = True  # False: the colour MLP gets no view direction (ablation row 3)
    levels: int = 16  # L resolution levels
    features_per_level: int = 2  # F features per level
    log2_table_size: int = 19  # T = 2^log2_table_size entries per level
    base_resolution: int = 16  # N_min, coarsest level
    finest_resolution: int = (
        1024  # N_max, finest level (the adaptive rule derives it from the pixel footprint)
    )
    hidden_width: int = 64  # width of the tiny density and colour MLPs
    sh_degree: int = 4  # spherical-harmonics degree of the view direction (colour MLP input)
    dir_warmup_steps: int = (
        0  # the direction's SH bands fade in over this many steps (coarse to fine, band 0
    )
    # first): the colour starts view-independent, so the geometry settles before the direction can explain
    # its errors (0: every band from the start)
    color_model: Literal["joint", "residual"] = (
        "joint"  # joint: one colour MLP of [features, SH(d)];
    )
    # residual: a view-independent colour plus a view-dependent residual whose last layer starts at zero,
    # so the field starts Lambertian and uses the direction only where it lowers the loss (nerf.models.fast)
    color_basis: Literal["rgb", "opponent"] = (
        "rgb"  # the colour MLP's last layer: rgb: one output per channel;
    )
    # opponent: luminance and two chroma outputs, rotated to RGB logits (nerf.models.fast.OPPONENT_TO_RGB)


FieldConfig = MlpFieldConfig | HashGridFieldConfig
FIELD_CONFIGS: dict[str, type] = {
    "mlp": MlpFieldConfig,
    "hashgrid": HashGridFieldConfig,
}  # by ``kind``


@dataclass(frozen=True)
class SamplingConfig:
    """Where along each ray the field is evaluated (one type for both models: see the module docstring)."""

    n_coarse: int = 64  # MLP model: N_c stratified samples per ray
    n_fine: int = 128  # MLP model: N_f extra samples from the coarse weights (hierarchical only)
    hierarchical: bool = (
        True  # MLP model: False is a single network with n_coarse samples (ablation row 4);
    )
    # hash-grid model: False keeps the occupancy grid all-occupied (no empty-space skipping)
    perturb: bool = True  # stratified jitter during training (rendering is always deterministic)
    march_steps: int = 512  # hash-grid model: marching steps along the box diagonal (step = 2 sqrt(3) / march_steps)
    occupancy_resolution: int = 64  # hash-grid model: occupancy grid cells per side
    occupancy_update_every: int = 16  # hash-grid model: steps between occupancy updates
    occupancy_warmup: int = (
        16  # hash-grid model: first update at this step (all cells occupied before)
    )
    occupancy_decay: float = (
        0.95  # hash-grid model: running-max decay per update (instant-ngp's; the hash-grid
    )
    # presets forget faster, 0.7: their budgets are 10^3 steps, and at 0.95 a cell the field emptied stayed
    # occupied for ~200 steps, costing samples and keeping early fog in the picture)
    alpha_threshold: float = (
        0.01  # hash-grid model: a cell is empty when a step through it has less opacity
    )
    early_stop_eps: float = 1e-4  # hash-grid model: drop samples behind transmittance below this
    early_stop_in_training: bool = (
        False  # hash-grid model: True also runs the density-only pre-pass of early
    )
    # termination while training (it adds a pass over the samples); rendering always terminates early
    box_refit: bool = (
        False  # hash-grid model: once the occupancy grid settles, shrink a box that did not come
    )
    # from an aabb to the object the field found and restart the model there, once (nerf.adaptive.refit)
    contraction: Literal["auto", "on", "off"] = (
        "off"  # hash-grid model: on contracts the space outside the box
    )
    # into a bounded shell (nerf.components.contraction) and marches every ray to effectively infinity, for captures whose
    # background is real; auto decides from the data (nerf.adaptive.rules.contraction); a run's config.json holds on/off
    contraction_steps: int = (
        16  # hash-grid model, contracted: at most this many steps from the box to infinity
    )
    # along a ray (and as many from a camera outside the box to it), uniform in disparity (nerf.components.contraction)
    distortion: Literal["auto", "on", "off"] = (
        "off"  # hash-grid model: mip-NeRF 360's distortion loss (Eq. 15,
    )
    # in the stepping coordinate), which gathers each ray's weights into one compact interval, so fog and floaters
    # cost loss (nerf.components.volume.distortion_loss_packed); auto: on for a contracted (unbounded) scene
    # (nerf.adaptive.rules.distortion); a run's config.json holds on/off
    distortion_weight: float = 0.01  # its weight in the loss, when on


@dataclass(frozen=True)
class DataConfig:
    downscale: int = 1  # image downscale factor (1, 2, 4, 8)
    n_train_images: int | None = None  # use only the first K training images (ablation rows 5-6)
    background: Literal["auto", "white", "black", "learned"] = (
        "auto"  # auto: white for RGBA images, else
    )
    # black; learned: a direction -> colour model behind the volume (visible environments, fast model)
    background_model: Literal["sh", "texture"] = (
        "sh"  # the learned background's form (fast model): sh, an MLP of
    )
    # the direction's spherical harmonics (a smooth sky); texture, a lat-long texture pyramid of the direction (a
    # detailed environment at infinity, nerf.components.background)
    background_levels: int = (
        5  # texture background: levels of its direction pyramid, from 8 x 16 texels up, each
    )
    # doubling both sides (the adaptive rule sizes the finest level to the images' pixel angle, nerf.adaptive.rules)
    box_padding: float = 0.05  # the scene box (aabb, visual hull, SfM box or frustum) grows by this fraction per side
    appearance: Literal["auto", "on", "off"] = (
        "off"  # on: a per-training-image affine colour transform (3x3 +
    )
    # bias, from identity, regularised towards it) applied to the rendered colour in training, identity for novel
    # views (nerf.components.appearance); auto decides from the data (nerf.adaptive.rules.appearance); config.json holds on/off
    appearance_reg: float = (
        1e-3  # weight of the transforms' squared distance from identity in the loss
    )


@dataclass(frozen=True)
class TrainConfig:
    iters: int = 200_000  # optimisation steps (the run also stops after ``minutes`` if set)
    minutes: float | None = None  # wall-clock budget
    batch_rays: int = 1024  # rays per step, drawn across all training images
    lr: float = 5e-4  # Adam learning rate at step 0
    lr_final: float = 5e-5  # ... decaying exponentially to this at ``lr_decay_steps``
    lr_decay_steps: int = 500_000  # step at which the decay reaches lr_final (it goes on beyond)
    lr_schedule: Literal["steps", "time"] = (
        "steps"  # time: decay over the ``minutes`` budget instead of
    )
    # ``lr_decay_steps`` (a wall-clock-budgeted run ends at lr_final; not bit-for-bit reproducible)
    adam_eps: float = 1e-7  # Adam's epsilon
    loss_space: Literal["linear", "srgb"] = (
        "linear"  # where the photometric squared error is taken: linear RGB,
    )
    # or sRGB, the encoding the images are stored and scored in (dark and saturated regions count as the
    # eval's PSNR counts them; nerf.components.colour)
    chroma_weight: float = (
        1.0  # weight of the residual's two chroma components against its luminance
    )
    # (orthonormal opponent basis, nerf.components.colour.opponent_from_rgb; 1: the plain RGB squared error)
    adam_beta2: float = 0.999  # Adam's second-moment decay (beta1 is 0.9)
    precision: Literal["auto", "fp32", "bf16"] = (
        "auto"  # auto: bf16 autocast where the CPU/GPU has bf16 units
    )
    chunk_rays: int = 2048  # rays per forward pass when rendering images (bounds memory)
    log_every: int = 25  # steps between metrics-log lines
    val_every: int = 500  # steps between validation renders (0: never)
    val_max_side: int = 64  # validation view is downscaled to at most this many pixels per side
    ckpt_every: int = 1000  # steps between checkpoints
    keep_checkpoints: int = 2  # older periodic checkpoints are deleted
    ckpt_at_seconds: tuple[
        float, ...
    ] = ()  # also checkpoint when training time passes these (trade-off curves)
    seed: int = 0  # seeds initialisation, ray batches and jitter
    threads: int | None = None  # torch CPU threads (None: torch's default)
    allow_large_memory: bool = (
        False  # train even when a step is estimated to need more than the machine's
    )
    # available memory allows (nerf.engine.trainer.check_step_memory; refused by default, before anything is written)


@dataclass(frozen=True)
class RunConfig:
    preset: str = "paper"  # name of the preset this config started from (recorded, not read)
    adaptive: bool = (
        False  # derive capacity, sampling, view dependence and background from the data
    )
    field: FieldConfig = dataclasses.field(
        default_factory=MlpFieldConfig
    )  # which field, and its settings
    sampling: SamplingConfig = dataclasses.field(
        default_factory=SamplingConfig
    )  # where rays are sampled
    data: DataConfig = dataclasses.field(
        default_factory=DataConfig
    )  # which images, how they are read
    train: TrainConfig = dataclasses.field(
        default_factory=TrainConfig
    )  # optimisation, logging, checkpoints


# Optimiser and rendering settings shared by the hash-grid presets (Instant NGP's Adam: lr 1e-2,
# beta2 0.99, eps 1e-15); fp32 because their tiny MLPs gain nothing from bf16 here.
# The chroma of the residual weighs more than its luminance (train.chroma_weight): the squared RGB error is
# dominated by luminance, so chroma is learned last and early renders are grey (README, nerf stage).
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

# Seconds per step and PSNR after a time budget belong to the README and to the output of
# ``make tradeoff`` / ``make bench-nerf``, not here: they depend on the machine.
DIR_WARMUP = 1000  # steps over which the hash-grid presets fade the view direction in (nerf.components.encodings.sh_band_window)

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
    # Hash grid + occupancy grid, sized for 2 CPU cores: 12 levels, a 2^17 table, 384 marching steps.
    "fast": RunConfig(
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
            batch_rays=2048,
            lr_decay_steps=1500,
            val_every=500,
            ckpt_every=500,
            **_HASHGRID_TRAIN,
        ),
    ),
    # The fast preset's MLPs with 16 hash-grid levels instead of 12 and higher caps on the finest resolution,
    # table size, marching steps and occupancy cells (the adaptive rules size each from the data, within these
    # caps: small images give both presets the same resolution and steps, and balanced a larger table). More
    # detail at a somewhat higher cost per step: it pulls ahead of fast once the budget is a few minutes
    # (README, make tradeoff; its earlier wider MLPs cost several times fast's step and paid only beyond the
    # budgets these presets are for). Its schedule decays over the 2000 steps a default run takes.
    "balanced": RunConfig(
        preset="balanced",
        adaptive=True,
        field=HashGridFieldConfig(
            levels=16,
            features_per_level=2,
            log2_table_size=19,
            base_resolution=16,
            finest_resolution=1024,
            hidden_width=32,
            sh_degree=3,
            dir_warmup_steps=DIR_WARMUP,
            color_basis="opponent",
        ),
        sampling=SamplingConfig(
            march_steps=512,
            occupancy_resolution=128,
            box_refit=True,
            contraction="auto",
            distortion="auto",
            occupancy_decay=0.7,
        ),
        data=DataConfig(appearance="auto", background_model="texture"),
        train=TrainConfig(
            iters=2000,
            batch_rays=2048,
            lr_decay_steps=2000,
            val_every=1000,
            ckpt_every=1000,
            **_HASHGRID_TRAIN,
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


# The keys of the flat ``field`` table that config.json held before the field was split by kind.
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


# Settings a run's config.json may hold that later versions removed, with the value that meant "off". They
# are dropped on load: each was a training-only loss term, so the weights render the same without it (a
# run resumed from such a config trains without the term; a warning says so when it was on).
_REMOVED_KEYS: dict[tuple[str, str], object] = {
    (
        "sampling",
        "sparsity_weight",
    ): 0.0,  # the random-point sparsity pull (the distortion loss replaced it)
}


def _drop_removed_keys(d: dict, where: str) -> dict:
    out = dict(d)
    for (section, key), off in _REMOVED_KEYS.items():
        table = out.get(section)
        if isinstance(table, dict) and key in table:
            if table[key] != off:
                log.warning(
                    "%s: %s.%s = %r is a setting this version no longer has; the run loads without it",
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
    """``section`` with ``changes``; a ``field`` whose ``kind`` changes becomes the new kind's defaults
    plus ``changes``. A key the section's class does not have is a :class:`ConfigError`."""
    cls = type(section)
    if name == "field" and changes.get("kind", section.kind) != section.kind:
        cls = _field_class(changes, f"replace(field={changes!r})")
        section = cls()
    unknown = sorted(set(changes) - _names(cls))
    if unknown:
        raise ConfigError(
            f"{name}: {unknown} {'is not a setting' if len(unknown) == 1 else 'are not settings'} of "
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
                f"replace: {name!r} is not a section of RunConfig (sections: {sorted(_names(RunConfig))})"
            )
        out = dataclasses.replace(out, **{name: _replaced(getattr(out, name), name, changes)})
    return out
