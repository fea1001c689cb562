import pytest
import torch

from nerf.components.samplers import ray_aabb, sample_pdf, stratified_samples


def gen(seed=0):
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def test_stratified_one_sample_per_bin():
    near, far = torch.full((4, 1), 1.0), torch.full((4, 1), 5.0)
    t = stratified_samples(near, far, 8, gen())
    bins = torch.floor((t - 1.0) / 0.5)
    assert torch.equal(bins, torch.arange(8.0).expand(4, 8))
    t_det = stratified_samples(near, far, 8, None, perturb=False)
    torch.testing.assert_close(t_det[0], 1.25 + 0.5 * torch.arange(8.0))


@pytest.mark.parametrize("weights", ["zeros", "nan", "spike", "random"])
def test_sample_pdf_sorted_inside_and_finite(weights):
    n_rays, b = 6, 32
    edges = torch.sort(torch.rand(n_rays, b + 1), -1).values * 3 + 1
    w = {
        "zeros": torch.zeros(n_rays, b),
        "nan": torch.full((n_rays, b), float("nan")),
        "spike": torch.nn.functional.one_hot(torch.full((n_rays,), 7), b).float(),
        "random": torch.rand(n_rays, b),
    }[weights]
    for perturb in (True, False):
        t = sample_pdf(edges, w, 64, gen(), perturb=perturb)
        assert torch.isfinite(t).all()
        assert (t[:, 1:] >= t[:, :-1]).all()
        assert (t >= edges[:, :1]).all() and (t <= edges[:, -1:]).all()
    if weights == "spike":
        inside = (t >= edges[:, 7:8]) & (t <= edges[:, 8:9])
        assert inside.float().mean() > 0.95


def test_sample_pdf_zero_weights_is_uniform():
    edges = torch.linspace(0, 1, 11).expand(1, 11)
    t = sample_pdf(edges, torch.zeros(1, 10), 1000, gen(), perturb=False)
    torch.testing.assert_close(t[0], (torch.arange(1000) + 0.5) / 1000, atol=1e-5, rtol=0)


def test_sample_pdf_follows_the_pdf():
    edges = torch.linspace(0, 1, 5).expand(1, 5)
    w = torch.tensor([[1.0, 3.0, 0.0, 4.0]])
    t = sample_pdf(edges, w, 8000, gen(), perturb=True, padding=0.0)
    counts = torch.histc(t, bins=4, min=0, max=1) / 8000
    torch.testing.assert_close(counts, torch.tensor([0.125, 0.375, 0.0, 0.5]), atol=0.02, rtol=0)


def test_ray_aabb_hits_and_misses():
    o = torch.tensor([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0], [0.0, 0.0, 0.0], [0.0, 0.0, -5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    b = ray_aabb(o, d, torch.full((3,), -1.0), torch.full((3,), 1.0))
    assert b.hit.tolist() == [True, False, True, False]
    torch.testing.assert_close(b.near[0], torch.tensor([4.0]))
    torch.testing.assert_close(b.far[0], torch.tensor([6.0]))
    torch.testing.assert_close(b.near[2], torch.tensor([0.0]))  # inside: starts at the origin
    torch.testing.assert_close(b.far[2], torch.tensor([1.0]))
    assert (b.near[~b.hit] == b.far[~b.hit]).all()


def test_ray_aabb_axis_parallel_rays_are_finite():
    o = torch.tensor([[0.5, 0.5, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    b = ray_aabb(o, d, torch.zeros(3), torch.ones(3))
    assert b.hit.item() and torch.isfinite(b.near).all() and torch.isfinite(b.far).all()
