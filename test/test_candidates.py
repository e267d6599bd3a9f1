"""model.candidates: text-conditioned attention over the detector's candidate cells (models.candidates)."""
import copy

import pytest
import torch
from test_grouped import clouds, config

from models.candidates import CandidateRanker
from models.inputs import collate, collate_grouped
from training.checkpoint import build_model

CANDIDATES = {"k": 8, "channels": 32, "layers": 1, "heads": 4}


def candidate_config(late: bool) -> dict:
    cfg = config(aux={"weight": 1.0})
    cfg["model"]["candidates"] = dict(CANDIDATES)
    cfg["model"].setdefault("fusion", {})["late"] = late
    return cfg


@pytest.mark.parametrize("late", [False, True])
def test_candidates_start_from_plain_mssg_and_group_like_flat_batches(late):
    torch.manual_seed(0)
    model = build_model(candidate_config(late)).eval()
    plain_cfg = candidate_config(late)
    del plain_cfg["model"]["candidates"]
    plain = build_model(plain_cfg).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("candidates.")})
    groups = clouds()
    grouped, flat = collate_grouped(groups), collate([s for g in groups for s in g])
    out_g, out_f = model(grouped), model(flat)
    assert not any(k.startswith("det_") for k in out_g)  # eval: the detector ran for the candidates, not returned
    for key in out_f:
        torch.testing.assert_close(out_g[key], out_f[key], rtol=1e-4, atol=1e-5)
    # the score layer starts at zero: the same heatmap as the model without the ranker
    torch.testing.assert_close(out_g["heatmap"], plain(grouped)["heatmap"])
    with torch.no_grad():
        model.candidates.score.bias.fill_(3.0)
    moved = (model(grouped)["heatmap"] - out_g["heatmap"]).flatten(1)
    assert ((moved > 2.9).sum(dim=1) == CANDIDATES["k"]).all()  # exactly K cells per command got the score


def test_candidates_train_and_need_aux_detection():
    torch.manual_seed(0)
    model = build_model(candidate_config(late=True)).train()
    batch = collate_grouped(clouds())
    losses = model.loss(model(batch), batch)
    losses["loss"].backward()
    assert all(p.grad is not None for p in model.candidates.parameters())
    assert model.candidates.score.weight.grad.abs().sum() > 0
    cfg = candidate_config(late=True)
    del cfg["model"]["aux_detection"]
    with pytest.raises(ValueError, match="model.candidates needs model.aux_detection"):
        build_model(cfg)
    cfg = candidate_config(late=True)
    cfg["model"]["candidates"]["kk"] = 3
    with pytest.raises(ValueError, match="model.candidates: got an unexpected keyword argument 'kk'"):
        build_model(cfg)


def test_ranker_learns_to_pick_the_candidate_a_word_names():
    """Word-level matching and comparison: each cloud holds 8 candidates of random classes; the command is a
    class word, and (second half) 'left' / 'right', which picks the leftmost / rightmost of that class. The
    [CLS]-free ranker must learn both from token features alone; chance is about 1 in 8."""
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    h = w = 8
    ranker = CandidateRanker(context_channels=4, text_channels=16, grid=((0.0, 0.0), (1.0, 1.0)), k=8,
                             channels=32, layers=2, heads=4)
    words = torch.randn(6, 16, generator=gen)  # 4 class words, "left", "right"

    def scene(n):
        cells = torch.stack([torch.randperm(h * w, generator=gen)[:8] for _ in range(n)])
        classes = torch.randint(0, 4, (n, 8), generator=gen)
        context = torch.zeros(n, 4, h * w)
        context[torch.arange(n)[:, None], classes, cells] = 1.0  # one-hot class at the candidate cells
        det = torch.full((n, 10, h * w), -5.0).scatter_(2, cells[:, None, :].expand(-1, 10, -1), 5.0)
        named = classes[:, 0]  # the class the command names: at least one candidate has it
        side = torch.randint(0, 3, (n,), generator=gen)  # 0: class only, 1: left, 2: right
        x = (cells % w).float() + torch.rand(n, 8, generator=gen) * 0.1  # ties broken
        match = classes == named[:, None]
        key = torch.where(side[:, None] == 2, x, -x)
        key = torch.where(match, key, torch.tensor(-1e9))
        # "class only" commands are asked where the class is unique; otherwise pick by side
        unique = match.sum(1) == 1
        side = torch.where(unique, torch.zeros_like(side), torch.where(side == 0, torch.ones_like(side), side))
        target = cells.gather(1, key.argmax(1, keepdim=True)).squeeze(1)
        tokens = torch.stack([words[named], words[torch.where(side == 2, 5, 4)]], dim=1)
        mask = torch.stack([torch.ones(n, dtype=torch.bool), side > 0], dim=1)
        return (torch.zeros(n, 1, h, w), context.view(n, 4, h, w), det.view(n, 10, h, w), tokens, mask), target

    def accuracy(inputs, target):
        with torch.no_grad():
            heat = ranker(*inputs[:3], None, *inputs[3:])
        return float((heat.flatten(1).argmax(1) == target).float().mean())

    test_inputs, test_target = scene(500)
    before = accuracy(test_inputs, test_target)
    optimizer = torch.optim.Adam(ranker.parameters(), lr=3e-3)
    for _ in range(400):
        inputs, target = scene(64)
        heat = ranker(*inputs[:3], None, *inputs[3:])
        loss = torch.nn.functional.cross_entropy(heat.flatten(1), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = accuracy(test_inputs, test_target)
    assert before < 0.3 and after > 0.8, (before, after)
