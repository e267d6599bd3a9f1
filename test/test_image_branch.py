"""MSSG + Img: the ResNet image encoder, the pseudo-cube lifting into the point BEV grid (against hand
projections with training.data.nuscenes's own projection code), inverse augmentation, token fusion,
checkpoints with an image branch, gradients/learning, the grounder core feeding images, and attribute
grounding (models.attributes: weak colour labels from the command, the cell score, learning)."""
from __future__ import annotations

import copy
from dataclasses import replace
import json
import logging
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.attributes import AttributeGrounding, AttributeVocabulary
from models.checkpoint import load_model
from models.image_encoder import RESNET_DEPTHS, ResNetImageEncoder, resnet_config
from models.image_lifting import ImageBEVBranch, PseudoCubeLifting
from models.inputs import GroundingSample, collate, front_camera_mask, paint_points, project_to_image
from training.checkpoint import build_model, save_model
from training.data.augment import GlobalScaleTranslate

torch.set_num_threads(2)

# A 1/10-scale nuScenes CAM_FRONT: 160x90 pixels, camera ~1.5 m ahead of the LiDAR, slightly yawed.
WIDTH, HEIGHT = 160, 90
K = np.array([[126.6, 0.0, 80.0], [0.0, 126.6, 45.0], [0.0, 0.0, 1.0]])


def lidar_to_camera(yaw=0.03, translation=(0.02, -0.3, -1.5)) -> np.ndarray:
    """LiDAR (x right, y forward, z up) -> camera (x right, y down, z forward)."""
    c, s = math.cos(yaw), math.sin(yaw)
    axes = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    m = np.eye(4)
    m[:3, :3] = axes @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = translation
    return m


def projection(lidar2cam, intrinsic=K, aug=None) -> torch.Tensor:
    return ImageBEVBranch.projection(torch.tensor(intrinsic)[None], torch.tensor(lidar2cam)[None],
                                     None if aug is None else torch.tensor(aug)[None])


def oracle_pixels(lifting: PseudoCubeLifting, grid, lidar2cam):
    """Every pseudo point projected with models.inputs.project_to_image: uv (H, W, Z, 2), depth (H, W, Z)."""
    cube = lifting.cube(grid).double().numpy()
    uv, depth = project_to_image(cube.reshape(-1, 3), lidar2cam, K)
    return uv.reshape(*cube.shape[:3], 2), depth.reshape(cube.shape[:3])


# ----------------------------------------------------------------------------------------- encoder


@pytest.mark.parametrize("depth", sorted(RESNET_DEPTHS))
def test_resnet_config_has_the_torchvision_depth(depth):
    """Depth = the convs on the main path + the classifier: count them in the built ResNetModel."""
    from transformers import ResNetModel

    config = resnet_config(depth, width=0.0625)
    resnet = ResNetModel(config)
    main_path = [n for n, m in resnet.named_modules() if isinstance(m, torch.nn.Conv2d) and "shortcut" not in n]
    assert len(main_path) + 1 == depth
    assert config.layer_type == ("basic" if depth < 50 else "bottleneck")


