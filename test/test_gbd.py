"""Grounding by detection: RoI sampling, matching loss, frozen detector, --init-from, learning, configs."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from models.boxes import bev_iou_paired
from models.checkpoint import load_model
from models.gbd import bilinear_bev_sample, roi_points
from training.checkpoint import build_model, save_model
from training.losses import GBDLoss

torch.set_num_threads(2)

SIM_RANGE = [-14.4, 0.0, -5.0, 14.4, 43.2, 3.0]
DETECTOR = {
    "point_encoder": {"type": "pillars", "point_cloud_range": SIM_RANGE, "voxel_size": [0.6, 0.6, 8.0],
                      "num_filters": [16]},
    "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [16, 32],
                     "upsample_strides": [1, 2], "num_upsample_filters": [16, 16]},
    "head": {"head_channels": 16, "sub_head_convs": 1},
    "decode": {"pre_max": 64, "num_proposals": 16},
}


def gbd_config(**matching) -> dict:
    return {"model": {"type": "gbd", "detector": copy.deepcopy(DETECTOR),
                      "text_encoder": {"type": "gru", "embed_dim": 32, "hidden_size": 32},
                      "matching": {"latent_dim": 32, "hidden_dim": 32, **matching}}}


def detector_config() -> dict:
    return {"model": {"type": "detector", **copy.deepcopy(DETECTOR)}}


def test_roi_points_are_centre_and_side_face_centres():
    box = torch.tensor([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, math.pi / 2]])  # heading +y, length 4 along y
    pts = roi_points(box)[0]
    want = torch.tensor([[1.0, 2.0], [1.0, 4.0], [1.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    assert torch.allclose(pts, want, atol=1e-6)


def test_bilinear_sample_of_a_linear_map_returns_the_coordinates():
    origin, cell = (-10.0, 5.0), (0.5, 0.25)
    h, w = 40, 30
    cols = origin[0] + (torch.arange(w) + 0.5) * cell[0]   # cell centres
    rows = origin[1] + (torch.arange(h) + 0.5) * cell[1]
    bev = torch.stack([cols[None, :].expand(h, w), rows[:, None].expand(h, w)])[None]  # (1, 2, H, W)
    xy = torch.tensor([[[-3.3, 7.7], [0.1, 9.9], [2.0, 12.3]]])
    assert torch.allclose(bilinear_bev_sample(bev, xy, origin, cell), xy, atol=1e-5)
    off_map = bilinear_bev_sample(bev, torch.tensor([[[50.0, 50.0]]]), origin, cell)
    assert torch.equal(off_map, torch.zeros(1, 1, 2))


def test_gbd_loss_picks_highest_iou_proposal_and_skips_uncovered_samples():
    gt = torch.tensor([[0.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0], [10.0, 10.0, 0.0, 0.6, 0.6, 1.8, 0.0]])
    proposals = torch.tensor([[[0.3, 0.0, 0, 2, 4, 1.5, 0.0], [0.0, 0.0, 0, 2, 4, 1.5, 0.0], [5, 5, 0, 2, 4, 1.5, 0]],
                              [[10.5, 10.5, 0, .6, .6, 1.8, 0], [20, 20, 0, 2, 4, 1.5, 0], [0, 0, 0, 2, 4, 1.5, 0]]])
    logits = torch.tensor([[1.0, 2.0, -1.0], [0.5, 0.1, 0.2]], requires_grad=True)
    valid = torch.tensor([[True, True, True], [True, True, False]])
    out = GBDLoss()({"logits": logits, "proposals": proposals, "valid": valid}, gt, ["car", "pedestrian"])
    # sample 0: positive = proposal 1 (IoU 1); sample 1: the pedestrian's best IoU is 0 < 0.25 -> skipped
    assert float(out["num_skipped"]) == 1.0
    want = -torch.log_softmax(torch.tensor([1.0, 2.0, -1.0]), 0)[1]
    assert math.isclose(float(out["loss"].detach()), float(want), rel_tol=1e-6)
    out["loss"].backward()
    assert logits.grad[1].abs().sum() == 0


def test_detector_is_frozen_loaded_by_init_from_and_predict_picks_best_proposal(tmp_path):
    from training.train import init_from

    detector = build_model(detector_config())
    with torch.no_grad():
        for p in detector.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_model(detector, detector_config(), tmp_path / "det")
    model = build_model(gbd_config())
    stats = init_from(model, tmp_path / "det")
    assert stats["loaded"] == len(detector.state_dict())
    own = model.state_dict()
    assert all(torch.equal(own[f"detector.{k}"], v) for k, v in detector.state_dict().items())
    model.train()
    assert not model.detector.training and all(not p.requires_grad for p in model.detector.parameters())
    rng = np.random.default_rng(0)
    points = [torch.from_numpy(rng.uniform([-14, 1, -2, 0, 0], [14, 42, 1, 255, 31], (4000, 5)).astype(np.float32))
              for _ in range(2)]
    batch = {"points": points, "commands": ["the red car on the left", "that pedestrian"]}
    out = model(batch)
    out["logits"].sum().backward()
    assert all(p.grad is None for p in model.detector.parameters())
    assert model.roi_mlp[0].weight.grad is not None and model.log_temperature.grad is not None
    model.eval()
    pred = model.predict(batch)
    det = model.detector.detect(batch)
    best = out["logits"].argmax(1)
    assert torch.allclose(pred["boxes"], det["boxes"][torch.arange(2), best])
    assert ((pred["scores"] > 0) & (pred["scores"] <= 1)).all()
    # another architecture: a clear error, not a half-initialised detector
    other = gbd_config()
    other["model"]["detector"]["head"]["head_channels"] = 8
    with pytest.raises(ValueError, match="detector"):
        init_from(build_model(other), tmp_path / "det")
    save_model(model, gbd_config(), tmp_path / "gbd")
    assert torch.equal(load_model(tmp_path / "gbd").predict(batch)["boxes"], pred["boxes"])


def test_overfits_eight_sim_samples_and_language_picks_the_proposal(sim_dataroot):
    """Proposals = every annotated object of the keyframe (a perfect detector): the matching must learn,
    from the language, which of them each of two commands on the same keyframe refers to."""
    from test_models import two_commands_per_keyframe

    from models.inputs import collate
    from training.data.nuscenes import Talk2CarDataset

    torch.manual_seed(0)
    dataset = Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "train_commands.json", with_all_boxes=True)
    samples = two_commands_per_keyframe(dataset)
    batch = collate(samples)
    model = build_model(gbd_config(temperature=10.0))
    k = model.detector.num_proposals
    boxes = torch.zeros(len(samples), k, 7)
    valid = torch.zeros(len(samples), k, dtype=torch.bool)
    for i, s in enumerate(samples):
        m = min(k, len(s.all_boxes))
        boxes[i, :m], valid[i, :m] = torch.from_numpy(s.all_boxes[:m]), True
    model.detector.decode = lambda outputs: {"boxes": boxes, "scores": valid.float(), "labels": torch.zeros_like(
        valid, dtype=torch.long), "valid": valid}
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    for step in range(60):
        model.train()
        losses = model.loss(model(batch), batch)
        assert float(losses["num_skipped"]) == 0
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
    model.eval()
    pred = model.predict(batch)["boxes"]
    iou = bev_iou_paired(pred, batch["gt_boxes"])
    assert (iou > 0.9).float().mean() >= 7 / 8, f"IoU with the referred object: {iou.numpy().round(2)}"
