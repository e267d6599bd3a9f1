"""MSSG modules, loss and decoding: shapes, hand-computed losses, exact decoding, gradients, learning."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import spconv.pytorch as spconv
import torch
import torch.nn.functional as F
from torch import nn

from models.boxes import bev_iou_paired, normalize_angle
from models.heads import CenterGridCoder
from models.point_encoders import Voxelizer, build_point_encoder
from models.wsa import WindowAttention
from models.checkpoint import load_model
from training.checkpoint import build_model, save_model
from training.losses import (GroundingLoss, gaussian_cell_target, masked_softmax_nll, regression_window,
                             sample_location_mask)

torch.set_num_threads(2)

PILLARS = {"type": "pillars", "point_cloud_range": [-12, -12, -3, 12, 12, 3], "voxel_size": [0.5, 0.5, 6],
           "num_filters": [32]}
VOXELNET = {"type": "voxelnet", "point_cloud_range": [-8, -8, -5, 8, 8, 3], "voxel_size": [0.25, 0.25, 0.2],
            "channels": [8, 16, 16, 32], "blocks_per_stage": 1, "out_channels": 16}
SMALL_MODEL = {
    "point_encoder": PILLARS,
    "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [32, 64], "upsample_strides": [1, 2],
                     "num_upsample_filters": [32, 32]},
    "text_encoder": {"type": "gru", "embed_dim": 64, "hidden_size": 64},
    "fusion": {"channels": 32},
    "wsa": {"num_blocks": 2, "num_heads": 2, "window_size": 8},
    "head": {"head_channels": 32},
    "loss": {"gamma": 0.4, "reg_weight": 0.25},
}


def small_config(**sections) -> dict:
    model = copy.deepcopy(SMALL_MODEL)
    model.update(copy.deepcopy(sections))
    return {"model": model}


def random_cloud(rng, n, lo=-14.0, hi=14.0) -> torch.Tensor:
    xyz = rng.uniform([lo, lo, -4], [hi, hi, 2], (n, 3))
    return torch.from_numpy(np.concatenate([xyz, rng.uniform(0, 255, (n, 1)), rng.integers(0, 32, (n, 1))], 1)
                            .astype(np.float32))


# ----------------------------------------------------------------------------------------- point encoders


def test_voxelizer_matches_numpy_oracle():
    rng = np.random.default_rng(0)
    vox = Voxelizer([-2, -2, -1, 2, 2, 1], [0.5, 0.5, 0.5], max_points_per_voxel=3)
    cloud = random_cloud(rng, 400, lo=-3, hi=3)
    cloud[:10, :3] = torch.tensor([0.1, 0.1, 0.1])  # one crowded voxel: only its first 3 points count
    v = vox([cloud])
    pts = cloud.numpy().astype(np.float64)
    inside = np.all((pts[:, :3] >= [-2, -2, -1]) & (pts[:, :3] < [2, 2, 1]), axis=1)
    cells = np.floor((pts[inside, :3] - [-2, -2, -1]) / 0.5).astype(int)
    feats = pts[inside, :4] / [1, 1, 1, 255.0]
    keys, inverse = np.unique(cells[:, ::-1], axis=0, return_inverse=True)  # (z, y, x) order
    expected = {}
    for k in range(len(keys)):
        members = np.flatnonzero(inverse.ravel() == k)[:3]
        expected[tuple(keys[k])] = feats[members].mean(0)
    got_coords = v.coords[:, 1:].numpy()
    assert v.coords[:, 0].eq(0).all() and len(got_coords) == len(expected)
    means = torch.zeros(v.num_voxels, 4, dtype=torch.float64).index_add_(0, v.point_voxel, v.point_features.double())
    means /= torch.bincount(v.point_voxel, minlength=v.num_voxels).unsqueeze(1)
    for coord, mean in zip(map(tuple, got_coords), means.numpy()):
        np.testing.assert_allclose(mean, expected[coord], rtol=1e-5, atol=1e-5)
    assert torch.bincount(v.point_voxel).max() == 3


@pytest.mark.parametrize("cfg", [PILLARS, VOXELNET], ids=["pillars", "voxelnet"])
def test_point_encoder_shapes_and_batch_independence(cfg):
    torch.manual_seed(0)
    encoder = build_point_encoder(cfg).eval()
    rng = np.random.default_rng(1)
    clouds = [random_cloud(rng, 3000), random_cloud(rng, 1200)]
    bev = encoder(clouds)
    nx, ny, _ = encoder.voxelizer.grid_size
    stride = encoder.stride
    assert bev.shape == (2, encoder.out_channels, math.ceil(ny / stride), math.ceil(nx / stride))
    assert tuple(bev.shape[2:]) == encoder.bev_shape
    alone = encoder([clouds[1]])
    torch.testing.assert_close(alone[0], bev[1], rtol=1e-4, atol=1e-5)
    assert not torch.allclose(bev[0], bev[1])


def test_pillar_canvas_is_filled_exactly_at_occupied_pillars():
    encoder = build_point_encoder(PILLARS).eval()
    rng = np.random.default_rng(2)
    cloud = random_cloud(rng, 500)
    bev = encoder([cloud])[0]
    pts = cloud.numpy()
    inside = np.all((pts[:, :3] >= [-12, -12, -3]) & (pts[:, :3] < [12, 12, 3]), axis=1)
    cols, rows = np.floor((pts[inside, :2] + 12) / 0.5).astype(int).T
    occupied = np.zeros((48, 48), bool)
    occupied[rows, cols] = True
    # ReLU features of a real pillar are rarely all exactly zero; empty cells must be exactly zero
    assert not bev[:, ~torch.from_numpy(occupied)].any()
    assert (bev[:, torch.from_numpy(occupied)].abs().sum(0) > 0).float().mean() > 0.95


def test_voxelnet_reduces_height_like_centerpoint():
    encoder = build_point_encoder(dict(VOXELNET, channels=[16, 32, 64, 128], out_channels=128))
    assert encoder.sparse_shape[0] == 41  # 40 z voxels + 1, as CenterPoint's nuScenes grid
    assert encoder.out_channels == 128 * 2  # z: 41 -> 21 -> 11 -> 5 -> 2


def test_point_encoder_rejects_bad_config_and_input():
    with pytest.raises(ValueError, match="point_encoder.type"):
        build_point_encoder(dict(PILLARS, type="pointnet"))
    with pytest.raises(ValueError, match="one voxel along z"):
        build_point_encoder(dict(PILLARS, voxel_size=[0.5, 0.5, 0.5]))
    with pytest.raises(ValueError, match=r"points\[0\]"):
        build_point_encoder(PILLARS)([torch.zeros(10, 3)])


@pytest.mark.parametrize("kind", ["sparse", "subm"])
def test_sparse_conv_matches_dense_conv3d_with_two_threads(kind):
    """spconv 2.3's own CPU kernels are wrong with >1 thread (models/spconv_cpu.py); ours must be exact."""
    torch.manual_seed(0)
    shape = [21, 32, 32]
    coords = torch.stack([torch.randint(0, 2, (1500,)), torch.randint(0, 21, (1500,)), torch.randint(0, 32, (1500,)),
                          torch.randint(0, 32, (1500,))], 1)
    coords = torch.unique(coords, dim=0).int()
    feats = torch.randn(len(coords), 4, dtype=torch.float64, requires_grad=True)
    conv = (spconv.SparseConv3d(4, 6, 3, stride=2, padding=1, bias=False) if kind == "sparse" else
            spconv.SubMConv3d(4, 6, 3, padding=1, bias=False)).double()
    x = spconv.SparseConvTensor(feats, coords, shape, 2)
    out = conv(x).dense()
    dense_in = x.dense()
    occupied = (dense_in.detach().abs().sum(1, keepdim=True) > 0).double()
    weight = conv.weight.permute(0, 4, 1, 2, 3)  # KRSC (out, kz, ky, kx, in) -> (out, in, kz, ky, kx)
    ref = F.conv3d(dense_in, weight, stride=conv.stride, padding=conv.padding)
    if kind == "subm":
        active = occupied
    else:
        active = (F.conv3d(occupied, torch.ones(1, 1, 3, 3, 3, dtype=torch.float64), stride=2, padding=1) > 0).double()
    ref = ref * active
    torch.testing.assert_close(out, ref)
    grad_out = torch.randn_like(ref)
    got = torch.autograd.grad((out * grad_out).sum(), [feats, conv.weight])
    want = torch.autograd.grad((ref * grad_out).sum(), [feats, conv.weight])
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)


