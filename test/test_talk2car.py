"""Talk2Car v1.1 command files, on the real val file."""
import json
from collections import Counter

import numpy as np
import pytest
from pyquaternion import Quaternion

from training.data.talk2car import Talk2CarFormatError, load_commands, parse_command, split_by_super_class


@pytest.fixture(scope="module")
def val_commands(talk2car_val_json):
    return load_commands(talk2car_val_json)


@pytest.fixture(scope="module")
def raw_val(talk2car_val_json):
    return json.loads(talk2car_val_json.read_text())


def test_real_val_file_parses(val_commands, raw_val):
    assert len(val_commands) == 1163
    assert len({c.command_token for c in val_commands}) == 1163
    first, raw = val_commands[0], raw_val["commands"][0]
    assert first.command_token == raw["command_token"] and first.command == raw["command"]
    assert first.cam_token == raw["sample_token"] and first.box_token == raw["box_token"]
    assert first.translation == tuple(raw["translation"]) and first.size == tuple(raw["size"])
    assert first.obj_name == raw["obj_name"] and first.box_2d == tuple(float(v) for v in raw["2d_box"])
    assert first.tags == ()  # the real file has no tags


def test_quaternions_are_floats(val_commands, raw_val):
    assert all(isinstance(q, str) for q in raw_val["commands"][0]["rotation"])  # the file stores strings
    for cmd, raw in zip(val_commands, raw_val["commands"]):
        assert all(isinstance(q, float) for q in cmd.rotation)
        assert np.allclose(cmd.rotation, [float(q) for q in raw["rotation"]], atol=1e-12)
    box = val_commands[5].camera_box()
    assert np.allclose(box.orientation.elements, val_commands[5].rotation)
    assert np.allclose(box.wlh, val_commands[5].size) and np.allclose(box.center, val_commands[5].translation)


def test_super_class_filter_leaves_1132(val_commands):
    kept, dropped = split_by_super_class(val_commands)
    assert (len(kept), len(dropped)) == (1132, 31)
    assert Counter(c.obj_name for c in dropped) == {
        "movable_object.pushable_pullable": 26, "static_object.bicycle_rack": 4, "movable_object.debris": 1}
    assert {c.super_class for c in kept} <= {"car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
                                             "motorcycle", "bicycle", "pedestrian", "traffic_cone"}


def test_unknown_keys_ignored_and_tags_kept(raw_val, tmp_path):
    entries = [dict(raw_val["commands"][0], some_future_key={"x": 1}, tags=["color", "side"]),
               dict(raw_val["commands"][1], another="y")]
    path = tmp_path / "cmds.json"
    path.write_text(json.dumps({"commands": entries, "scene_tokens": []}))
    cmds = load_commands(path)
    assert cmds[0].tags == ("color", "side") and cmds[1].tags == ()
    assert not hasattr(cmds[0], "some_future_key")
    path.write_text(json.dumps(entries))  # a bare list works too
    assert [c.command_token for c in load_commands(path)] == [c.command_token for c in cmds]


@pytest.mark.parametrize("breakage, message", [
    (lambda e: e.pop("translation"), "missing key(s) translation"),
    (lambda e: e.update(rotation=["0.1", "x", "0", "0"]), "'rotation' has a non-numeric entry"),
    (lambda e: e.update(rotation=["2", "0", "0", "0"]), "not a unit quaternion"),
    (lambda e: e.update(size=[1.0, 2.0]), "'size' must be a list of 3 numbers"),
    (lambda e: e.update(size=[1.0, -2.0, 1.0]), "'size' must be positive"),
    (lambda e: e.update(tags="color"), "'tags' must be a list of strings"),
])
def test_malformed_entry_names_file_and_command(raw_val, tmp_path, breakage, message):
    entries = [dict(e) for e in raw_val["commands"][:3]]
    breakage(entries[2])
    path = tmp_path / "broken.json"
    path.write_text(json.dumps({"commands": entries}))
    with pytest.raises(Talk2CarFormatError) as info:
        load_commands(path)
    text = str(info.value)
    assert str(path) in text and "command #2" in text and entries[2]["command_token"] in text and message in text


def test_malformed_file_errors(tmp_path, raw_val):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(Talk2CarFormatError, match="bad.json: not valid JSON"):
        load_commands(path)
    path.write_text(json.dumps({"cmds": []}))
    with pytest.raises(Talk2CarFormatError, match="expected a top-level 'commands' list"):
        load_commands(path)
    path.write_text(json.dumps({"commands": [raw_val["commands"][0]] * 2}))
    with pytest.raises(Talk2CarFormatError, match="repeats command_token"):
        load_commands(path)
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_commands(tmp_path / "nope.json")
    with pytest.raises(Talk2CarFormatError, match="command #7: expected an object"):
        parse_command([1, 2], path, 7)


def test_quaternion_normalised(raw_val):
    entry = dict(raw_val["commands"][0])
    q = Quaternion([float(v) for v in entry["rotation"]])
    entry["rotation"] = [str(v * 1.0004) for v in q.elements]  # within tolerance: renormalised
    assert np.isclose(np.linalg.norm(parse_command(entry).rotation), 1.0, atol=1e-12)
