"""Checkpoints: exact round trips, self-containment, clear errors, no pickle, resumable training state."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from models.checkpoint import default_text_encoder_path, load_model
from training.checkpoint import attach_loss, build_model, load_training_state, save_model, save_training_state

torch.set_num_threads(2)


def config(text_type="bert", pretrained=None) -> dict:
    text = {"type": "bert", "num_layers": 2, "pretrained": pretrained} if text_type == "bert" else \
        {"type": "gru", "embed_dim": 16, "hidden_size": 16, "pretrained": pretrained}
    return {"name": "tiny", "model": {
        "point_encoder": {"type": "pillars", "point_cloud_range": [-8, -8, -3, 8, 8, 3], "voxel_size": [0.5, 0.5, 6],
                          "num_filters": [16]},
        "bev_backbone": {"layer_nums": [1], "layer_strides": [1], "num_filters": [16], "upsample_strides": [1],
                         "num_upsample_filters": [16]},
        "text_encoder": text,
        "fusion": {"channels": 16},
        "wsa": {"num_heads": 2, "window_size": 4},
        "head": {"head_channels": 16},
        "loss": {"gamma": 0.5},
    }}


def batch(seed=0) -> dict:
    rng = np.random.default_rng(seed)
    clouds = [np.concatenate([rng.uniform([-9, -9, -3], [9, 9, 2], (700, 3)), rng.uniform(0, 255, (700, 2))], 1)
              for _ in range(2)]
    return {"points": [torch.from_numpy(c.astype(np.float32)) for c in clouds],
            "commands": ["stop behind the blue van", "follow that cyclist"],
            "gt_boxes": torch.tensor([[1.0, 2, -1, 2, 4, 1.5, 0.4], [-3, -5, -1, 0.7, 1.8, 1.7, -2]])}


def trained_a_little(cfg: dict, steps: int = 2):
    """A model whose BN statistics and weights differ from a fresh build."""
    torch.manual_seed(0)
    model = build_model(cfg).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.99))
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-3, total_steps=10)
    for step in range(steps):
        data = batch(step)
        loss = model.loss(model(data), data)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()
    return model.eval(), optimizer, scheduler


def assert_no_pickle(folder: Path):
    for path in folder.rglob("*"):
        if path.is_file():
            assert path.suffix not in {".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt"}, path
            head = path.read_bytes()[:4]
            assert not head.startswith(b"\x80"), f"{path} starts with a pickle protocol header"
            assert not head.startswith(b"PK\x03\x04"), f"{path} is a zip (torch.save) archive"


@pytest.mark.parametrize("text_type", ["bert", "gru"])
def test_round_trip_gives_identical_predictions(tmp_path, text_type):
    cfg = config(text_type)
    model, _, _ = trained_a_little(cfg)
    out = save_model(model, cfg, tmp_path / "ckpt")
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert {"config.json", "model.safetensors", "text_encoder/tokenizer.json"} <= set(names)
    assert ("text_encoder/config.json" in names) == (text_type == "bert")
    assert_no_pickle(out)
    umask = os.umask(0)
    os.umask(umask)
    for name in ("config.json", "model.safetensors"):  # the umask's mode, not safetensors' owner-only 0600
        assert (out / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    saved = json.loads((out / "config.json").read_text())
    assert saved["model"] == cfg["model"] and saved["provenance"]["text_encoder_source"]
    loaded = load_model(out)
    assert not loaded.training
    data = batch(5)
    expected, got = model.predict(data), loaded.predict(data)
    torch.testing.assert_close(got["boxes"], expected["boxes"], rtol=0, atol=0)
    torch.testing.assert_close(got["scores"], expected["scores"], rtol=0, atol=0)
    # the runtime load carries no loss (the node needs none); training attaches it to a loaded model too
    with pytest.raises(RuntimeError, match="without a criterion"):
        loaded.loss(loaded(data), data)
    attach_loss(loaded, cfg).train()
    assert torch.isfinite(loaded.loss(loaded(data), data)["loss"])


def test_checkpoint_is_self_contained(tmp_path):
    bert_copy = tmp_path / "my_bert"
    shutil.copytree(default_text_encoder_path(), bert_copy)
    cfg = config("bert", pretrained=str(bert_copy))
    model = build_model(cfg).eval()
    out = save_model(model, cfg, tmp_path / "ckpt")
    shutil.rmtree(bert_copy)  # the checkpoint must not need the folder it was built from
    data = batch(1)
    torch.testing.assert_close(load_model(out).predict(data)["boxes"], model.predict(data)["boxes"], rtol=0, atol=0)


def test_missing_pretrained_path_is_named(tmp_path):
    missing = tmp_path / "no_such_bert"
    with pytest.raises(FileNotFoundError, match="no_such_bert"):
        build_model(config("bert", pretrained=str(missing)))
    with pytest.raises(ValueError, match="model"):
        build_model({"data": {}})


def test_overwrite_is_atomic_and_refuses_foreign_folders(tmp_path):
    cfg = config("gru")
    model = build_model(cfg).eval()
    out = tmp_path / "ckpt"
    save_model(model, cfg, out)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.5)
    save_model(model, cfg, out)  # replaces the old checkpoint
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temp/old folders left behind
    torch.testing.assert_close(load_model(out).predict(batch())["boxes"], model.predict(batch())["boxes"])
    foreign = tmp_path / "results"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="results"):
        save_model(model, cfg, foreign)
    assert (foreign / "notes.txt").read_text() == "keep me"


@pytest.fixture()
def saved(tmp_path) -> Path:
    cfg = config("gru")
    return save_model(build_model(cfg), cfg, tmp_path / "ckpt")


def test_missing_directory_and_files_are_named(saved, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_model(tmp_path / "nowhere")
    (saved / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        load_model(saved)
    (saved / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_model(saved)


def test_corrupt_files_are_named(saved):
    weights = saved / "model.safetensors"
    intact = weights.read_bytes()
    weights.write_bytes(intact[: len(intact) // 2])
    with pytest.raises(ValueError, match="model.safetensors"):
        load_model(saved)
    weights.write_bytes(intact)
    (saved / "config.json").write_text('{"model": {"point_encoder": ')
    with pytest.raises(ValueError, match="config.json is not valid JSON"):
        load_model(saved)


def test_missing_and_mismatched_keys_are_reported(saved):
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(saved / "model.safetensors"))
    dropped = next(k for k in tensors if k.startswith("head."))
    save_file({k: v for k, v in tensors.items() if k != dropped}, str(saved / "model.safetensors"))
    with pytest.raises(ValueError, match="missing") as err:
        load_model(saved)
    assert dropped in str(err.value) and "model.safetensors" in str(err.value)
    cfg = json.loads((saved / "config.json").read_text())
    cfg["model"]["fusion"]["channels"] = 8  # weights no longer fit the architecture
    (saved / "config.json").write_text(json.dumps(cfg))
    save_file(tensors, str(saved / "model.safetensors"))
    with pytest.raises(ValueError, match="wrong shape"):
        load_model(saved)


def test_training_state_resumes_exactly(tmp_path):
    cfg = config("gru")
    model, optimizer, scheduler = trained_a_little(cfg, steps=3)
    out = save_training_state(tmp_path / "last", model, cfg, optimizer, scheduler, {"step": 3, "best": 0.25})
    assert_no_pickle(out)
    assert (out / "model.safetensors").is_file() and (out / "training_state.safetensors").is_file()

    torch.manual_seed(123)
    resumed = build_model(cfg)
    opt2 = torch.optim.AdamW(resumed.parameters(), lr=1e-3, betas=(0.5, 0.5))
    sched2 = torch.optim.lr_scheduler.OneCycleLR(opt2, max_lr=1e-3, total_steps=10)
    extra = load_training_state(out, resumed, opt2, sched2)
    assert extra == {"step": 3, "best": 0.25}
    assert opt2.param_groups[0]["betas"] == optimizer.param_groups[0]["betas"] and isinstance(
        opt2.param_groups[0]["betas"], tuple)
    assert sched2.last_epoch == scheduler.last_epoch
    for m, opt, sched in ((model, optimizer, scheduler), (resumed, opt2, sched2)):
        m.train()
        data = batch(7)
        torch.manual_seed(7)  # same negative-sampling mask for both
        loss = m.loss(m(data), data)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    for (name, a), b in zip(model.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    assert sched2.get_last_lr() == scheduler.get_last_lr()


def test_training_state_errors_name_the_file(tmp_path):
    cfg = config("gru")
    model, optimizer, scheduler = trained_a_little(cfg, steps=1)
    out = save_training_state(tmp_path / "last", model, cfg, optimizer, None, {"step": 1})
    with pytest.raises(ValueError, match="no scheduler state"):
        load_training_state(out, model, optimizer, scheduler)
    (out / "training_state.json").write_text("{")
    with pytest.raises(ValueError, match="training_state.json"):
        load_training_state(out, model, optimizer)
    with pytest.raises(TypeError, match="without pickle"):
        save_training_state(tmp_path / "other", model, cfg, optimizer, None, {"callback": print})
