"""CenterPoint-style detector: targets, focal loss, circle NMS, decoding, all-object loading, learning, MSSG + Pre."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from models.boxes import bev_iou, from_nuscenes_box
from models.checkpoint import load_model
from models.classes import SUPER_CLASSES
from models.detector import CIRCLE_NMS_DIST2, circle_nms
from models.heads import CenterGridCoder
from training.checkpoint import build_model, save_model
from training.config import load_config
from training.losses import centernet_focal_loss, gaussian_radius, heatmap_targets

torch.set_num_threads(2)

SIM_RANGE = [-20.0, 0.0, -5.0, 20.0, 60.0, 3.0]
TINY_DETECTOR = {
    "type": "detector",
    "point_encoder": {"type": "pillars", "point_cloud_range": SIM_RANGE, "voxel_size": [0.5, 0.5, 8.0],
                      "num_filters": [32]},
    "bev_backbone": {"layer_nums": [1, 2], "layer_strides": [1, 2], "num_filters": [32, 64],
                     "upsample_strides": [1, 2], "num_upsample_filters": [32, 32]},
    "head": {"head_channels": 32, "sub_head_convs": 2},
    "decode": {"pre_max": 200, "num_proposals": 32},
}


def tiny_config(**decode) -> dict:
    cfg = {"model": copy.deepcopy(TINY_DETECTOR)}
    cfg["model"]["decode"].update(decode)
    return cfg


def test_class_order_and_nms_table_follow_super_classes():
    assert tuple(CIRCLE_NMS_DIST2) == SUPER_CLASSES


# ------------------------------------------------------------------------------------------ targets, loss


def test_gaussian_radius_matches_centernet_scalar_formula():
    def oracle(h, w, o):  # CenterNet's draw_gaussian radius, scalar python
        r = []
        for a, b, c in ((1, h + w, w * h * (1 - o) / (1 + o)), (4, 2 * (h + w), (1 - o) * w * h),
                        (4 * o, -2 * o * (h + w), (o - 1) * w * h)):
            r.append((b + math.sqrt(b * b - 4 * a * c)) / 2)
        return min(r)

    sizes = torch.tensor([[9.0, 4.0], [2.0, 1.5], [30.0, 5.0]])
    got = gaussian_radius(sizes[:, 0], sizes[:, 1], 0.1)
    want = [oracle(float(h), float(w), 0.1) for h, w in sizes]
    assert torch.allclose(got, torch.tensor(want), rtol=1e-5)


def test_heatmap_targets_equal_a_window_by_window_drawing():
    coder = CenterGridCoder([-10, -10, -3, 10, 10, 3], [0.5, 0.5])
    h = w = 40
    boxes = torch.tensor([[1.3, 2.2, 0, 2.0, 4.5, 1.6, 0.3], [2.0, 2.9, 0, 1.9, 4.0, 1.5, 0.0],
                          [-5.1, 6.6, 0, 0.6, 0.6, 1.8, 0.0], [30.0, 0.0, 0, 2, 4, 1.5, 0.0]])
    labels = torch.tensor([0, 0, 8, 0])
    batch_index = torch.tensor([0, 0, 1, 1])
    target, enc = heatmap_targets(boxes, labels, batch_index, 2, 10, (h, w), coder)
    assert enc["valid"].tolist() == [True, True, True, False]  # x = 30 m is off the 20 m grid
    want = np.zeros((2, 10, h, w))
    for box, label, b in zip(boxes[:3].numpy(), labels.numpy(), batch_index.numpy()):
        col, row = int((box[0] + 10) // 0.5), int((box[1] + 10) // 0.5)
        r = max(2, int(gaussian_radius(torch.tensor(box[4] / 0.5), torch.tensor(box[3] / 0.5), 0.1)))
        sigma = (2 * r + 1) / 6
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if 0 <= row + dy < h and 0 <= col + dx < w:
                    g = math.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma))
                    want[b, label, row + dy, col + dx] = max(want[b, label, row + dy, col + dx], g)
    assert np.allclose(target.numpy(), want, atol=1e-6)
    assert target.eq(1).sum() == 3


def test_focal_loss_equals_hand_computation():
    logits = torch.tensor([[[[2.0, -1.0], [0.5, -3.0]]]])
    target = torch.tensor([[[[1.0, 0.5], [0.0, 1.0]]]])
    p = torch.sigmoid(logits).flatten().tolist()
    t = target.flatten().tolist()
    total = 0.0
    for pi, ti in zip(p, t):
        total += math.log(pi) * (1 - pi) ** 2 if ti == 1 else math.log(1 - pi) * pi ** 2 * (1 - ti) ** 4
    loss, num_pos = centernet_focal_loss(logits, target)
    assert int(num_pos) == 2 and math.isclose(float(loss), -total / 2, rel_tol=1e-5)


# ------------------------------------------------------------------------------------------ NMS, decoding


def greedy_nms_oracle(centers, scores, labels, dist2):
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if all(labels[j] != labels[i] or ((centers[i] - centers[j]) ** 2).sum() > dist2[labels[i]] for j in keep):
            keep.append(i)
    return sorted(keep)


def test_circle_nms_equals_greedy_oracle():
    rng = np.random.default_rng(0)
    dist2 = torch.tensor(list(CIRCLE_NMS_DIST2.values()))
    centers = torch.from_numpy(rng.uniform(0, 8, (3, 150, 2))).float()
    scores = torch.from_numpy(rng.permutation(450).reshape(3, 150) / 450.0).float()
    labels = torch.from_numpy(rng.integers(0, 3, (3, 150)))
    keep = circle_nms(centers, scores, labels, dist2)
    for b in range(3):
        want = greedy_nms_oracle(centers[b].numpy(), scores[b].numpy(), labels[b].numpy(), dist2.numpy())
        assert torch.nonzero(keep[b]).flatten().tolist() == want
    assert 0 < keep.sum() < keep.numel()


def test_decode_returns_hand_set_peaks_in_score_order_with_nms():
    model = build_model(tiny_config(pre_max=50, num_proposals=4)).eval()
    h, w = 120, 80  # 60 m x 40 m at 0.5 m cells (0.5 m pillars, total stride 1)
    assert model.coder.cell_size == (0.5, 0.5) and model.coder.origin == (-20.0, 0.0)
    maps = {"heatmap": torch.full((1, 10, h, w), -20.0), "offset": torch.full((1, 2, h, w), 0.5),
            "z": torch.zeros(1, 1, h, w), "size": torch.zeros(1, 3, h, w), "rot": torch.zeros(1, 2, h, w)}
    maps["rot"][:, 1] = 1.0
    maps["heatmap"][0, 0, 10, 5] = 3.0    # car at (x, y) = (-20 + 5.5 * 0.5, 10.5 * 0.5)
    maps["heatmap"][0, 0, 10, 6] = 2.0    # car 0.5 m away: suppressed (car radius^2 = 4 m^2)
    maps["heatmap"][0, 8, 10, 6] = 1.0    # pedestrian at the same place: other class, kept
    maps["heatmap"][0, 3, 40, 30] = 0.0   # bus
    maps["size"][0, :, 40, 30] = torch.log(torch.tensor([2.5, 11.0, 3.2]))
    det = model.decode(maps)
    assert det["labels"][0, :3].tolist() == [0, 8, 3]
    assert torch.allclose(det["scores"][0, :3], torch.sigmoid(torch.tensor([3.0, 1.0, 0.0])))
    assert torch.allclose(det["boxes"][0, 0], torch.tensor([-17.25, 5.25, 0, 1, 1, 1, 0]))
    assert torch.allclose(det["boxes"][0, 2], torch.tensor([-4.75, 20.25, 0, 2.5, 11.0, 3.2, 0]), atol=1e-5)
    assert det["boxes"].shape == (1, 4, 7) and det["valid"][0].all()  # the 4th: the best remaining low peak


# ------------------------------------------------------------------------------------------ data


def test_all_boxes_are_the_devkits_lidar_frame_annotations(sim_dataroot):
    from nuscenes.utils.geometry_utils import BoxVisibility

    from models.inputs import collate
    from training.classes import to_super_class
    from training.data.augment import GlobalScaleTranslate
    from training.data.nuscenes import Talk2CarDataset

    commands = sim_dataroot / "talk2car" / "train_commands.json"
    full = Talk2CarDataset(sim_dataroot, commands, front_camera_filter=False, with_all_boxes=True,
                           unique_keyframes=True)
    assert len({full[i].sample_token for i in range(len(full))}) == len(full)
    sample = full[0]
    _, devkit_boxes, _ = full.nusc.get_sample_data(sample.lidar_token, box_vis_level=BoxVisibility.NONE)
    want = [(from_nuscenes_box(b), SUPER_CLASSES.index(to_super_class(b.name))) for b in devkit_boxes
            if to_super_class(b.name) is not None
            and full.nusc.get("sample_annotation", b.token)["num_lidar_pts"] > 0]
    assert len(sample.all_boxes) == len(want) > 0
    assert np.allclose(sample.all_boxes, np.stack([b for b, _ in want]), atol=1e-4)
    assert sample.all_labels.tolist() == [c for _, c in want]
    # the referred object is one of them, and augmentation moves them all together
    aug = Talk2CarDataset(sim_dataroot, commands, front_camera_filter=True, with_all_boxes=True, seed=3,
                          augment=GlobalScaleTranslate(scale_range=(0.9, 1.1), translate_std=(1, 1, 0.2)))
    moved = aug[aug.index_of(sample.command_token)]
    assert len(moved.all_boxes) <= len(sample.all_boxes)
    assert np.abs(moved.all_boxes - moved.box).max(axis=1).min() < 1e-4
    batch = collate([moved, sample])
    assert [len(b) for b in batch["all_boxes"]] == [len(moved.all_boxes), len(sample.all_boxes)]
    assert batch["categories"] == [moved.category, sample.category]


# ------------------------------------------------------------------------------------------ learning


def learning_config() -> dict:
    """1 m cells, thin head: a few hundred steps take seconds on a busy CPU."""
    cfg = tiny_config()
    cfg["model"]["point_encoder"]["voxel_size"] = [1.0, 1.0, 8.0]
    cfg["model"]["bev_backbone"]["num_filters"] = [32, 32]
    cfg["model"]["head"] = {"head_channels": 16, "sub_head_convs": 1}
    return cfg


def test_overfits_four_sim_keyframes_so_proposals_cover_every_object(sim_dataroot):
    from models.inputs import collate
    from training.data.nuscenes import Talk2CarDataset

    torch.manual_seed(0)
    dataset = Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "train_commands.json", with_all_boxes=True,
                              unique_keyframes=True)
    batch = collate([dataset[i] for i in range(4)])
    model = build_model(learning_config())
    steps = 100
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.01)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-2, total_steps=steps, pct_start=0.2)
    for step in range(steps):
        model.train()
        losses = model.loss(model(batch), batch)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        scheduler.step()
    model.eval()
    det = model.detect(batch)
    x0, y0, _, x1, y1, _ = SIM_RANGE
    best = []
    for i in range(4):
        gt = batch["all_boxes"][i]
        inside = (gt[:, 0] >= x0) & (gt[:, 0] < x1) & (gt[:, 1] >= y0) & (gt[:, 1] < y1)
        large = inside & (gt[:, 3] * gt[:, 4] > 1.0)  # cars, trucks, ... (cones are 1-2 cells)
        best.append(bev_iou(gt[large], det["boxes"][i]).max(dim=1).values)
    best = torch.cat(best)
    assert len(best) >= 4 and (best > 0.5).float().mean() >= 0.9, f"best proposal IoUs {best.numpy().round(2)}"


# ------------------------------------------------------------------------------------------ checkpoints


def test_checkpoint_round_trip_without_text_encoder(tmp_path):
    config = tiny_config()
    model = build_model(config).eval()
    save_model(model, config, tmp_path / "det")
    assert not (tmp_path / "det" / "text_encoder").exists()
    loaded = load_model(tmp_path / "det")
    points = [torch.from_numpy(np.random.default_rng(1).uniform([-15, 5, -2, 0, 0], [15, 50, 1, 255, 31],
                                                                (3000, 5)).astype(np.float32))]
    a, b = model.detect({"points": points}), loaded.detect({"points": points})
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["scores"], b["scores"])


def test_mssg_pre_takes_point_encoder_and_backbone_from_the_detector(tmp_path):
    from training.train import init_from

    det_cfg, mssg_cfg = load_config("detector_sim.yaml"), load_config("mssg_pre_sim.yaml")
    for section in ("point_encoder", "bev_backbone"):
        assert det_cfg["model"][section] == mssg_cfg["model"][section], section
    mssg_cfg["model"]["text_encoder"] = {"type": "gru", "embed_dim": 16, "hidden_size": 16}  # fast to build
    detector = build_model(det_cfg)
    with torch.no_grad():
        for p in detector.parameters():
            p.add_(torch.randn_like(p))
    save_model(detector, det_cfg, tmp_path / "det")
    mssg = build_model(mssg_cfg)
    stats = init_from(mssg, tmp_path / "det")
    det_state, mssg_state = detector.state_dict(), mssg.state_dict()
    shared = [k for k in mssg_state if k.split(".")[0] in ("point_encoder", "bev_backbone")]
    assert shared and all(torch.equal(mssg_state[k], det_state[k]) for k in shared)
    assert stats["loaded"] == len(shared)  # nothing else: the grounding head stays fresh


def test_mssg_img_takes_only_the_image_branch_with_init_only(tmp_path):
    """The paper's MSSG + Img starts from a pre-trained image encoder but a fresh point branch."""
    from training.train import init_from

    det_cfg, mssg_cfg = load_config("detector_img_sim.yaml"), load_config("mssg_img_sim.yaml")
    assert det_cfg["model"]["image_encoder"] == mssg_cfg["model"]["image_encoder"]
    mssg_cfg["model"]["text_encoder"] = {"type": "gru", "embed_dim": 16, "hidden_size": 16}
    torch.manual_seed(0)
    detector = build_model(det_cfg)
    with torch.no_grad():
        for p in detector.parameters():
            p.add_(torch.randn_like(p))
    save_model(detector, det_cfg, tmp_path / "det")
    torch.manual_seed(1)
    mssg = build_model(mssg_cfg)
    fresh = copy.deepcopy(mssg.state_dict())
    stats = init_from(mssg, tmp_path / "det", only=["image_branch"])
    det_state, mssg_state = detector.state_dict(), mssg.state_dict()
    # mssg_img_sim also lifts the raw pixels, so the first conv after the lifting is wider: it stays fresh
    widened = "image_branch.bev_conv.0.weight"
    assert mssg_state[widened].shape[1] > det_state[widened].shape[1]
    assert torch.equal(mssg_state[widened], fresh[widened])
    image = [k for k in mssg_state if k.startswith("image_branch.") and k != widened]
    assert image and all(torch.equal(mssg_state[k], det_state[k]) for k in image)
    assert stats["loaded"] == len(image)
    point = [k for k in mssg_state if k.split(".")[0] in ("point_encoder", "bev_backbone")]
    assert point and all(torch.equal(mssg_state[k], fresh[k]) for k in point)
    with pytest.raises(ValueError, match="no tensors under \\['imagebranch'\\]"):
        init_from(mssg, tmp_path / "det", only=["imagebranch"])


