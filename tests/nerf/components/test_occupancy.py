"""The occupancy grid as an estimator (nerfacc's interface): its upkeep schedule and its samples."""

import torch

from nerf.components.occupancy import OccupancyGrid, march


def test_update_every_n_steps_fires_on_the_multiples_of_n_from_the_warm_up_on():
    grid = OccupancyGrid(8, step=0.05)
    calls = []

    def density(x):  # [m, 3] -> [m]: records each update (two probes per cell)
        calls.append(len(x))
        return torch.zeros(len(x))

    fired = [s for s in range(40) if grid.update_every_n_steps(s, density, None, n=8, warmup=12)]
    assert fired == [16, 24, 32]  # multiples of 8, none before step 12
    assert int(grid.updates) == 3 and len(calls) == 6
    assert not any(grid.update_every_n_steps(s, density, None, n=0) for s in range(20))  # never


def test_an_empty_field_empties_the_grid_and_sampling_finds_nothing():
    grid = OccupancyGrid(8, step=0.05)
    o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(4, 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1)
    near, far = torch.full((4, 1), 2.0), torch.full((4, 1), 4.0)
    before = grid.sampling(o, d, near, far, 0.05, None, False)
    assert len(before.t) > 0  # every cell occupied before the first update
    grid.update_every_n_steps(0, lambda x: torch.zeros(len(x)), None, n=1)
    assert grid.occupied_fraction() == 0.0
    assert len(grid.sampling(o, d, near, far, 0.05, None, False).t) == 0


def test_sampling_is_march_over_the_grid():
    grid = OccupancyGrid(16, step=0.02)
    grid.update(lambda x: (x.norm(dim=-1) < 0.5).float() * 100.0, None)  # a ball of density
    g = torch.Generator().manual_seed(0)
    o = torch.randn(32, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, -2.0])
    d = torch.nn.functional.normalize(
        torch.tensor([0.0, 0.0, 1.0]) + 0.2 * torch.randn(32, 3, generator=g), dim=-1
    )
    near, far = torch.full((32, 1), 1.0), torch.full((32, 1), 3.0)
    a = grid.sampling(o, d, near, far, 0.02, torch.Generator().manual_seed(1), True)
    b = march(o, d, near, far, grid, 0.02, torch.Generator().manual_seed(1), True)
    assert len(a.t) > 0
    for x, y in zip(a[:3], b[:3]):
        assert torch.equal(x, y)