@pytest.mark.parametrize("depth,num_stages", [(18, 2), (50, 3)])
def test_encoder_shapes_and_stride(depth, num_stages):
    torch.manual_seed(0)
    encoder = ResNetImageEncoder(depth=depth, width=0.125, num_stages=num_stages, input_scale=0.5, out_channels=8)
    out = encoder(torch.rand(2, 3, HEIGHT, WIDTH))
    size = [HEIGHT // 2, WIDTH // 2]  # 45 x 80 after the resize
    for _ in range(int(math.log2(encoder.stride))):  # every stride-2 op (stem conv, max-pool, stages) rounds up
        size = [math.ceil(s / 2) for s in size]
    assert encoder.stride == 4 * 2 ** (num_stages - 1)
    assert out.shape == (2, 8, *size)
    assert encoder.resnet_config.hidden_sizes[-1] == (64 if depth == 18 else 256) * 2 ** (num_stages - 1) // 8
    # Feature pixel j is centred on resized pixel j * stride, i.e. original pixel (j * stride + 0.5) / 0.5 - 0.5.
    kf = encoder.feature_intrinsics(torch.tensor(K, dtype=torch.float32)[None], (HEIGHT, WIDTH))[0]
    j, i = 3.0, 2.0
    u, v = (j * encoder.stride + 0.5) / 0.5 - 0.5, (i * encoder.stride + 0.5) / 0.5 - 0.5
    ray = torch.linalg.solve(torch.tensor(K, dtype=torch.float32), torch.tensor([u, v, 1.0]))
    np.testing.assert_allclose((kf @ ray).numpy(), [j, i, 1.0], atol=1e-4)
    with pytest.raises(ValueError, match="depth must be one of"):
        resnet_config(26)


def test_frozen_encoder_keeps_weights_and_bn_statistics():
    torch.manual_seed(0)
    encoder = ResNetImageEncoder(depth=18, width=0.125, num_stages=2, out_channels=8, frozen=True).train()
    before = copy.deepcopy(encoder.resnet.state_dict())
    encoder(torch.rand(2, 3, 32, 48)).sum().backward()
    assert all(p.grad is None for p in encoder.resnet.parameters())
    assert all(p.grad is not None for p in encoder.neck.parameters())
    assert all(torch.equal(before[k], v) for k, v in encoder.resnet.state_dict().items())


@pytest.mark.parametrize("depth", [18, 50])
def test_encoder_weights_have_their_gradients_layout_on_a_collated_image(depth):
    """collate hands the image over channels-last (an HWC uint8 array, permuted), so the 1x1 convs' weight
    gradients come out channels-last: a weight in another layout makes DDP's reducer copy (and warn) at every step.
    Only the strides differ (models/layout.py): output and gradients equal those of the default layout."""
    image = torch.randint(0, 256, (2, HEIGHT, WIDTH, 3), dtype=torch.uint8).float().div_(255.0).permute(0, 3, 1, 2)
    runs = []
    for default_layout in (False, True):
        torch.manual_seed(0)
        encoder = ResNetImageEncoder(depth=depth, width=0.125, num_stages=3, input_scale=0.5, out_channels=8).train()
        if default_layout:
            for p in encoder.parameters():
                p.data = torch.empty_like(p, memory_format=torch.contiguous_format).copy_(p)
        out = encoder(image)
        out.square().mean().backward()
        runs.append((out, {n: p for n, p in encoder.named_parameters()}))
    (out, params), (default_out, default_params) = runs
    assert not [n for n, p in params.items() if p.grad.stride() != p.stride()]
    assert [n for n, p in default_params.items() if p.grad.stride() != p.stride()]  # what the layout is there for
    assert torch.equal(out, default_out)
    assert all(torch.equal(p.grad, default_params[n].grad) for n, p in params.items())


# ----------------------------------------------------------------------------------------- lifting geometry


def test_bright_patch_lands_in_the_cells_a_hand_projection_gives():
    lifting = PseudoCubeLifting(origin=(-10.0, 0.0), cell_size=(0.5, 0.5), heights=[-1.2, -0.4, 0.4])
    grid = (60, 40)  # y 0..30 m, x -10..10 m
    image = np.zeros((HEIGHT, WIDTH), np.float32)
    image[20:60, 100:140] = 1.0
    l2c = lidar_to_camera()
    bev, count = lifting(torch.from_numpy(image)[None, None], projection(l2c), grid)
    uv, depth = oracle_pixels(lifting, grid, l2c)
    ok = depth > 0.1
    inside = ok & (uv[..., 0] >= -0.5) & (uv[..., 0] <= WIDTH - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= HEIGHT - 0.5)
    col = np.clip(np.round(uv[..., 0]), 0, WIDTH - 1).astype(int)
    row = np.clip(np.round(uv[..., 1]), 0, HEIGHT - 1).astype(int)
    value = np.where(inside, image[row, col], 0.0)
    expected = value.sum(-1) / np.maximum(inside.sum(-1), 1)
    # Compare where bilinear sampling equals the nearest pixel: >= 1 px from the patch edges.
    du = np.minimum(np.abs(uv[..., 0] - 99.5), np.abs(uv[..., 0] - 139.5))
    dv = np.minimum(np.abs(uv[..., 1] - 19.5), np.abs(uv[..., 1] - 59.5))
    clear = (~inside | (np.minimum(du, dv) >= 1.0) | (uv[..., 0] < 98) | (uv[..., 0] > 141)
             | (uv[..., 1] < 18) | (uv[..., 1] > 61)).all(-1)
    np.testing.assert_array_equal(count[0].numpy(), inside.sum(-1))
    np.testing.assert_allclose(bev[0, 0].numpy()[clear], expected[clear], atol=1e-5)
    lit = clear & (expected == 1.0) & inside.all(-1)
    assert lit.sum() >= 5 and ((expected == 0) & clear).sum() > 1000
    # the cells lit at every height lie ahead-right of the camera, where the patch is
    ys, xs = np.nonzero(lit)
    centre = lifting.cube(grid)[ys, xs, 0, :2].numpy()
    assert (centre[:, 0] > 0).all() and (centre[:, 1] > 5).all()


def test_points_behind_the_camera_or_outside_the_image_are_masked():
    lifting = PseudoCubeLifting(origin=(-15.0, -15.0), cell_size=(0.5, 0.5), heights=[-1.0, 0.0, 1.0])
    grid = (60, 60)
    l2c = lidar_to_camera()
    ones = torch.ones(1, 1, HEIGHT, WIDTH)
    bev, count = lifting(ones, projection(l2c), grid)
    cube = lifting.cube(grid).double().numpy().reshape(-1, 3)
    visible = front_camera_mask(cube, l2c, K, (WIDTH, HEIGHT)).reshape(60, 60, 3)
    uv, depth = oracle_pixels(lifting, grid, l2c)
    # behind the camera a plain division flips points into the image: there must be such points here
    flipped = (depth < 0) & (uv[..., 0] > 0) & (uv[..., 0] < WIDTH) & (uv[..., 1] > 0) & (uv[..., 1] < HEIGHT)
    assert flipped.sum() > 20
    # front_camera_mask keeps [0, W) x [0, H); the lifting keeps [-0.5, W - 0.5]: compare away from the edges
    edge = ((np.abs(uv[..., 0] + 0.25) < 0.5) | (np.abs(uv[..., 0] - WIDTH + 0.25) < 0.5)
            | (np.abs(uv[..., 1] + 0.25) < 0.5) | (np.abs(uv[..., 1] - HEIGHT + 0.25) < 0.5)) & (depth > 0)
    keep = ~edge.any(-1)
    np.testing.assert_array_equal(count[0].numpy()[keep], visible.sum(-1)[keep])
    np.testing.assert_allclose(bev[0, 0].numpy()[keep], (visible.sum(-1) > 0)[keep], atol=1e-6)
    assert (bev[0, 0].numpy()[flipped.any(-1) & ~visible.any(-1)] == 0).all()
    lifting_max = PseudoCubeLifting(origin=(-15.0, -15.0), cell_size=(0.5, 0.5), heights=[-1.0, 0.0, 1.0],
                                    reduce="max")
    bev_max, _ = lifting_max(-ones, projection(l2c), grid)  # all features negative: masked heights must not win
    np.testing.assert_allclose(bev_max[0, 0].numpy()[keep], -1.0 * (visible.sum(-1) > 0)[keep], atol=1e-6)


def test_stacked_heights_keep_each_height_and_average_to_the_mean_reduce():
    lifting = PseudoCubeLifting(origin=(-15.0, -15.0), cell_size=(0.5, 0.5), heights=[-1.0, 0.0, 1.0])
    stacked = PseudoCubeLifting(origin=(-15.0, -15.0), cell_size=(0.5, 0.5), heights=[-1.0, 0.0, 1.0],
                                reduce="stack")
    features = smooth_features()
    l2c = lidar_to_camera()
    mean, count = lifting(features, projection(l2c), (60, 60))
    per_height, count_s = stacked(features, projection(l2c), (60, 60))
    assert per_height.shape == (1, 2 * 3, 60, 60) and stacked.out_channels(2) == 6
    torch.testing.assert_close(count, count_s)
    by_height = per_height.view(1, 2, 3, 60, 60)
    torch.testing.assert_close(by_height.sum(2) / count.clamp(min=1)[:, None], mean)
    # a height that projects outside the image is zero, the others keep their own value
    uv, depth = oracle_pixels(stacked, (60, 60), l2c)
    outside = (depth <= 0.1) | (uv[..., 0] < -0.6) | (uv[..., 0] > WIDTH - 0.4) | (uv[..., 1] < -0.6) \
        | (uv[..., 1] > HEIGHT - 0.4)
    assert outside.any() and (~outside).any()
    assert (by_height[0].permute(2, 3, 1, 0).numpy()[outside] == 0).all()


def test_rgb_lifting_gives_the_colour_of_the_pixels_each_height_projects_to():
    """A red patch on a blue image, through the model's branch with ``rgb``: the lifted pixels of each cell and
    height are the colour a hand projection (models.inputs.project_to_image) finds in the image."""
    torch.manual_seed(0)
    model = build_model(tiny_config(rgb=True, input_scale=1.0)).eval()
    branch = model.image_branch
    assert branch.rgb_lifting is not None and branch.bev_conv[0].in_channels == 8 + 3 * 3
    image = np.zeros((HEIGHT, WIDTH, 3), np.float32)
    image[..., 2] = 1.0
    image[20:60, 60:120] = (1.0, 0.0, 0.0)
    l2c = lidar_to_camera()
    batch = {"images": torch.from_numpy(image).permute(2, 0, 1)[None], "cam_intrinsics": torch.tensor(K)[None],
             "lidar2cam": torch.tensor(l2c)[None]}
    grid = (32, 32)
    with torch.no_grad():
        lifted, count = branch.lift(batch, grid)
    colour = lifted[0, 8:].view(3, 3, *grid).permute(2, 3, 1, 0).numpy()       # (H, W, Z, RGB)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    uv, depth = oracle_pixels(branch.rgb_lifting, grid, l2c)
    inside = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= WIDTH - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= HEIGHT - 1)
    red = inside & (uv[..., 0] > 60.5) & (uv[..., 0] < 118.5) & (uv[..., 1] > 20.5) & (uv[..., 1] < 58.5)
    blue = inside & ((uv[..., 0] < 58.5) | (uv[..., 0] > 120.5) | (uv[..., 1] < 18.5) | (uv[..., 1] > 60.5))
    assert red.sum() >= 10 and blue.sum() >= 100
    np.testing.assert_allclose(colour[red], np.broadcast_to((np.array([1, 0, 0]) - mean) / std, colour[red].shape),
                               atol=1e-5)
    np.testing.assert_allclose(colour[blue], np.broadcast_to((np.array([0, 0, 1]) - mean) / std, colour[blue].shape),
                               atol=1e-5)
    assert (colour[~inside & (depth <= 0.1)] == 0).all()