# ------------------------------------------------------------------------------------------ text encoders


@pytest.mark.parametrize("kind", ["bert", "gru"])
def test_text_encoder_shapes_and_padding_invariance(kind):
    text_cfg = {"type": "bert", "num_layers": 2} if kind == "bert" else {"type": "gru", "embed_dim": 32,
                                                                         "hidden_size": 24}
    model = build_model(small_config(text_encoder=text_cfg)).eval()
    encoder = model.text_encoder
    commands = ["stop next to the red car", "park behind the white truck on the right side of the road"]
    with torch.no_grad():
        feats = encoder(commands)
        alone = encoder(commands[:1])
    assert feats.shape == (2, 384 if kind == "bert" else 48) == (2, encoder.out_channels)
    if kind == "bert":
        assert len(encoder.bert.encoder.layer) == 2
    torch.testing.assert_close(alone[0], feats[0], rtol=1e-4, atol=1e-5)  # padding must not leak in
    assert not torch.allclose(feats[0], feats[1])
    with pytest.raises(ValueError, match="list of strings"):
        encoder("a bare string")
    with torch.no_grad():
        text = encoder.encode(commands)
    torch.testing.assert_close(text.pooled, feats)
    lengths = [len(encoder.tokenizer(c)["input_ids"]) for c in commands]
    assert text.mask.sum(1).tolist() == lengths and text.tokens.shape == (2, max(lengths), encoder.out_channels)
    if kind == "bert":
        torch.testing.assert_close(text.tokens[:, 0], feats)  # [CLS]
    else:  # the forward direction's last real step is its final state
        half = encoder.gru.hidden_size
        torch.testing.assert_close(text.tokens[0, lengths[0] - 1, :half], feats[0, :half])
        assert torch.all(text.tokens[0, lengths[0]:] == 0)


