"""One builder pattern: every family turns a bad type or a bad key into a ValueError naming the config path,
and an error raised while building is not mistaken for a config error."""
import copy

import pytest
from test_checkpoint import config as tiny_config

from models.registry import Registry, call_with_config
from training.checkpoint import build_model
from training.data.builder import DATASETS, build_source


def test_registry_selects_by_type_and_names_the_path_on_errors():
    reg = Registry("model.thing", default="plain")

    @reg.register("plain")
    def plain(channels, scale=1.0):
        return channels * scale

    assert reg.build({}, 2) == 2.0 and reg.build({"type": "plain", "scale": 3}, 2) == 6
    with pytest.raises(ValueError, match=r"model.thing.type must be one of \['plain'\], got 'fancy'"):
        reg.build({"type": "fancy"}, 2)
    with pytest.raises(ValueError, match=r"model.thing \(plain\): got an unexpected keyword argument 'scael'"):
        reg.build({"scael": 3}, 2)
    with pytest.raises(ValueError, match="model.thing must be a mapping"):
        reg.build([1, 2], 2)
    with pytest.raises(ValueError, match="registered twice"):
        reg.register("plain", plain)


def test_an_error_inside_a_builder_is_not_reported_as_a_config_error():
    def broken(x=1):
        raise TypeError("a bug, not a config key")

    with pytest.raises(TypeError, match="a bug"):
        call_with_config(broken, "model.broken", x=2)


@pytest.mark.parametrize("section, bad, message", [
    ("point_encoder", {"type": "pointnet"}, r"model.point_encoder.type must be one of \['pillars', 'voxelnet'\]"),
    ("point_encoder", {"num_filtres": [16]}, r"model.point_encoder \(pillars\): got an unexpected keyword"),
    ("bev_backbone", {"layer_nmus": [1]}, r"model.bev_backbone \(second\): got an unexpected keyword"),
    ("text_encoder", {"type": "lstm"}, r"model.text_encoder.type must be one of \['bert', 'gru'\]"),
    ("fusion", {"chanels": 8}, r"model.fusion \(product\): got an unexpected keyword"),
    ("wsa", {"num_head": 2}, r"model.wsa \(window\): got an unexpected keyword"),
    ("head", {"type": "anchor"}, r"model.head.type must be one of \['center'\]"),
    ("loss", {"gama": 0.3}, r"model.loss: got an unexpected keyword"),
    ("type", "mssgg", r"model.type must be one of \['detector', 'gbd', 'mssg'\]"),
])
def test_every_model_family_names_the_config_path(section, bad, message):
    config = tiny_config("gru")
    if isinstance(bad, dict):
        config["model"][section] = {**config["model"].get(section, {}), **bad}
    else:
        config["model"][section] = bad
    with pytest.raises(ValueError, match=message):
        build_model(config)


def test_data_type_picks_the_dataset_and_unknown_keys_are_rejected(sim_dataroot):
    assert DATASETS.default == "talk2car_nuscenes" and "talk2car_nuscenes" in DATASETS
    config = {"data": {"dataroot": str(sim_dataroot)}}
    source = build_source(copy.deepcopy(config))
    assert len(source.split("val")) > 0
    with pytest.raises(ValueError, match=r"data.type must be one of \['talk2car_nuscenes'\], got 'kitti'"):
        build_source({"data": {"type": "kitti", "dataroot": str(sim_dataroot)}})
    with pytest.raises(ValueError, match=r"data \(talk2car_nuscenes\): unknown keys \['n_sweep'\]"):
        build_source({"data": {"dataroot": str(sim_dataroot), "n_sweep": 1}})
    with pytest.raises(ValueError, match=r"data.augment \(|data.augment: got an unexpected keyword"):
        build_source({"data": {"dataroot": str(sim_dataroot), "augment": {"scale": 1}}}).split("train", augment=True)