def smooth_features() -> torch.Tensor:
    """Two slowly varying channels, so bilinear interpolation of the BEV map is nearly exact."""
    v, u = torch.meshgrid(torch.arange(HEIGHT, dtype=torch.float32), torch.arange(WIDTH, dtype=torch.float32),
                          indexing="ij")
    return torch.stack([torch.sin(2 * math.pi * u / 240), torch.cos(2 * math.pi * (v + 0.5 * u) / 200)])[None]


def test_inverse_augmentation_gives_the_unaugmented_features_at_corresponding_cells():
    heights = torch.tensor([-1.2, -0.4, 0.4])
    grid, origin, cell = (80, 60), (-15.0, 0.0), (0.5, 0.5)
    l2c = lidar_to_camera()
    features = smooth_features()
    plain = PseudoCubeLifting(origin, cell, heights.tolist())
    bev0, count0 = plain(features, projection(l2c), grid)
    # the loader's own augmentation, with a mirror flip and a rotation on top of scale and translation
    augment = GlobalScaleTranslate(scale_range=(1.04, 1.04), translate_std=(0.8, 0.8, 0.1),
                                   rotation_range=(0.06, 0.06), flip_x_prob=1.0)
    aug, scale = augment.sample_matrix(np.random.default_rng(3))
    assert aug[0, 0] < 0 and abs(aug[2, 3]) > 0  # flipped, and z translated too
    # the augmented cloud's pseudo points sit at the augmented heights (z is only scaled and shifted)
    augmented = PseudoCubeLifting(origin, cell, (scale * heights + aug[2, 3]).tolist())
    bev_aug, count_aug = augmented(features, projection(l2c, aug=aug), grid)
    # where does each augmented cell centre come from? inv(aug) of its xy, in cells of the plain grid
    centres = augmented.cube(grid)[:, :, 0].double().numpy()                      # (H, W, 3)
    source = (centres.reshape(-1, 3) @ np.linalg.inv(aug)[:3, :3].T + np.linalg.inv(aug)[:3, 3])[:, :2]
    cells = (source - origin) / cell - 0.5                                          # continuous (col, row)
    norm = torch.from_numpy((cells + 0.5) / [grid[1], grid[0]] * 2 - 1).float().view(1, grid[0], grid[1], 2)
    resampled = F.grid_sample(bev0, norm, mode="bilinear", align_corners=False, padding_mode="zeros")
    full = (count0 == 3).float()[:, None]
    all_valid = F.grid_sample(full, norm, mode="bilinear", align_corners=False) > 1 - 1e-6
    # beyond 8 m a 0.5 m cell spans < 8 px, so interpolating the BEV map between cells stays accurate
    far = torch.from_numpy(source[:, 1].reshape(grid) > 8.0)
    compare = (all_valid[0, 0] & (count_aug[0] == 3) & far).numpy()
    assert compare.sum() > 300
    error = (bev_aug - resampled).abs()[0].numpy()[:, compare]
    assert error.max() < 0.02, error.max()
    # without the inverse augmentation the same comparison fails by far
    bev_wrong, _ = augmented(features, projection(l2c), grid)
    assert (bev_wrong - resampled).abs()[0].numpy()[:, compare].max() > 0.3