# ------------------------------------------------------------------------------------------ CLIs


class GroundTruthDetector:
    """A perfect detector: the batch's own annotated objects, scored 1 (to check the evaluation chain)."""

    def eval(self):
        return self

    def detect(self, batch):
        k = max(len(b) for b in batch["all_boxes"])
        boxes = torch.zeros(len(batch["all_boxes"]), k, 7)
        labels = torch.zeros(len(boxes), k, dtype=torch.long)
        valid = torch.zeros(len(boxes), k, dtype=torch.bool)
        for i, (b, lab) in enumerate(zip(batch["all_boxes"], batch["all_labels"])):
            boxes[i, :len(b)], labels[i, :len(b)], valid[i, :len(b)] = b, lab, True
        return {"boxes": boxes, "scores": valid.float(), "labels": labels, "valid": valid}


def test_detection_eval_gives_ap_one_to_the_ground_truth(sim_dataroot):
    from training.data.nuscenes import Talk2CarDataset
    from training.detection_eval import evaluate_detector

    dataset = Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "val_commands.json", with_all_boxes=True)
    summary = evaluate_detector(GroundTruthDetector(), dataset, SIM_RANGE, front_camera=True, progress=False)
    assert summary["num_gt"] > 0 and summary["num_predictions"] == summary["num_gt"]
    present = [c for c, ap in summary["mean_dist_aps"].items() if ap > 0]
    assert present and all(math.isclose(summary["mean_dist_aps"][c], 1.0) for c in present)
    assert summary["label_tp_errors"]["car"]["trans_err"] < 1e-3