def test_bert_encoder_on_real_tokens_only_equals_the_bertmodel_and_its_gradients():
    """The encoder runs the layers on the real tokens alone (the padding skipped): the BertModel's own forward on
    the padded batch is the oracle, for the features of every real token and for the weights' gradients."""
    model = build_model(small_config(text_encoder={"type": "bert", "num_layers": 2})).eval()
    encoder = model.text_encoder
    commands = ["stop", "park behind the white truck on the right side of the road", "follow the second red car"]
    text = encoder.encode(commands)
    (text.tokens[text.mask] ** 2).sum().backward()
    ours = {name: p.grad.clone() for name, p in encoder.bert.named_parameters()}
    encoder.zero_grad()
    tokens = encoder.tokenizer(commands, padding=True, return_tensors="pt")
    reference = encoder.bert(**tokens).last_hidden_state
    mask = tokens["attention_mask"].bool()
    assert torch.equal(mask, text.mask) and mask.sum() < mask.numel()  # the batch has padding to skip
    torch.testing.assert_close(text.tokens[mask], reference[mask], rtol=1e-5, atol=1e-5)
    assert torch.all(text.tokens[~mask] == 0)
    (reference[mask] ** 2).sum().backward()
    for name, p in encoder.bert.named_parameters():
        torch.testing.assert_close(ours[name], p.grad, rtol=1e-4, atol=1e-4, msg=name)


