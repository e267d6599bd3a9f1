"""models.spatial_prior.TextSpatialPrior: it starts at zero, and it learns to pick, between two equal objects, the one
in the region the command names (test_export trains a tiny MSSG with it and checks the exported graphs' parity)."""
import pytest
import torch

from models.spatial_prior import TextSpatialPrior, build_spatial_prior

GRID = ((0.0, -8.0), (1.0, 1.0))  # 16 x 16 cells of 1 m: x (forward) in [0, 16), y (left) in [-8, 8)


def test_it_starts_at_zero_and_is_one_map_per_command():
    prior = TextSpatialPrior(6, *GRID, basis=4, hidden=8)
    bonus = prior(torch.randn(3, 5, 6), torch.ones(3, 5, dtype=torch.bool), (16, 16))
    assert bonus.shape == (3, 1, 16, 16) and torch.equal(bonus, torch.zeros_like(bonus))


def test_it_learns_the_side_a_command_names():
    """Two objects with equal logits, one left of the ego (y > 0) and one right of it: only the command ("the car on
    the left" / "... right": three token vectors, the last one padding) and the prior say which is meant."""
    torch.manual_seed(0)
    prior = TextSpatialPrior(6, *GRID, basis=8, hidden=16)
    car, pad = torch.randn(6), torch.randn(6)
    words = {side: torch.stack([car, torch.randn(6), pad]) for side in ("left", "right")}
    mask = torch.tensor([True, True, False])
    optimizer = torch.optim.Adam(prior.parameters(), lr=1e-2)

    def scenes(n, generator):
        cols = torch.randint(1, 15, (n, 2), generator=generator)                    # x anywhere ahead
        rows = torch.stack([torch.randint(10, 16, (n,), generator=generator),       # y in [2, 8): left
                            torch.randint(0, 6, (n,), generator=generator)], 1)     # y in [-8, -2): right
        side = torch.randint(0, 2, (n,), generator=generator)
        heatmap = torch.full((n, 1, 16, 16), -4.0)
        for k in (0, 1):
            heatmap[torch.arange(n), 0, rows[:, k], cols[:, k]] = 2.0
        target = rows[torch.arange(n), side] * 16 + cols[torch.arange(n), side]
        tokens = torch.stack([words["left" if s == 0 else "right"] for s in side.tolist()])
        return heatmap, tokens, mask.expand(n, -1), target

    generator = torch.Generator().manual_seed(1)
    for _ in range(150):
        heatmap, tokens, token_mask, target = scenes(32, generator)
        loss = torch.nn.functional.cross_entropy((heatmap + prior(tokens, token_mask, (16, 16))).flatten(1), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    heatmap, tokens, token_mask, target = scenes(200, torch.Generator().manual_seed(2))
    with torch.no_grad():
        picked = (heatmap + prior(tokens, token_mask, (16, 16))).flatten(1).argmax(1)
        padded = tokens.clone()
        padded[:, 2] = 1e3  # the padding token is masked: it changes nothing
        assert torch.equal(prior(padded, token_mask, (16, 16)), prior(tokens, token_mask, (16, 16)))
    assert (picked == target).float().mean() > 0.95  # chance: 0.5


def test_config_errors_name_the_key():
    assert build_spatial_prior(None, 6, GRID) is None
    with pytest.raises(ValueError, match="model.spatial_prior"):
        build_spatial_prior({"basis": 0}, 6, GRID)
    with pytest.raises(ValueError, match="model.spatial_prior"):
        build_spatial_prior([16], 6, GRID)
    with pytest.raises((TypeError, ValueError), match="model.spatial_prior"):
        build_spatial_prior({"bases": 16}, 6, GRID)