def test_proposals_cli_writes_k_boxes_per_command_and_gbd_stays_under_its_upper_bound(sim_dataroot, tmp_path):
    import json

    from training import annotations, proposals
    from training.data.nuscenes import Talk2CarDataset
    from training.inference import predict_dataset
    from training.metrics import evaluate_predictions, upper_bound

    config = {**tiny_config(num_proposals=16), "data": {"front_camera_filter": True}}
    detector = build_model(config)
    with torch.no_grad():
        detector.det_head.sub_heads["heatmap"][-1].bias.normal_()
    save_model(detector.eval(), config, tmp_path / "det")
    assert proposals.main(["--checkpoint", str(tmp_path / "det"), "--dataroot", str(sim_dataroot), "--split", "val",
                           "--out", str(tmp_path / "props.json"), "--quiet"]) == 0
    props = json.loads((tmp_path / "props.json").read_text())
    commands = sim_dataroot / "talk2car" / "val_commands.json"
    assert annotations.main(["--dataroot", str(sim_dataroot), "--commands", str(commands),
                             "--out", str(tmp_path / "ann.json")]) == 0
    anns = json.loads((tmp_path / "ann.json").read_text())
    assert [p["command_token"] for p in props] == [a["command_token"] for a in anns]
    assert all(len(p["boxes"]) == 16 and set(p["boxes"][0]) == {"center", "size", "yaw", "score"} for p in props)
    # the same detector inside a GBD: its one answer per command is one of these proposals
    gbd_cfg = {"model": {"type": "gbd", "detector": {k: config["model"][k] for k in
                                                     ("point_encoder", "bev_backbone", "head", "decode")},
                         "text_encoder": {"type": "gru", "embed_dim": 16, "hidden_size": 16},
                         "matching": {"latent_dim": 16, "hidden_dim": 16}}}
    gbd = build_model(gbd_cfg)
    gbd.load_pretrained(detector.state_dict())
    dataset = Talk2CarDataset(sim_dataroot, commands)
    predictions, _ = predict_dataset(gbd, dataset, progress=False)
    bound, result = upper_bound(props, anns), evaluate_predictions(predictions, anns)
    for t in ("A", "B"):
        assert result["bev_ap"][t] <= 100 * bound["ratio"][t] + 1e-9