def test_bert_mean_pooling_is_the_mean_of_the_real_tokens():
    model = build_model(small_config(text_encoder={"type": "bert", "num_layers": 2, "pooling": "mean"})).eval()
    commands = ["stop next to the red car", "park behind the white truck on the right side of the road"]
    with torch.no_grad():
        text = model.text_encoder.encode(commands)
        alone = model.text_encoder.encode(commands[:1])
    n = int(text.mask[0].sum())
    torch.testing.assert_close(text.pooled[0], text.tokens[0, :n].mean(0))  # [CLS] and [SEP] count, padding not
    torch.testing.assert_close(alone.pooled[0], text.pooled[0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="model.text_encoder.pooling"):
        build_model(small_config(text_encoder={"type": "bert", "num_layers": 2, "pooling": "max"}))


# ------------------------------------------------------------------------------------------------- loss


def test_masked_softmax_loss_equals_hand_computation():
    logits = torch.tensor([[0.5, -1.0, 2.0, 0.0, 1.5, -0.5]])
    mask = torch.tensor([[True, False, True, False, True, True]])
    target = torch.tensor([4])
    kept = [0.5, 2.0, 1.5, -0.5]
    expected = -math.log(math.exp(1.5) / sum(math.exp(h) for h in kept))
    assert masked_softmax_nll(logits, mask, target).item() == pytest.approx(expected, rel=1e-6)


def test_grounding_loss_equals_hand_computation():
    # 2 x 3 grid of 1 m cells from (0, 0); GT centre (2.25, 1.5) -> cell row 1, col 2, index 5
    coder = CenterGridCoder([0, 0, -3, 3, 2, 3], [1.0, 1.0])
    gt = torch.tensor([[2.25, 1.5, -0.5, 2.0, 4.0, 1.5, 0.3]])
    heat = torch.tensor([0.1, 0.2, -0.3, 0.4, 0.0, 1.0]).view(1, 1, 2, 3)
    maps = {"heatmap": heat, "offset": torch.zeros(1, 2, 2, 3), "z": torch.zeros(1, 1, 2, 3),
            "size": torch.zeros(1, 3, 2, 3), "rot": torch.zeros(1, 2, 2, 3)}
    maps["offset"][0, :, 1, 2] = torch.tensor([0.2, 0.6])
    maps["z"][0, 0, 1, 2] = -0.3
    maps["size"][0, :, 1, 2] = torch.tensor([0.5, 1.5, 0.5])
    maps["rot"][0, :, 1, 2] = torch.tensor([0.25, 0.9])
    loss = GroundingLoss(gamma=0.4, reg_weight=0.25).eval()(maps, gt, coder)  # eval: all locations kept
    conf = -(1.0 - math.log(sum(math.exp(h) for h in [0.1, 0.2, -0.3, 0.4, 0.0, 1.0])))
    reg = (abs(0.2 - 0.25) + abs(0.6 - 0.5) + abs(-0.3 + 0.5) + abs(0.5 - math.log(2)) + abs(1.5 - math.log(4))
           + abs(0.5 - math.log(1.5)) + abs(0.25 - math.sin(0.3)) + abs(0.9 - math.cos(0.3)))
    assert loss["loss_conf"].item() == pytest.approx(conf, rel=1e-5)
    assert loss["loss_reg"].item() == pytest.approx(reg, rel=1e-5)
    assert loss["loss"].item() == pytest.approx(conf + 0.25 * reg, rel=1e-5)
    assert loss["num_skipped"].item() == 0


def test_soft_target_is_one_hot_in_the_limit_and_rewards_the_gt_cells_neighbours():
    coder = CenterGridCoder([-10, 0, -3, 10, 20, 3], [1.0, 1.0])
    gt = torch.tensor([[1.3, 5.6, 0, 2, 4, 1.5, 0.3], [-4.2, 12.1, 0, 2, 4, 1.5, -1.0]])
    torch.manual_seed(0)
    maps = {"heatmap": torch.randn(2, 1, 20, 20), **{k: torch.rand(2, c, 20, 20) for k, c in
                                                    {"offset": 2, "z": 1, "size": 3, "rot": 2}.items()}}
    one_hot, sharp, soft = (GroundingLoss(gamma=1.0, target_sigma=s).train() for s in (0.0, 0.05, 1.0))
    torch.testing.assert_close(sharp(maps, gt, coder)["loss_conf"], one_hot(maps, gt, coder)["loss_conf"])
    targets = coder.encode(gt, (20, 20))
    weights = gaussian_cell_target(targets["index"], targets["offset"], (20, 20), 1.0)
    assert weights.argmax(1).tolist() == targets["index"].tolist() and weights.max() <= 1.0
    neighbour = maps["heatmap"].clone()
    row, col = divmod(int(targets["index"][0]), 20)
    neighbour[0, 0, row, col + 1] += 3.0  # more confidence one cell beside the GT centre, on the same object
    raised = {**maps, "heatmap": neighbour}
    assert soft(raised, gt, coder)["loss_conf"] < soft(maps, gt, coder)["loss_conf"]
    assert one_hot(raised, gt, coder)["loss_conf"] > one_hot(maps, gt, coder)["loss_conf"]
    with pytest.raises(ValueError, match="target_sigma"):
        GroundingLoss(target_sigma=-1.0)


def test_regression_window_trains_the_gt_cells_neighbours_with_the_offset_seen_from_each():
    # 2 x 3 grid of 1 m cells from (0, 0); GT centre (2.25, 1.5) -> cell row 1, col 2 (a corner of the grid)
    coder = CenterGridCoder([0, 0, -3, 3, 2, 3], [1.0, 1.0])
    gt = torch.tensor([[2.25, 1.5, -0.5, 2.0, 4.0, 1.5, 0.3]])
    targets = coder.encode(gt, (2, 3))
    exact = {"heatmap": torch.zeros(1, 1, 2, 3), "z": torch.full((1, 1, 2, 3), -0.5),
             "size": torch.log(torch.tensor([2.0, 4.0, 1.5])).view(1, 3, 1, 1).expand(1, 3, 2, 3),
             "rot": torch.tensor([math.sin(0.3), math.cos(0.3)]).view(1, 2, 1, 1).expand(1, 2, 2, 3)}
    cols, rows = torch.meshgrid(torch.arange(3.0), torch.arange(2.0), indexing="xy")
    exact["offset"] = torch.stack([2.25 - cols, 1.5 - rows])[None]  # the centre seen from every cell, in cells
    windowed = GroundingLoss(reg_radius=1).eval()
    assert windowed(exact, gt, coder)["loss_reg"].item() == pytest.approx(0.0, abs=1e-6)
    wrong_neighbour = {**exact, "z": exact["z"].clone()}
    wrong_neighbour["z"][0, 0, 1, 1] += 1.0  # the cell left of the GT cell
    assert GroundingLoss(reg_radius=0).eval()(wrong_neighbour, gt, coder)["loss_reg"].item() == pytest.approx(0, abs=1e-6)
    # weight exp(-(d^2 - d0^2) / 2): the GT centre (x 2.25) lies 0.25 cells from the GT cell's centre (2.5) and 0.75
    # from its left neighbour's (1.5)
    expected = math.exp(-(0.75 ** 2 - 0.25 ** 2) / 2)
    assert windowed(wrong_neighbour, gt, coder)["loss_reg"].item() == pytest.approx(expected, rel=1e-5)
    cells, weights, _ = regression_window(targets["index"], targets["offset"], (2, 3), 1)
    assert weights[0].tolist().count(0.0) == 5 and weights[0, 4].item() == pytest.approx(1.0)  # 5 outside the grid
    with pytest.raises(ValueError, match="reg_radius"):
        GroundingLoss(reg_radius=-1)


def test_location_mask_keeps_target_and_about_gamma_of_the_rest():
    generator = torch.Generator().manual_seed(0)
    target = torch.tensor([3, 99_999, 512])
    mask = sample_location_mask(100_000, target, 0.4, generator)
    assert mask[torch.arange(3), target].all()
    rest = mask.clone()
    rest[torch.arange(3), target] = False
    assert rest.float().mean().item() == pytest.approx(0.4, abs=0.005)
    tiny = sample_location_mask(100_000, target, 1e-9, generator)
    assert tiny[torch.arange(3), target].all() and tiny.sum() == 3


def test_gt_outside_grid_is_skipped_and_counted():
    torch.manual_seed(0)
    model = build_model(small_config()).train()
    rng = np.random.default_rng(3)
    batch = {"points": [random_cloud(rng, 800) for _ in range(3)], "commands": ["the car", "the bus", "the cone"],
             "gt_boxes": torch.tensor([[1.0, 2, -1, 2, 4, 1.5, 0], [40.0, 0, -1, 2, 4, 1.5, 0],
                                       [0.0, -30, -1, 2, 4, 1.5, 0]])}
    losses = model.loss(model(batch), batch)
    assert losses["num_skipped"].item() == 2 and torch.isfinite(losses["loss"])
    batch["gt_boxes"][0, 0] = 99.0
    losses = model.loss(model(batch), batch)
    assert losses["num_skipped"].item() == 3 and losses["loss"].item() == 0.0
    losses["loss"].backward()  # connected graph, no crash


# ---------------------------------------------------------------------------------------------- decoding


class FixedHead(nn.Module):
    """Stands in for the grounding head: returns hand-set maps (whatever the features)."""

    def __init__(self, maps):
        super().__init__()
        self.maps = maps

    def forward(self, x):
        return {k: v.clone() for k, v in self.maps.items()}


def test_predict_decodes_hand_set_head_outputs_exactly():
    model = build_model(small_config()).eval()
    grid = (48, 48)
    gt = torch.tensor([[3.3, -7.85, -0.9, 1.9, 4.6, 1.7, 2.9], [-11.2, 11.6, 0.4, 0.6, 0.8, 1.8, -3.0]])
    targets = model.coder.encode(gt, grid)
    assert targets["valid"].all()
    maps = {"heatmap": torch.randn(2, 1, *grid), **{k: torch.randn(2, c, *grid) for k, c in
                                                    [("offset", 2), ("z", 1), ("size", 3), ("rot", 2)]}}
    for b in range(2):
        row, col = divmod(int(targets["index"][b]), grid[1])
        maps["heatmap"][b, 0, row, col] = 20.0
        for name in ("offset", "z", "size", "rot"):
            maps[name][b, :, row, col] = targets[name][b]
    model.head = FixedHead(maps)
    rng = np.random.default_rng(4)
    out = model.predict({"points": [random_cloud(rng, 300), random_cloud(rng, 300)], "commands": ["a", "b"]})
    expected = gt.clone()
    expected[:, 6] = normalize_angle(gt[:, 6])
    torch.testing.assert_close(out["boxes"], expected, rtol=1e-5, atol=1e-5)
    probs = torch.softmax(maps["heatmap"].flatten(1), 1)
    torch.testing.assert_close(out["scores"], probs.max(1).values)
    assert ((out["scores"] >= 0) & (out["scores"] <= 1)).all()
    cell_x = (-11.2 + 12) / 0.5
    assert targets["offset"][1, 0].item() == pytest.approx(cell_x - math.floor(cell_x), abs=1e-5)


# -------------------------------------------------------------------------------------------------- WSA


def test_window_attention_masks_padding_and_keeps_windows_apart():
    torch.manual_seed(0)
    attn = WindowAttention(8, 2, 4).eval()
    x = torch.randn(1, 5, 5, 8)  # padded to 8 x 8: the corner window (4, 4) holds one real cell
    out = attn(x)
    single = attn.proj(attn.qkv(x[0, 4, 4])[16:])  # softmax over one key: output = proj(v)
    torch.testing.assert_close(out[0, 4, 4], single, rtol=1e-5, atol=1e-6)
    y = x.clone()
    y[0, 0, 0] += 1.0  # window (0, 0) only
    changed = (attn(y) - out).abs().sum(-1)[0] > 1e-6
    assert changed[:4, :4].all() and not changed[4:, :].any() and not changed[:, 4:].any()


@pytest.mark.parametrize("conv", ["depthwise", "full"])
def test_mix_ffn_weight_has_its_gradients_layout_and_saves(conv, tmp_path):
    """The conv runs on channels-last memory; a weight in another layout than its gradient makes DDP's reducer copy
    (and warn) at every step. The weight still saves and loads."""
    torch.manual_seed(0)
    cfg = small_config(wsa={"num_heads": 2, "window_size": 3, "mlp_conv": conv})
    model = build_model(cfg)
    convs = [m.mlp.conv for m in model.wsa.blocks]
    for block in model.wsa.blocks:
        block(torch.randn(2, 5, 4, block.norm1.normalized_shape[0])).sum().backward()
    assert all(c.weight.grad is not None and c.weight.grad.stride() == c.weight.stride() for c in convs)
    loaded = load_model(save_model(model, cfg, tmp_path / "ckpt"))
    for name, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0, atol=0)


