"""train.lr_scale parameter groups, train.freeze, and resuming with a changed schedule length (training.train)."""
import math

import pytest
import torch

from training.checkpoint import build_model, save_training_state
from training.config import load_config
from training.train import build_optimizer, freeze, resume_state


class TwoPart(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.text_encoder = torch.nn.Linear(3, 3)
        self.head = torch.nn.Linear(3, 1)


def _cfg(**extra):
    return {"optimizer": "adamw", "schedule": "onecycle", "lr": 1e-3, "pct_start": 0.5, **extra}


def test_lr_scale_gives_the_prefix_its_own_onecycle_peak():
    model = TwoPart()
    optimizer, scheduler = build_optimizer(_cfg(lr_scale={"text_encoder": 0.05}), model, total_steps=10)
    groups = optimizer.param_groups
    assert len(groups) == 2 and groups[1]["name"] == "text_encoder"
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in model.text_encoder.parameters()}
    assert {id(p) for p in groups[0]["params"]} == {id(p) for p in model.head.parameters()}
    peaks = [0.0, 0.0]
    for _ in range(10):
        optimizer.step()
        scheduler.step()
        peaks = [max(peak, g["lr"]) for peak, g in zip(peaks, groups)]
    assert peaks[0] == pytest.approx(1e-3, rel=1e-6) and peaks[1] == pytest.approx(5e-5, rel=1e-6)


def test_lr_scale_naming_no_parameters_is_an_error():
    with pytest.raises(ValueError, match="text_encodr"):
        build_optimizer(_cfg(lr_scale={"text_encodr": 0.1}), TwoPart(), total_steps=10)


def test_freeze_keeps_the_prefix_as_initialised_and_out_of_the_optimizer():
    model = TwoPart()
    before, bias = model.text_encoder.weight.detach().clone(), model.text_encoder.bias.detach().clone()
    assert freeze(model, ["text_encoder.weight"]) == 9
    optimizer, _ = build_optimizer(_cfg(lr_scale={"text_encoder": 0.1}), model, total_steps=10)
    assert all(p is not model.text_encoder.weight for g in optimizer.param_groups for p in g["params"])
    for _ in range(3):
        optimizer.zero_grad()
        model.head(model.text_encoder(torch.ones(2, 3))).sum().backward()
        optimizer.step()
    assert torch.equal(model.text_encoder.weight, before) and model.text_encoder.weight.grad is None
    assert not torch.equal(model.text_encoder.bias, bias)  # the rest of the prefix still trains
    with pytest.raises(ValueError, match="no parameters under 'text_encodr'"):
        freeze(TwoPart(), ["text_encodr"])


def test_resume_with_a_longer_schedule_continues_instead_of_running_past_the_end(tmp_path):
    config = load_config("detector_sim.yaml")  # a real checkpoint needs a real model config

    def detector():
        return build_model(config)

    model = detector()
    optimizer, scheduler = build_optimizer(_cfg(), model, total_steps=10)
    for _ in range(10):
        optimizer.step()
        scheduler.step()
    save_training_state(tmp_path / "last", model, config, optimizer, scheduler,
                        {"step": 10, "best": 1.0, "total_steps": 10})

    longer_opt, longer_sched = build_optimizer(_cfg(), model, total_steps=20)
    state = resume_state(tmp_path / "last", detector(), longer_opt, longer_sched, total_steps=20)
    assert state["step"] == 10
    lrs = []
    for _ in range(10):  # the saved 10-step OneCycleLR would raise on its 11th step
        longer_opt.step()
        longer_sched.step()
        lrs.append(longer_opt.param_groups[0]["lr"])
    annealing = lrs[:9]  # steps 11..19: the annealing half of the 20-step cycle, down to its floor
    assert annealing == sorted(annealing, reverse=True) and annealing[-1] < 1e-5, lrs

    same_opt, same_sched = build_optimizer(_cfg(), model, total_steps=10)
    resume_state(tmp_path / "last", detector(), same_opt, same_sched, total_steps=10)
    assert same_sched.last_epoch == 10 and not math.isnan(same_opt.param_groups[0]["lr"])