def test_detector_tools_name_a_command_whose_keyframe_the_dataroot_lacks(sim_dataroot, tmp_path, capsys):
    """A record the dataroot does not have is bad input (exit 2) that names the dataroot and the record, not a
    KeyError traceback; both detector CLIs load through the same function."""
    import json

    from training import detection_eval, proposals

    config = {**tiny_config(num_proposals=4), "data": {"front_camera_filter": True}}
    save_model(build_model(config).eval(), config, tmp_path / "det")
    commands = json.loads((sim_dataroot / "talk2car" / "val_commands.json").read_text())
    commands["commands"] = commands["commands"][:1]
    commands["commands"][0]["sample_token"] = "no-such-sample"
    (tmp_path / "cmds.json").write_text(json.dumps(commands))
    common = ["--checkpoint", str(tmp_path / "det"), "--dataroot", str(sim_dataroot), "--quiet"]
    assert proposals.main([*common, "--commands", str(tmp_path / "cmds.json"), "--out", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(sim_dataroot) in err and "no-such-sample" in err
    assert not (tmp_path / "p.json").exists()
    assert detection_eval.main([*common, "--version", "v9.9-none"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "v9.9-none" in err


def test_detector_with_image_branch_reads_the_image_and_round_trips(sim_dataroot, tmp_path):
    """Table 4's detector + Img: the lifted CAM_FRONT map is concatenated before the head (and GBD's RoI
    pooling sees the wider map); without an image the branch gives zeros, as MSSG + Img does."""
    from models.gbd import GBD
    from models.inputs import collate
    from training.data.builder import build_dataset

    config = load_config("detector_img_sim.yaml", [f"data.dataroot={sim_dataroot}"])
    model = build_model(config).eval()
    assert model.bev_channels == model.bev_backbone.out_channels + model.image_branch.out_channels
    batch = collate([build_dataset(config, "val")[i] for i in range(2)])
    with torch.no_grad():
        bev = model.features(batch)
        no_image = model.features({k: v for k, v in batch.items() if k != "images"})
        dark = model.features({**batch, "images": torch.zeros_like(batch["images"])})
    width = model.bev_backbone.out_channels
    assert bev.shape[1] == model.bev_channels
    assert torch.equal(bev[:, :width], no_image[:, :width]) and not no_image[:, width:].any()
    assert not torch.allclose(bev[:, width:], dark[:, width:])  # the image content reaches the map
    save_model(model, config, tmp_path / "det_img")
    loaded = load_model(tmp_path / "det_img")
    a, b = model.detect(batch), loaded.detect(batch)
    assert torch.equal(a["boxes"], b["boxes"])
    text = torch.nn.Linear(1, 1)
    text.out_channels = 1
    gbd = GBD(model, text, latent_dim=8, hidden_dim=8)
    assert gbd.roi_mlp[0].in_features == 5 * model.bev_channels
