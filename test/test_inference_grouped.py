"""training.inference.predict_dataset groups a keyframe's commands (one point-branch pass per keyframe) and gives the
same records, in the same order, as one command per batch entry; the command swap of the language ablation
follows the indices."""
import numpy as np
import torch

from training.inference import groups_keyframes, predict_dataset

# mssg_sim.yaml, thinner (as test_export.py's trained model)
THIN = {"point_encoder": {"voxel_size": [1.0, 1.0, 8.0], "num_filters": [16]},
        "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [16, 32],
                         "upsample_strides": [1, 2], "num_upsample_filters": [16, 16]},
        "text_encoder": {"num_layers": 1}, "fusion": {"channels": 32},
        "wsa": {"num_blocks": 1, "num_heads": 2, "window_size": 8}, "head": {"head_channels": 16}}


def test_grouped_prediction_equals_ungrouped(sim_dataroot):
    from training.checkpoint import build_model
    from training.config import load_config
    from training.data.builder import build_dataset

    torch.set_num_threads(2)
    config = load_config("mssg_sim.yaml")
    for section, values in THIN.items():
        config["model"][section].update(values)
    torch.manual_seed(0)
    model = build_model(config).eval()
    dataset = build_dataset(config, "val", dataroot=sim_dataroot)
    assert groups_keyframes(model, dataset)
    indices = list(range(len(dataset)))[::-1]  # any order comes back as given
    swapped = [dataset.commands[i].command for i in indices[1:] + indices[:1]]
    for commands in (None, swapped):
        grouped, ann_grouped = predict_dataset(model, dataset, batch_size=2, indices=indices, commands=commands,
                                               progress=False, group_by_keyframe=True)
        single, ann_single = predict_dataset(model, dataset, batch_size=2, indices=indices, commands=commands,
                                             progress=False, group_by_keyframe=False)
        assert [p["command_token"] for p in grouped] == [dataset.commands[i].command_token for i in indices]
        assert ann_grouped == ann_single
        for a, b in zip(grouped, single):
            assert a["command_token"] == b["command_token"]
            np.testing.assert_allclose(a["center"] + a["size"] + [a["yaw"], a["score"]],
                                       b["center"] + b["size"] + [b["yaw"], b["score"]], atol=1e-4)