# ------------------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("encoders", [("pillars", "gru"), ("voxelnet", "bert")])
def test_gradients_reach_every_parameter(encoders):
    point_kind, text_kind = encoders
    torch.manual_seed(0)
    cfg = small_config(
        point_encoder=PILLARS if point_kind == "pillars" else VOXELNET,
        text_encoder={"type": "gru", "embed_dim": 32, "hidden_size": 32} if text_kind == "gru" else
        {"type": "bert", "num_layers": 2},
        bev_backbone={"layer_nums": [1], "layer_strides": [1], "num_filters": [32], "upsample_strides": [1],
                      "num_upsample_filters": [32]} if point_kind == "voxelnet" else SMALL_MODEL["bev_backbone"],
        wsa={"num_heads": 2, "window_size": 3})
    model = build_model(cfg).train()
    rng = np.random.default_rng(5)
    lim = 7.0 if point_kind == "voxelnet" else 11.0
    gt = torch.tensor([[1.0, 2, -1, 2, 4, 1.5, 0.3], [-5, 3, -1, 2, 4, 1.5, -1], [4, -6, 0, 0.6, 0.7, 1.8, 2]])
    gt[:, :2] = gt[:, :2].clamp(-lim, lim)
    batch = {"points": [random_cloud(rng, 2000, -lim, lim) for _ in range(3)],
             "commands": ["the car", "park behind the truck", "the man"], "gt_boxes": gt}
    model.loss(model(batch), batch)["loss"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert no_grad == []
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_word_attention_starts_as_the_product_and_reads_only_real_tokens():
    """model.fusion.word_attention: at init (zero value projection) the paper's product; once the values move,
    the gate differs per cell, and padding tokens change nothing."""
    torch.manual_seed(0)
    model = build_model(small_config(fusion={"channels": 32, "word_attention": 8})).train()
    fusion = model.fusion
    bev = torch.rand(2, 32, 6, 5)
    text = model.text_encoder.encode(["the car on the left", "park behind the big truck please"])
    product = fusion.text_proj(text.pooled)[:, :, None, None] * bev
    torch.testing.assert_close(fusion.modulate(bev, text.pooled, text.tokens, text.mask), product)
    fusion.modulate(bev, text.pooled, text.tokens, text.mask).square().sum().backward()
    assert fusion.word_value.weight.grad.abs().sum() > 0
    with torch.no_grad():
        fusion.word_value.weight.normal_()
    out = fusion.modulate(bev, text.pooled, text.tokens, text.mask)
    gate = out / bev
    assert not torch.allclose(gate[0, :, 0, 0], gate[0, :, 3, 2])  # a per-cell gate, not one vector
    padded_tokens = torch.cat([text.tokens, torch.randn(2, 3, text.tokens.shape[2]) * 100], dim=1)
    padded_mask = torch.cat([text.mask, torch.zeros(2, 3, dtype=torch.bool)], dim=1)
    torch.testing.assert_close(fusion.modulate(bev, text.pooled, padded_tokens, padded_mask), out)
    with pytest.raises(ValueError, match="token features"):
        fusion.modulate(bev, text.pooled)
    with pytest.raises(ValueError, match="word_attention"):
        build_model(small_config(fusion={"channels": 32, "word_attention": -1}))


# ---------------------------------------------------------------------------------------------- learning

SIM_RANGE = [-14.4, 0.0, -5.0, 14.4, 43.2, 3.0]  # front of the ego, where the simulator's referred objects are


def two_commands_per_keyframe(dataset, keyframes=4):
    """8 samples: from each of 4 keyframes, two commands that refer to different objects (> 3 m apart),
    so the point clouds repeat and only the language tells the targets apart."""
    by_keyframe = {}
    for i in range(len(dataset)):
        sample = dataset[i]
        x, y = sample.box[:2]
        if SIM_RANGE[0] + 1 < x < SIM_RANGE[3] - 1 and SIM_RANGE[1] + 1 < y < SIM_RANGE[4] - 1:
            by_keyframe.setdefault(sample.sample_token, []).append(sample)
    chosen = []
    for token in sorted(by_keyframe):
        first, *others = by_keyframe[token]
        second = next((s for s in others if np.hypot(*(s.box[:2] - first.box[:2])) > 3.0), None)
        if second is not None:
            chosen += [first, second]
        if len(chosen) == 2 * keyframes:
            return chosen
    raise AssertionError(f"the simulated train split has only {len(chosen) // 2} keyframes with two distinct "
                         f"referred objects inside {SIM_RANGE}")


def test_overfits_eight_sim_samples_and_language_picks_the_object(sim_dataroot):
    from models.inputs import collate
    from training.data.nuscenes import Talk2CarDataset

    torch.manual_seed(0)
    dataset = Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "train_commands.json")
    batch = collate(two_commands_per_keyframe(dataset))
    model = build_model(small_config(point_encoder={"type": "pillars", "point_cloud_range": SIM_RANGE,
                                                    "voxel_size": [0.6, 0.6, 8.0], "num_filters": [32]}))
    max_steps = 300
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=3e-3, total_steps=max_steps, pct_start=0.2)
    iou = torch.zeros(8)
    for step in range(1, max_steps + 1):
        model.train()
        losses = model.loss(model(batch), batch)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        scheduler.step()
        if step % 25 == 0:
            model.eval()
            predicted = model.predict(batch)["boxes"]
            iou = bev_iou_paired(predicted, batch["gt_boxes"])
            if iou.mean() > 0.8:
                break
    assert iou.mean() > 0.7, f"mean BEV IoU {iou.mean():.3f} after {step} steps: {iou.numpy().round(2)}"
    # the two commands of a keyframe share the point cloud: each must land on its own object, not the other's
    swapped = bev_iou_paired(predicted, batch["gt_boxes"].view(-1, 2, 7).flip(1).reshape(-1, 7))
    assert (iou > swapped).all(), f"own {iou.numpy().round(2)} vs other command's object {swapped.numpy().round(2)}"