# ----------------------------------------------------------------------------------------- model


def tiny_config(merge="concat", rgb=False, **encoder):
    image_encoder = {"depth": 18, "width": 0.125, "num_stages": 2, "input_scale": 0.5, "out_channels": 8, **encoder}
    return {"data": {"load_image": True, "front_camera_filter": False},
            "model": {"type": "mssg",
                      "point_encoder": {"type": "pillars", "point_cloud_range": [-8, 0, -3, 8, 16, 2],
                                        "voxel_size": [0.5, 0.5, 5], "num_filters": [16]},
                      "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [16, 32],
                                       "upsample_strides": [1, 2], "num_upsample_filters": [16, 16]},
                      "text_encoder": {"type": "gru", "embed_dim": 32, "hidden_size": 32},
                      "image_encoder": image_encoder, "image_lifting": {"heights": [-1.2, -0.4, 0.4], "rgb": rgb},
                      "fusion": {"channels": 32, "bev_merge": merge},
                      "wsa": {"num_blocks": 1, "num_heads": 2, "window_size": 8}, "head": {"head_channels": 16},
                      "loss": {"gamma": 1.0, "reg_weight": 0.25}}}


def object_points(rng, centre, n=150):
    xyz = rng.normal(centre, [0.5, 0.5, 0.4], (n, 3))
    return np.concatenate([xyz, np.full((n, 1), 80.0), rng.integers(0, 32, (n, 1))], 1).astype(np.float32)


