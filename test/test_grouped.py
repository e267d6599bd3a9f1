"""Grouped batches (several commands per cloud: models.inputs.collate_grouped, training.data.grouped) and MSSG's
auxiliary detection (models.detector.AuxDetection)."""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from models.inputs import GroundingSample, collate, collate_grouped
from training.checkpoint import build_model
from training.data.grouped import grouped_epoch_batches, load_group



@pytest.fixture(autouse=True)
def one_thread():
    """One thread in every test here: with 2 threads, the backward of the tiny image branch below (ResNet width
    0.125) aborts inside torch 2.13 ("double free or corruption"), on the old layout too; other test modules set
    the thread count at import, so it is set per test."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)

K = np.array([[120.0, 0.0, 80.0], [0.0, 120.0, 48.0], [0.0, 0.0, 1.0]])
L2C = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])  # x right, y forward -> camera
MODEL = {"type": "mssg",
         "point_encoder": {"type": "pillars", "point_cloud_range": [-8, 0, -3, 8, 16, 2], "voxel_size": [0.5, 0.5, 5],
                           "num_filters": [16]},
         "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [16, 32],
                          "upsample_strides": [1, 2], "num_upsample_filters": [16, 16]},
         "text_encoder": {"type": "gru", "embed_dim": 32, "hidden_size": 32},
         "fusion": {"channels": 32, "bev_coords": True},
         "wsa": {"num_blocks": 1, "num_heads": 2, "window_size": 8}, "head": {"head_channels": 16},
         "loss": {"gamma": 0.4, "reg_weight": 0.25}}
IMAGE = {"image_encoder": {"depth": 18, "width": 0.125, "num_stages": 2, "input_scale": 0.5, "out_channels": 8},
         "image_lifting": {"heights": [-1.2, -0.4, 0.4], "rgb": True}}


def config(image=False, aux=None) -> dict:
    model = copy.deepcopy(MODEL)
    if image:
        model.update(copy.deepcopy(IMAGE))
    if aux is not None:
        model["aux_detection"] = aux
    return {"model": model}


def clouds(seed=0, n=3, image=False):
    """n keyframes, 2-3 commands each (different text and boxes, the same points / image / aug)."""
    rng = np.random.default_rng(seed)
    words = ["the red car on the left", "the truck", "that pedestrian near us", "the far bus", "a cone", "the van"]
    groups = []
    for c in range(n):
        xyz = rng.uniform([-8, 0, -3], [8, 16, 2], (600, 3))
        points = np.concatenate([xyz, rng.uniform(0, 255, (600, 1)), rng.integers(0, 32, (600, 1))], 1)
        aug = np.eye(4)
        aug[:3, 3] = rng.normal(0, 0.3, 3)
        objects = rng.uniform([-6, 2, -1, 1, 2, 1, -3], [6, 14, 0, 2, 5, 2, 3], (4, 7)).astype(np.float32)
        pixels = rng.integers(0, 255, (96, 160, 3), dtype=np.uint8) if image else None
        base = GroundingSample(command_token=f"k{c}c0", command=words[c], points=points, box=objects[0],
                               category="car", image=pixels, cam_intrinsic=K, lidar2cam=L2C, aug=aug,
                               all_boxes=objects, all_labels=rng.integers(0, 10, 4))
        group = [base] + [replace(base, command_token=f"k{c}c{j}", command=words[(c + 2 * j) % len(words)],
                                  box=objects[j]) for j in range(1, 2 + c % 2)]
        groups.append(group)
    return groups


@pytest.mark.parametrize("image", [False, True])
def test_grouped_batch_gives_the_per_command_outputs_in_eval_mode(image):
    torch.manual_seed(0)
    model = build_model(config(image=image, aux={"weight": 1.0})).eval()
    groups = clouds(image=image)
    grouped = collate_grouped(groups)
    flat = collate([s for g in groups for s in g])  # today's format: the cloud repeated per command
    assert len(grouped["points"]) == 3 and len(grouped["commands"]) == len(flat["commands"]) == 7
    assert grouped["cloud_index"].tolist() == [0, 0, 1, 1, 1, 2, 2]
    if image:
        assert grouped["images"].shape[0] == 3 and grouped["aug"].shape == (3, 4, 4)
    torch.testing.assert_close(grouped["gt_boxes"], flat["gt_boxes"])
    out_g, out_f = model(grouped), model(flat)
    assert set(out_g) == set(out_f) and not any(k.startswith("det_") for k in out_g)  # eval: no aux maps
    for key in out_f:
        torch.testing.assert_close(out_g[key], out_f[key], rtol=1e-4, atol=1e-5)
    pred_g, pred_f = model.predict(grouped), model.predict(flat)
    torch.testing.assert_close(pred_g["boxes"], pred_f["boxes"], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("late", [False, True])
@pytest.mark.parametrize("keyframes", [1, 3])
def test_grouped_train_loss_and_gradients_match_per_command_with_dense_softmax(late, keyframes):
    """The gather of per-cloud maps to commands (models.inputs.per_command: a broadcast view for one keyframe, as
    the main job trains, an index_select for several) must sum each cloud's gradient over its commands: the
    grouped batch's parameter gradients equal those of the cloud repeated per command."""
    torch.manual_seed(0)
    cfg = config()
    cfg["model"]["loss"]["gamma"] = 1.0  # no random mask, so both losses are deterministic
    cfg["model"]["fusion"].update(late=late, word_attention=8 if late else 0)
    model = build_model(cfg).eval()  # eval: BatchNorm statistics do not depend on the batch layout
    groups = clouds(n=keyframes)
    grouped, flat = collate_grouped(groups), collate([s for g in groups for s in g])
    grads = []
    for batch in (grouped, flat):
        model.zero_grad(set_to_none=True)
        loss = model.loss(model(batch), batch)
        loss["loss"].backward()
        grads.append((loss["loss"].detach(), {n: p.grad.clone() for n, p in model.named_parameters()
                                              if p.grad is not None}))
    (lg, gg), (lf, gf) = grads
    torch.testing.assert_close(lg, lf, rtol=1e-4, atol=1e-5)
    assert set(gg) == set(gf) and any(n.startswith("point_encoder") for n in gg)
    for name in gf:
        torch.testing.assert_close(gg[name], gf[name], rtol=1e-3, atol=1e-5, msg=name)


