"""models.rerank.CandidateReranker: the peak cells it changes, its start as the identity, and that it learns to
pick between two candidates that only their positions and the command tell apart."""
import pytest
import torch

from models.rerank import CandidateReranker, build_rerank

GRID = ((-8.0, 0.0), (1.0, 1.0))  # 8 x 16 cells of 1 m, x in [-8, 8), y in [0, 8)


def test_it_starts_as_the_identity_and_changes_only_the_peak_cells():
    torch.manual_seed(0)
    rerank = CandidateReranker(5, 6, *GRID, candidates=3, dim=8, heads=2, layers=1).eval()
    heatmap = torch.full((1, 1, 8, 16), -5.0)
    for (r, c), v in {(1, 1): 3.0, (1, 2): 2.5, (5, 9): 2.0, (6, 14): 1.0, (3, 5): 0.5}.items():
        heatmap[0, 0, r, c] = v  # (1, 2) is next to the higher (1, 1): not a peak of its own
    fused, tokens, mask = torch.randn(1, 5, 8, 16), torch.randn(1, 4, 6), torch.ones(1, 4, dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(rerank(heatmap, fused, tokens, mask), heatmap)
        rerank.out.bias.fill_(1.0)
        changed = (rerank(heatmap, fused, tokens, mask) - heatmap)[0, 0].nonzero().tolist()
    assert changed == [[1, 1], [5, 9], [6, 14]]  # the 3 highest peaks


def test_it_learns_to_pick_the_candidate_the_command_places_on_its_side():
    """Two identical objects, one left and one right of the ego, with equal logits: only the command ("left" /
    "right", two token vectors) and the candidates' positions say which one is meant."""
    torch.manual_seed(0)
    rerank = CandidateReranker(4, 6, *GRID, candidates=4, dim=16, heads=2, layers=1)
    words = {"left": torch.randn(1, 6), "right": torch.randn(1, 6)}
    optimizer = torch.optim.Adam(rerank.parameters(), lr=3e-3)

    def scenes(n, generator):
        rows = torch.randint(1, 7, (n, 2), generator=generator)
        cols = torch.stack([torch.randint(1, 7, (n,), generator=generator),
                            torch.randint(9, 15, (n,), generator=generator)], 1)  # a left and a right object
        side = torch.randint(0, 2, (n,), generator=generator)
        heatmap = torch.full((n, 1, 8, 16), -4.0)
        heatmap[torch.arange(n), 0, rows[:, 0], cols[:, 0]] = 2.0
        heatmap[torch.arange(n), 0, rows[:, 1], cols[:, 1]] = 2.0
        target = rows[torch.arange(n), side] * 16 + cols[torch.arange(n), side]
        tokens = torch.stack([words["left" if s == 0 else "right"] for s in side.tolist()])
        return heatmap, torch.ones(n, 4, 8, 16), tokens, torch.ones(n, 1, dtype=torch.bool), target

    generator = torch.Generator().manual_seed(1)
    for _ in range(150):
        heatmap, fused, tokens, mask, target = scenes(32, generator)
        loss = torch.nn.functional.cross_entropy(rerank(heatmap, fused, tokens, mask).flatten(1), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    heatmap, fused, tokens, mask, target = scenes(200, torch.Generator().manual_seed(2))
    with torch.no_grad():
        picked = rerank.eval()(heatmap, fused, tokens, mask).flatten(1).argmax(1)
    assert (picked == target).float().mean() > 0.95  # chance: 0.5


def test_config_errors_name_the_key():
    assert build_rerank(None, 4, 6, GRID) is None
    with pytest.raises(ValueError, match="model.rerank"):
        build_rerank({"candidates": 1}, 4, 6, GRID)
    with pytest.raises(ValueError, match="model.rerank"):
        build_rerank([16], 4, 6, GRID)
    with pytest.raises((TypeError, ValueError), match="model.rerank"):
        build_rerank({"candidate": 16}, 4, 6, GRID)