def scene(rng, lit: int):
    """Two identical objects; the image shows a bright patch over object ``lit`` only."""
    centres = [(-3.0, 8.0, -1.0), (3.0, 8.0, -1.0)]
    points = np.concatenate([object_points(rng, c) for c in centres])
    l2c = lidar_to_camera(yaw=0.0, translation=(0.0, 0.0, 0.0))
    image = np.full((HEIGHT, WIDTH, 3), 40, np.uint8)
    uv, _ = project_to_image(np.array([centres[lit]]), l2c, K)
    u, v = np.round(uv[0]).astype(int)
    image[max(v - 12, 0):v + 12, max(u - 10, 0):u + 10] = 250
    box = np.array([*centres[lit], 1.0, 1.0, 1.0, 0.0], np.float32)
    return GroundingSample(command_token=f"lit{lit}", command="the bright one", points=points, box=box,
                           image=image, cam_intrinsic=K, lidar2cam=l2c)


@pytest.mark.parametrize("merge", ["concat", "add", "multiply"])
def test_token_fusion_variants_build_and_run(merge):
    torch.manual_seed(0)
    model = build_model(tiny_config(merge)).eval()
    out = model(collate([scene(np.random.default_rng(0), 0)]))
    assert out["heatmap"].shape == (1, 1, 32, 32)
    point = model.bev_backbone.out_channels
    expected = point + model.image_branch.out_channels if merge == "concat" else point
    assert model.fusion.bev_proj[0].in_channels == expected


@pytest.mark.parametrize("rgb", [False, True])
def test_checkpoint_round_trip_with_image_branch(tmp_path, caplog, rgb):
    torch.manual_seed(0)
    config = tiny_config(rgb=rgb)
    with caplog.at_level(logging.WARNING):
        model = build_model(config).eval()
    assert "RANDOM weights" in caplog.text
    batch = collate([scene(np.random.default_rng(0), 0), scene(np.random.default_rng(1), 1)])
    save_model(model, config, tmp_path / "ckpt")
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        loaded = load_model(tmp_path / "ckpt")
    assert "RANDOM" not in caplog.text  # a checkpoint has its weights
    assert any(k.startswith("image_branch.encoder.resnet.") for k in loaded.state_dict())
    a, b = model.predict(batch), loaded.predict(batch)
    torch.testing.assert_close(a["boxes"], b["boxes"])
    torch.testing.assert_close(a["scores"], b["scores"])
    # the image matters: another image gives another heatmap
    other = dict(batch, images=batch["images"].flip(-1))
    assert not torch.allclose(model(batch)["heatmap"], model(other)["heatmap"])


def test_pretrained_resnet_folder_is_loaded_and_checked(tmp_path):
    from transformers import ResNetModel

    torch.manual_seed(1)
    source = ResNetModel(resnet_config(18, width=0.125))  # all 4 stages; the model uses the first 2
    source.save_pretrained(str(tmp_path / "resnet18"))
    model = build_model(tiny_config(pretrained=str(tmp_path / "resnet18")))
    own = model.image_branch.encoder.resnet.state_dict()
    theirs = source.state_dict()
    assert all(torch.equal(v, theirs[k]) for k, v in own.items())
    ResNetModel(resnet_config(50, width=0.125)).save_pretrained(str(tmp_path / "resnet50"))
    with pytest.raises(ValueError, match="does not fit a ResNet-18"):
        build_model(tiny_config(pretrained=str(tmp_path / "resnet50")))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        build_model(tiny_config(pretrained=str(tmp_path / "nowhere")))