def test_aux_detection_loss_is_present_finite_and_trains_its_head():
    torch.manual_seed(0)
    model = build_model(config(image=True, aux={"weight": 0.5})).train()
    batch = collate_grouped(clouds(image=True))
    outputs = model(batch)
    assert outputs["det_heatmap"].shape[:2] == (3, 10)  # one per cloud, 10 classes
    losses = model.loss(outputs, batch)
    for key in ("aux_loss", "aux_loss_heatmap", "aux_loss_reg", "loss_conf"):
        assert key in losses and torch.isfinite(losses[key]), key
    assert losses["aux_num_objects"] > 0
    plain = model.criterion({k: v for k, v in outputs.items() if not k.startswith("det_")}, batch["gt_boxes"],
                            model.coder)
    assert not torch.allclose(plain["loss"], losses["loss"])  # the aux term is in the total
    losses["loss"].backward()
    grads = [p.grad for p in model.aux_detection.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    # a checkpointable model: predict ignores the head
    model.eval()
    assert model.predict(batch)["boxes"].shape == (7, 7)


def test_aux_detection_needs_all_boxes_and_rejects_unknown_keys():
    model = build_model(config(aux={"weight": 1.0})).train()
    batch = collate_grouped(clouds())
    batch.pop("all_boxes"), batch.pop("all_labels")
    with pytest.raises(KeyError, match="all_boxes"):
        model.loss(model(batch), batch)
    with pytest.raises(ValueError, match=r"model.aux_detection: got an unexpected keyword argument 'wieght'"):
        build_model(config(aux={"wieght": 1.0}))


def test_cloud_index_is_checked():
    model = build_model(config()).eval()
    batch = collate_grouped(clouds())
    batch["cloud_index"] = batch["cloud_index"][:-1]
    with pytest.raises(ValueError, match="cloud_index"):
        model(batch)
    batch = collate_grouped(clouds())
    batch["cloud_index"][0] = 5
    with pytest.raises(ValueError, match="cloud_index"):
        model(batch)


def test_grouped_epoch_batches_cover_keyframes_and_cap_commands():
    groups = [[0, 1, 2], [3, 4], [5], [6, 7, 8, 9], [10, 11]]
    steps = grouped_epoch_batches(groups, 2, epoch=0, seed=0)
    assert len(steps) == 2 and all(len(s) == 2 for s in steps)
    seen = [tuple(g) for s in steps for g in s]
    assert len(set(seen)) == 4 and set(seen) <= {tuple(g) for g in groups}
    assert steps == grouped_epoch_batches(groups, 2, epoch=0, seed=0)  # deterministic (resume)
    capped = grouped_epoch_batches(groups, 5, epoch=0, seed=0, max_commands=4)
    assert sum(len(g) for g in capped[0]) == 4
    by_cloud = {i: k for k, g in enumerate(groups) for i in g}
    for g in capped[0]:  # each kept group still holds commands of one keyframe
        assert len({by_cloud[i] for i in g}) == 1


def test_grouped_epoch_batches_shard_one_global_step_over_ranks():
    groups = [[i] for i in range(9)]
    global_steps = grouped_epoch_batches(groups, 4, epoch=3, seed=1)  # 2 steps of 4 keyframes, one left over
    shards = [grouped_epoch_batches(groups, 2, epoch=3, seed=1, rank=r, world=2) for r in (0, 1)]
    assert [len(s) for s in shards] == [2, 2] and all(len(step) == 2 for s in shards for step in s)
    for k, step in enumerate(global_steps):  # disjoint shards that together are the one-process step
        assert sorted(shards[0][k] + shards[1][k]) == sorted(step)
        assert not set(map(tuple, shards[0][k])) & set(map(tuple, shards[1][k]))
    capped = [grouped_epoch_batches([[0, 1, 2], [3], [4, 5]], 1, 0, 0, max_commands=1, rank=r, world=2)
              for r in (0, 1)]
    assert capped == [[], []], "a capped step left with one group for two ranks is dropped on both"
    with pytest.raises(ValueError, match="rank 2"):
        grouped_epoch_batches(groups, 2, 0, 0, rank=2, world=2)


def test_the_ranks_of_a_step_get_keyframes_of_about_as_many_commands():
    """Each rank waits at the gradient all-reduce for the one with the most commands: a step's keyframes have
    about the same number of commands (6 to 11 per keyframe, as in the main job's data), every epoch a new
    order, every keyframe of a full step used once."""
    rng = np.random.default_rng(0)
    groups, start = [], 0
    for n in rng.integers(6, 12, 301):
        groups.append(list(range(start, start + n)))
        start += n
    for epoch in (0, 1):
        shards = [grouped_epoch_batches(groups, 1, epoch, seed=0, rank=r, world=2) for r in (0, 1)]
        assert len(shards[0]) == len(shards[1]) == 150
        gaps = [abs(len(a[0]) - len(b[0])) for a, b in zip(*shards)]
        assert np.mean(gaps) < 0.5 and max(gaps) <= 2  # random pairs: 1.9 on average
        used = [i for shard in shards for step in shard for g in step for i in g]
        assert len(used) == len(set(used)) and len({tuple(step[0]) for s in shards for step in s}) == 300
    first, second = [grouped_epoch_batches(groups, 1, e, seed=0, rank=0, world=2) for e in (0, 1)]
    assert first != second
    sizes = [len(step[0]) for step in first]
    assert sizes != sorted(sizes)  # the steps are shuffled, not run from the fewest commands to the most


def test_load_group_moves_every_box_with_the_clouds_augmentation(sim_dataroot):
    from training.data.builder import build_dataset
    from training.data.grouped import keyframe_groups

    cfg = {"data": {"dataroot": str(sim_dataroot), "augment": {"scale_range": [0.9, 1.1],
                                                               "translate_std": [1.0, 1.0, 0.2]}},
           "train": {"seed": 3}}
    dataset = build_dataset(cfg, "train", augment=True)
    group = max(keyframe_groups(dataset), key=len)
    assert len(group) >= 2
    samples = load_group(dataset, group)
    aug = samples[0].aug
    assert not np.allclose(aug, np.eye(4))
    plain = build_dataset({"data": {"dataroot": str(sim_dataroot)}}, "train", augment=False)
    for i, s in zip(group, samples):
        assert s.points is samples[0].points and s.command == dataset.commands[i].command
        raw = plain[i].box.astype(np.float64)
        centre = aug[:3, :3] @ raw[:3] + aug[:3, 3]
        np.testing.assert_allclose(s.box[:3], centre, atol=1e-4)
        scale = np.cbrt(np.linalg.det(aug[:3, :3]))
        np.testing.assert_allclose(s.box[3:6], raw[3:6] * scale, rtol=1e-5)
    batch = collate_grouped([samples])
    assert len(batch["points"]) == 1 and batch["cloud_index"].tolist() == [0] * len(group)
    # a left/right mirror rewrites the side words of every command of the cloud, not only the first
    from training.data.augment import mirror_sides

    cfg["data"]["augment"]["flip_x_prob"] = 1.0
    mirrored = load_group(build_dataset(cfg, "train", augment=True), group)
    assert [s.command for s in mirrored] == [mirror_sides(dataset.commands[i].command) for i in group]


def test_gbd_grouped_batch_gives_the_per_command_outputs():
    from test_gbd import gbd_config

    torch.manual_seed(0)
    model = build_model(gbd_config()).eval()
    groups = clouds()
    grouped, flat = collate_grouped(groups), collate([s for g in groups for s in g])
    out_g, out_f = model(grouped), model(flat)
    for key in ("logits", "proposals", "valid"):
        torch.testing.assert_close(out_g[key], out_f[key], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.predict(grouped)["boxes"], model.predict(flat)["boxes"])


@pytest.mark.parametrize("word_attention", [0, 8])
def test_late_fusion_grouped_batch_gives_the_per_command_outputs(word_attention):
    """model.fusion.late: WSA before the text product, once per cloud; grouped == per command still (also with
    the cells' attention over the tokens, whose padding differs between the two layouts)."""
    torch.manual_seed(0)
    cfg = config(image=True)
    cfg["model"]["fusion"].update(late=True, word_attention=word_attention)
    model = build_model(cfg).eval()
    if word_attention:
        with torch.no_grad():
            model.fusion.word_value.weight.normal_()  # (zero at init: the read would vanish)
    groups = clouds(image=True)
    grouped, flat = collate_grouped(groups), collate([s for g in groups for s in g])
    out_g, out_f = model(grouped), model(flat)
    for key in ("heatmap", "offset", "size"):
        torch.testing.assert_close(out_g[key], out_f[key], rtol=1e-4, atol=1e-5)
    model.train()
    losses = model.loss(model(grouped), grouped)
    losses["loss"].backward()
    assert model.fusion.text_proj.weight.grad.abs().sum() > 0 and torch.isfinite(losses["loss"])
