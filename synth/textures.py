"""Procedural textures (numpy only), in linear RGB reflectance.

SfM needs high-contrast detail at the rendered pixel scale. The "dead leaves" model -- opaque
discs of random colour with power-law radii, later discs covering earlier ones -- is scale
invariant, so it carries edges at every scale between ``min_radius`` and ``max_radius`` texels.
Textures wrap horizontally (u is periodic), so spherical UV maps have no visible seam.
"""

from __future__ import annotations

import numpy as np

from synth.scene import SceneError, TextureSpec

# Reflectances stay inside [REFL_MIN, REFL_MAX]: physically plausible and never pitch black.
REFL_MIN, REFL_MAX = 0.03, 0.9


def _power_law_radii(
    rng: np.random.Generator, n: int, r_min: float, r_max: float, exponent: float = 3.0
):
    """Radii with density p(r) ~ r^-exponent on [r_min, r_max] (inverse-CDF sampling)."""
    u = rng.random(n)
    a = 1.0 - exponent
    return (r_min**a + u * (r_max**a - r_min**a)) ** (1.0 / a)


def _random_colors(rng: np.random.Generator, n: int) -> np.ndarray:
    """Colours whose luminance spreads uniformly over the reflectance range, with random hue."""
    lum = rng.uniform(0.0, 1.0, n)
    tint = rng.uniform(0.4, 1.0, (n, 3))
    tint /= tint.mean(axis=1, keepdims=True)
    c = lum[:, None] * tint
    return REFL_MIN + (REFL_MAX - REFL_MIN) * np.clip(c, 0.0, 1.0)


def dead_leaves(
    width: int,
    height: int,
    seed: int = 0,
    min_radius: float = 4.0,
    max_radius: float = 80.0,
    palette: np.ndarray | None = None,
    coverage: float = 0.995,
) -> np.ndarray:
    """Dead-leaves texture, horizontally periodic.

    Discs are painted back to front; painting stops when the expected uncovered fraction of the
    background is below ``1 - coverage``.

    Returns:
        ``[height, width, 3]`` float32 linear reflectance.
    """
    if width <= 0 or height <= 0:
        raise SceneError(f"dead_leaves texture size must be positive, got {width}x{height}")
    if not (0 < min_radius <= max_radius):
        raise SceneError(
            "dead_leaves radii must satisfy 0 < min_radius <= max_radius, "
            f"got {min_radius}, {max_radius}"
        )
    rng = np.random.default_rng(seed)
    # Expected disc area for the power law; discs needed so that exp(-n a / A) < 1 - coverage.
    r = _power_law_radii(rng, 200_000, min_radius, max_radius)
    mean_area = float(np.mean(np.pi * r**2))
    n = int(np.ceil(-np.log(1.0 - coverage) * width * height / mean_area))
    radii = _power_law_radii(rng, n, min_radius, max_radius)
    cx = rng.uniform(0, width, n)
    cy = rng.uniform(0, height, n)
    if palette is not None and len(palette):
        colors = np.asarray(palette, np.float64)[rng.integers(0, len(palette), n)]
    else:
        colors = _random_colors(rng, n)
    img = np.empty((height, width, 3), np.float32)
    img[:] = _random_colors(rng, 1)[0]
    for x0, y0, rad, col in zip(cx, cy, radii, colors):
        y_lo, y_hi = max(int(y0 - rad), 0), min(int(y0 + rad) + 1, height)
        if y_lo >= y_hi:
            continue
        ys = np.arange(y_lo, y_hi) + 0.5
        xs_lo, xs_hi = int(np.floor(x0 - rad)), int(np.ceil(x0 + rad)) + 1
        xs = np.arange(xs_lo, xs_hi) + 0.5
        inside = (xs[None, :] - x0) ** 2 + (ys[:, None] - y0) ** 2 <= rad * rad
        cols = np.mod(np.arange(xs_lo, xs_hi), width)  # wrap in u
        sub = img[y_lo:y_hi][:, cols]
        sub[inside] = col
        img[y_lo:y_hi, cols] = sub
    return img


def checker(
    width: int, height: int, tiles: int = 16, colors=((0.05, 0.05, 0.05), (0.85, 0.85, 0.85))
) -> np.ndarray:
    """Checkerboard with ``tiles`` squares along u. Returns ``[height, width, 3]`` float32."""
    if tiles <= 0:
        raise SceneError(f"checker texture needs tiles > 0, got {tiles}")
    u = (np.arange(width) + 0.5) / width * tiles
    v = (np.arange(height) + 0.5) / height * tiles * height / width
    mask = (np.floor(u)[None, :] + np.floor(v)[:, None]) % 2 == 0
    c0, c1 = (np.asarray(c, np.float32) for c in colors)
    return np.where(mask[..., None], c0, c1).astype(np.float32)


def make_texture(spec: TextureSpec, load_image=None) -> np.ndarray:
    """Texture array ``[h, w, 3]`` (linear) for a :class:`TextureSpec`.

    ``load_image(path) -> array`` is supplied by the caller for ``kind="image"``.
    """
    if spec.kind == "dead_leaves":
        palette = np.asarray(spec.colors, np.float32) if spec.colors else None
        return dead_leaves(
            spec.width, spec.height, spec.seed, spec.min_radius, spec.max_radius, palette
        )
    if spec.kind == "checker":
        colors = spec.colors if len(spec.colors) == 2 else ((0.05, 0.05, 0.05), (0.85, 0.85, 0.85))
        return checker(spec.width, spec.height, spec.tiles, colors)
    if spec.kind == "image":
        if load_image is None:
            raise SceneError("image textures need an image loader")
        return load_image(spec.file)
    raise SceneError(f"unknown texture kind {spec.kind!r}")


def sky_envmap(
    width: int = 256,
    height: int = 128,
    sun_elevation_deg: float = 45.0,
    sun_azimuth_deg: float = 30.0,
) -> np.ndarray:
    """Lat-long sky: blue-white gradient, darker ground and a bright soft sun, linear RGB.

    Row 0 is the zenith (+Z up in world); columns run over azimuth. Returns ``[h, w, 3]`` float32.
    """
    theta = (np.arange(height) + 0.5) / height * np.pi  # polar angle from +Z
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    el, az = np.radians(sun_elevation_deg), np.radians(sun_azimuth_deg)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.clip(d[..., 2], -1, 1)
    sky = np.where(
        up[..., None] > 0,
        (1 - up[..., None]) * np.array([0.9, 0.95, 1.0])
        + up[..., None] * np.array([0.35, 0.5, 0.9]),
        np.array([0.25, 0.22, 0.2]),
    )
    glow = np.exp((d @ sun - 1.0) / 0.02)[..., None] * np.array([30.0, 28.0, 24.0])
    return (sky + glow).astype(np.float32)