def test_missing_images_give_a_zero_image_map_logged_once(caplog):
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    batch = collate([scene(np.random.default_rng(0), 0)])
    no_image = {k: v for k, v in batch.items() if k not in ("images", "cam_intrinsics", "lidar2cam", "aug")}
    with caplog.at_level(logging.WARNING):
        model.predict(no_image)
        model.predict(no_image)
    assert caplog.text.count("image BEV map is zeros") == 1
    # zeros image map = the point-only fusion with the image channels' input at zero
    zero_map = model.image_branch(no_image, torch.zeros(1, 16, 32, 32))
    assert torch.equal(zero_map, torch.zeros_like(zero_map))
    with pytest.raises(KeyError, match="lidar2cam"):
        model({k: v for k, v in batch.items() if k != "lidar2cam"})


def test_image_branch_gets_gradients_and_learns_what_only_the_image_tells():
    """Same points, same command; only the image says which object: a LiDAR-only model is stuck at 1 of 2."""
    torch.manual_seed(0)
    model = build_model(tiny_config()).train()
    batch = collate([scene(np.random.default_rng(0), 0), scene(np.random.default_rng(0), 1)])
    loss = model.loss(model(batch), batch)["loss"]
    loss.backward()
    branch = [(n, p) for n, p in model.image_branch.named_parameters() if p.requires_grad]
    assert branch and all(p.grad is not None and p.grad.abs().sum() > 0 for _, p in branch)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(25):
        optimizer.zero_grad()
        model.loss(model(batch), batch)["loss"].backward()
        optimizer.step()
    model.eval()
    boxes = model.predict(batch)["boxes"]
    assert (boxes[:, 0] < 0).tolist() == [True, False], boxes[:, :2]


# ----------------------------------------------------------------------------------------- grounder core


@pytest.mark.parametrize("attributes", [False, True])
def test_grounder_core_feeds_the_nearest_image_or_zeros(caplog, attributes):
    from lidar_grounding_ros import messages
    from lidar_grounding_ros.core import GrounderCore, GrounderParams
    from lidar_grounding_ros.pointcloud2 import array_to_cloud

    types = messages.rosbags_types()
    torch.manual_seed(0)
    config = attribute_config() if attributes else tiny_config()
    model = build_model(config).eval()
    sample = scene(np.random.default_rng(0), 1)
    stamp = 1_000_000_000
    core = GrounderCore(model, config, GrounderParams(lidar_to_camera=sample.lidar2cam.reshape(-1).tolist(),
                                                      fields=("x", "y", "z", "intensity", "ring")))
    assert core.uses_image
    core.set_command(sample.command)
    header = messages.make_header(types, stamp, "LIDAR_TOP")
    cloud = array_to_cloud(sample.points, header, ("x", "y", "z", "intensity", "ring"), types=types)
    core.set_camera_info(messages.camera_info_msg(types, header, K, WIDTH, HEIGHT))
    with caplog.at_level(logging.WARNING):
        blind = core.ground(cloud)
        core.ground(cloud)
    assert caplog.text.count("zero image BEV map") == 1
    without = model.predict(collate([GroundingSample("x", sample.command, sample.points)]))
    np.testing.assert_allclose(blind.box, without["boxes"][0].numpy(), rtol=1e-5, atol=1e-5)
    core.add_image(messages.image_msg(types, messages.make_header(types, stamp + 20_000_000, "cam"), sample.image))
    seen = core.ground(cloud)
    offline = model.predict(collate([GroundingSample("x", sample.command, sample.points, image=sample.image,
                                                     cam_intrinsic=K, lidar2cam=sample.lidar2cam)]))
    np.testing.assert_allclose(seen.box, offline["boxes"][0].numpy(), rtol=1e-5, atol=1e-5)
    assert seen.score == pytest.approx(float(offline["scores"][0]), rel=1e-5)
    assert json.dumps(seen.box.tolist()) != json.dumps(blind.box.tolist()) or seen.score != blind.score


# ----------------------------------------------------------------------------------------- attributes


WORDS = ["red", "blue", "grey|gray"]


def test_vocabulary_takes_the_referred_objects_attribute_word_with_synonyms_and_word_boundaries():
    vocab = AttributeVocabulary(WORDS)
    assert len(vocab) == 3
    assert vocab.labels(["Follow the RED car behind the blue van.", "the gray one", "the Grey bus",
                         "redirect to the bluebird", "park here"]).tolist() == [0, 2, 2, 3, 3]
    relational = AttributeVocabulary(WORDS, rule="before_relation")  # an attribute after a relation is the anchor's
    assert relational.labels(["Follow the RED car behind the blue van.", "stay behind the car next to the red van",
                              "park behind the blue car", "the man in red near the bus", "red bus after the car",
                              "park here"]).tolist() == [0, 3, 1, 0, 0, 3]
    with pytest.raises(ValueError, match="label_rule"):
        AttributeVocabulary(WORDS, rule="last")
    with pytest.raises(ValueError, match="non-empty list"):
        AttributeVocabulary("red")
    with pytest.raises(ValueError, match="empty word"):
        AttributeVocabulary(["red", "grey|"])


