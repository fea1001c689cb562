"""A plain-colour background without alpha: found from the border, made transparent."""

from __future__ import annotations

import numpy as np

from nerf.data.plain_background import background_alpha, plain_background


def _object_on(colour, n=40, seed=0):
    """``[n, n, 3]``: a textured disc with a hole of the background colour inside it."""
    rng = np.random.default_rng(seed)
    img = np.broadcast_to(np.asarray(colour, np.float32), (n, n, 3)).copy()
    y, x = np.mgrid[:n, :n] - n / 2 + 0.5
    r = np.hypot(x, y)
    disc = r < n / 3
    img[disc] = rng.uniform(0.1, 0.6, (int(disc.sum()), 3))
    img[r < n / 10] = colour  # the background colour, but enclosed by the object
    return img, disc


def test_white_paper_is_found_and_only_the_connected_part_is_transparent():
    views = np.stack([_object_on((1.0, 1.0, 1.0), seed=k)[0] for k in range(5)])
    views += np.random.default_rng(9).normal(0, 0.005, views.shape).astype(np.float32)  # noise
    colour, why = plain_background(views)
    assert colour is not None and np.allclose(colour, 1.0, atol=0.01), why
    img, disc = _object_on((1.0, 1.0, 1.0))
    a = background_alpha(img, colour)
    np.testing.assert_array_equal(a, disc.astype(np.float32))  # the enclosed hole stays opaque


def test_a_black_backdrop_is_found_too():
    views = np.stack([_object_on((0.0, 0.0, 0.0), seed=k)[0] for k in range(4)])
    colour, _ = plain_background(views)
    assert colour is not None and np.allclose(colour, 0.0)


def test_textured_or_mixed_borders_are_no_plain_background():
    rng = np.random.default_rng(1)
    assert plain_background(rng.uniform(0, 1, (5, 40, 40, 3)).astype(np.float32))[0] is None
    white = [_object_on((1.0, 1.0, 1.0), seed=k)[0] for k in range(3)]
    grey = [_object_on((0.4, 0.4, 0.4), seed=k)[0] for k in range(3)]
    colour, why = plain_background(np.stack(white + grey))
    assert colour is None and "differ in colour" in why