def test_bev_coordinates_are_the_cell_centres_of_the_head_grid():
    """fusion.bev_coords: the appended channels are each cell's LiDAR-frame x, y and range, on the same grid
    as the head's decoding, so a constant scene still gets position-dependent fused features."""
    from models.fusion import COORD_SCALE_M, TextBEVFusion, bev_coordinates
    from models.heads import CenterGridCoder

    coder = CenterGridCoder([-20.0, 0.0, -5.0, 20.0, 60.0, 3.0], [1.0, 0.5])
    coords = bev_coordinates(coder.origin, coder.cell_size, (120, 40)) * COORD_SCALE_M
    xy = torch.tensor([[-19.7, 0.2], [3.3, 17.8], [19.9, 59.9]])
    boxes = torch.cat([xy, torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0]).expand(3, 5)], dim=1)
    index = coder.encode(boxes, (120, 40))["index"]  # the cell the loss puts each GT box in
    at = coords.flatten(1)[:, index].T
    assert torch.all((at[:, 0] - xy[:, 0]).abs() <= 0.5) and torch.all((at[:, 1] - xy[:, 1]).abs() <= 0.25)
    assert torch.allclose(at[:, 2], torch.hypot(at[:, 0], at[:, 1]))

    fusion = TextBEVFusion([4], 8, channels=16, bev_coords=True, grid=(coder.origin, coder.cell_size)).eval()
    fused = fusion([torch.ones(1, 4, 120, 40)], torch.ones(1, 8))
    assert fused[0, :, 0, 0].ne(fused[0, :, 119, 39]).any()
    plain = TextBEVFusion([4], 8, channels=16).eval()
    flat = plain([torch.ones(1, 4, 120, 40)], torch.ones(1, 8))
    assert torch.equal(flat[0, :, 0, 0], flat[0, :, 119, 39])
    with pytest.raises(ValueError, match="bev_coords needs the BEV grid"):
        TextBEVFusion([4], 8, bev_coords=True)