def test_score_is_the_log_probability_of_the_named_attribute_and_zero_without_one():
    torch.manual_seed(0)
    module = AttributeGrounding(5, 6, WORDS, hidden=4, scale=2.0).eval()
    image, tokens = torch.randn(2, 5, 3, 4), torch.randn(2, 4, 6)
    mask = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool)
    with torch.no_grad():
        module.text_head.weight.zero_()
        module.text_head.bias.copy_(torch.tensor([30.0, 0.0, 0.0, 0.0]))  # every command says "red"
        out = module(image, tokens, mask)
        log_p = torch.log_softmax(module.image_head(image), dim=1)
    assert out["attr_cell_logits"].shape == (2, 3, 3, 4) and out["attr_text_logits"].shape == (2, 4)
    torch.testing.assert_close(out["attr_score"][:, 0], 2.0 * log_p[:, 0], atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        module.text_head.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 30.0]))  # "none"
        assert module(image, tokens, mask)["attr_score"].abs().max() < 1e-6
    # padding may hold anything
    garbage = tokens.clone()
    garbage[0, 3] = 1e4
    with torch.no_grad():
        torch.testing.assert_close(module(image, garbage, mask)["attr_text_logits"],
                                   module(image, tokens, mask)["attr_text_logits"])
    # text_gradient: false keeps the attribute path's gradient out of the text encoder's tokens
    for flag, reaches in ((True, True), (False, False)):
        module = AttributeGrounding(5, 6, WORDS, hidden=4, text_gradient=flag)
        tokens = torch.randn(2, 4, 6, requires_grad=True)
        module(image, tokens, mask)["attr_text_logits"].sum().backward()
        assert (tokens.grad is not None and tokens.grad.abs().sum() > 0) == reaches


def attribute_config() -> dict:
    config = tiny_config(rgb=True)
    config["model"]["attributes"] = {"words": WORDS, "hidden": 16}
    return config


COLOURS = {"red": (200, 30, 30), "blue": (30, 40, 200)}


def two_colour_scene(rng, red_left: bool, say: str) -> GroundingSample:
    """Two identical objects, one red and one blue in the image; the command names the colour of one."""
    centres = [(-3.0, 8.0, -1.0), (3.0, 8.0, -1.0)]
    points = np.concatenate([object_points(rng, c) for c in centres])
    l2c = lidar_to_camera(yaw=0.0, translation=(0.0, 0.0, 0.0))
    image = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    colours = ["red", "blue"] if red_left else ["blue", "red"]
    for centre, colour in zip(centres, colours):
        (u, v), = np.round(project_to_image(np.array([centre]), l2c, K)[0]).astype(int)
        image[max(v - 14, 0):v + 14, max(u - 12, 0):u + 12] = COLOURS[colour]
    target = centres[colours.index(say)]
    box = np.array([*target, 1.0, 1.0, 1.0, 0.0], np.float32)
    return GroundingSample(command_token=f"{red_left}-{say}", command=f"stop at the {say} one", points=points,
                           box=box, image=image, cam_intrinsic=K, lidar2cam=l2c)


def learns_the_named_colour_and_round_trips(model, config: dict, batch: dict, tmp_path) -> None:
    """40 steps on the two-colour scenes; then the attribute head is right at every GT cell, the model picks the
    named colour in both layouts, and a saved checkpoint predicts the same boxes."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(40):
        optimizer.zero_grad()
        out = model.loss(model(batch), batch)
        out["loss"].backward()
        optimizer.step()
    assert out["attr_image_accuracy"] == 1.0
    model.eval()
    left = (model.predict(batch)["boxes"][:, 0] < 0).tolist()
    assert left == [True, False, False, True]  # red left: red, blue; red right: red, blue
    save_model(model, config, tmp_path / "ckpt")
    torch.testing.assert_close(load_model(tmp_path / "ckpt").predict(batch)["boxes"], model.predict(batch)["boxes"])


def test_attribute_branch_learns_to_pick_the_named_colour_and_round_trips(tmp_path):
    """Same points, two layouts x two commands: only "red"/"blue" against the image says which object."""
    torch.manual_seed(0)
    config = attribute_config()
    model = build_model(config).train()
    rng = np.random.default_rng(0)
    batch = collate([two_colour_scene(rng, left, say) for left in (True, False) for say in ("red", "blue")])
    out = model.loss(model(batch), batch)
    assert {"loss_attr_text", "loss_attr_image", "attr_image_accuracy"} <= set(out)
    assert out["num_attr_named"] == 4
    out["loss"].backward()
    attr = [p for p in model.attributes.parameters()]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in attr)
    learns_the_named_colour_and_round_trips(model, config, batch, tmp_path)


def test_attributes_need_the_image_branch():
    config = attribute_config()
    del config["model"]["image_encoder"]
    with pytest.raises(ValueError, match="needs the image branch"):
        build_model(config)
    config = attribute_config()
    config["model"]["attributes"] = {"words": WORDS, "colour": 3}
    with pytest.raises(ValueError, match="model.attributes"):
        build_model(config)


def painted_config() -> dict:
    """No image branch: the colours reach the model only on the points (data.paint_points), and attribute
    grounding reads them there (model.attributes.painted_columns)."""
    config = tiny_config()
    del config["model"]["image_encoder"], config["model"]["image_lifting"]
    config["data"] = {"paint_points": True, "front_camera_filter": False}
    config["model"]["attributes"] = {"words": WORDS, "hidden": 16, "painted_columns": [5, 6, 7]}
    return config


def painted(sample: GroundingSample) -> GroundingSample:
    return replace(sample, points=paint_points(sample.points, sample.image, sample.lidar2cam, sample.cam_intrinsic,
                                               (WIDTH, HEIGHT)), image=None)


def test_painted_colour_map_is_the_max_over_each_cells_points():
    """Oracle: a Python loop over the points of each head cell, with the point net set to pass r, g, b, z/4."""
    from models.attributes import PaintedColourBEV

    colour_map = PaintedColourBEV([5, 6, 7], origin=(-4.0, 0.0), cell_size=(1.0, 1.0), channels=4).eval()
    with torch.no_grad():
        colour_map.point_net[0].weight.copy_(torch.eye(4))
    bn = colour_map.point_net[1]
    rng = np.random.default_rng(0)
    clouds = [np.concatenate([rng.uniform([-5, -1, -2], [5, 7, 2], (n, 3)), rng.uniform(0, 1, (n, 5))], 1)
              .astype(np.float32) for n in (300, 40)]
    out = colour_map([torch.from_numpy(c) for c in clouds], (6, 8)).detach().numpy()
    assert out.shape == (2, 4, 6, 8)
    expected = np.zeros_like(out)
    for i, cloud in enumerate(clouds):
        for p in cloud:
            col, row = int(np.floor(p[0] + 4.0)), int(np.floor(p[1]))
            if 0 <= col < 8 and 0 <= row < 6:
                value = np.maximum(np.r_[p[5:8], p[2] / 4.0] / np.sqrt(1.0 + bn.eps), 0.0)
                expected[i, :, row, col] = np.maximum(expected[i, :, row, col], value)
    np.testing.assert_allclose(out, expected, atol=1e-6)
    with pytest.raises(ValueError, match="data.paint_points"):
        colour_map([torch.zeros(4, 5)], (6, 8))
    # the exported graph's inputs: the numpy twin's cells (outside the grid: the dropped cell h * w), every point
    from models.backends import PaintedCells

    features, cells = PaintedCells([5, 6, 7], (-4.0, 0.0), (1.0, 1.0), (6, 8))(clouds[0])
    assert len(cells) == len(clouds[0]) and (cells == 48).any() and (cells < 48).any()
    pooled = colour_map.pool_cells(torch.from_numpy(features), torch.from_numpy(cells), 1, 6, 8).detach().numpy()
    np.testing.assert_allclose(pooled, expected[:1], atol=1e-6)


def test_painted_points_let_attribute_grounding_pick_the_named_colour(tmp_path):
    """Identical points in two layouts x two commands; the image is gone from the batch and only its colours,
    riding on the points, say which object is red: attribute grounding on them learns to pick the named one."""
    scenes = [painted(two_colour_scene(np.random.default_rng(0), left, say)) for left in (True, False)
              for say in ("red", "blue")]
    assert all(np.array_equal(s.points[:, :5], scenes[0].points[:, :5]) for s in scenes)  # LiDAR cannot tell
    assert scenes[0].points.shape[1] == 8 and not np.array_equal(scenes[0].points[:, 5:], scenes[2].points[:, 5:])
    torch.manual_seed(0)
    config = painted_config()
    model = build_model(config).train()
    batch = collate(scenes)
    assert "images" not in batch
    learns_the_named_colour_and_round_trips(model, config, batch, tmp_path)
