"""Config composition: _base_ chains merge recursively and --set overrides keep YAML types."""
import pytest

from training.config import CONFIG_DIR, apply_overrides, load_config, merge


def test_merge_is_recursive_and_does_not_mutate():
    base = {"model": {"a": 1, "b": {"c": 2}}, "x": [1]}
    out = merge(base, {"model": {"b": {"d": 3}}, "x": [2]})
    assert out == {"model": {"a": 1, "b": {"c": 2, "d": 3}}, "x": [2]}
    assert base == {"model": {"a": 1, "b": {"c": 2}}, "x": [1]}


def test_base_chain_and_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("model:\n  width: 32\n  depth: 2\ntrain:\n  lr: 0.001\n")
    (tmp_path / "mid.yaml").write_text("_base_: base.yaml\nmodel:\n  depth: 3\n")
    (tmp_path / "top.yaml").write_text("_base_: [mid.yaml]\ntrain:\n  epochs: 4\n")
    cfg = load_config(tmp_path / "top.yaml", ["model.width=64", "train.flag=true", "data.range=[1, 2]"])
    assert cfg["model"] == {"width": 64, "depth": 3}
    assert cfg["train"] == {"lr": 0.001, "epochs": 4, "flag": True}
    assert cfg["data"]["range"] == [1, 2]
    assert cfg["name"] == "top"


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "loop.yaml").write_text("_base_: loop.yaml\n")
    with pytest.raises(ValueError, match="includes itself"):
        load_config(tmp_path / "loop.yaml")
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ValueError, match="not a section"):
        apply_overrides({"a": 1}, ["a.b=2"])


def test_a_base_includes_its_siblings_before_the_config_folder(tmp_path):
    """_base_ inside _base_/models/ resolves next to itself, even where training/configs has that name."""
    models = tmp_path / "_base_" / "models"
    models.mkdir(parents=True)
    (models / "mssg_sim.yaml").write_text("model:\n  width: 8\n")  # shadows the shipped mssg_sim.yaml
    (models / "net.yaml").write_text("_base_: mssg_sim.yaml\nmodel:\n  depth: 2\n")
    (tmp_path / "top.yaml").write_text("_base_: _base_/models/net.yaml\n")
    assert load_config(tmp_path / "top.yaml") == {"model": {"width": 8, "depth": 2}, "name": "top"}


def test_base_entry_places_a_section_under_a_key(tmp_path):
    (tmp_path / "det.yaml").write_text("_base_: arch.yaml\nmodel:\n  type: detector\n")
    (tmp_path / "arch.yaml").write_text("model:\n  head: {channels: 32}\ntrain:\n  lr: 0.1\n")
    (tmp_path / "gbd.yaml").write_text(
        "_base_:\n  - {file: det.yaml, key: model, into: model.detector}\n"
        "model:\n  type: gbd\n  detector:\n    head: {convs: 2}\n")
    assert load_config(tmp_path / "gbd.yaml")["model"] == {
        "type": "gbd", "detector": {"type": "detector", "head": {"channels": 32, "convs": 2}}}
    (tmp_path / "key_only.yaml").write_text("_base_: {file: det.yaml, key: train}\n")  # a section's keys at the top
    assert load_config(tmp_path / "key_only.yaml") == {"lr": 0.1, "name": "key_only"}
    (tmp_path / "into_only.yaml").write_text("_base_: [{file: arch.yaml, into: teacher}]\n")
    assert load_config(tmp_path / "into_only.yaml")["teacher"] == {"model": {"head": {"channels": 32}},
                                                                   "train": {"lr": 0.1}}


@pytest.mark.parametrize("entry, match", [
    ("{file: a.yaml, into: x, as: y}", r"unknown keys \['as'\]"),
    ("{key: model}", "needs file: PATH"),
    ("{file: a.yaml, key: 3}", "key must be a dotted section name"),
    ("{file: a.yaml, into: model..detector}", "into must be a dotted section name"),
    ("{file: a.yaml, key: model.nope}", "key 'model.nope' from .*a.yaml, which has no such section"),
    ("{file: a.yaml, key: train.lr}", "not a mapping; give into"),
    ("[3]", "must be a file name or a mapping"),
    ("3", "_base_ must be a file name, a mapping or a list"),
])
def test_malformed_base_entries_name_the_config(tmp_path, entry, match):
    (tmp_path / "a.yaml").write_text("model:\n  width: 1\ntrain:\n  lr: 0.1\n")
    (tmp_path / "bad.yaml").write_text(f"_base_: {entry}\n")
    with pytest.raises(ValueError, match=match) as err:
        load_config(tmp_path / "bad.yaml")
    assert str(tmp_path / "bad.yaml") in str(err.value)


def test_a_missing_base_names_the_including_config(tmp_path):
    (tmp_path / "top.yaml").write_text("_base_: [{file: gone.yaml, into: model}]\n")
    with pytest.raises(FileNotFoundError, match=r"top\.yaml: _base_ config 'gone.yaml' not found"):
        load_config(tmp_path / "top.yaml")


def test_every_shipped_base_loads_on_its_own():
    bases = sorted((CONFIG_DIR / "_base_").glob("*/*.yaml"))
    assert {p.parent.name for p in bases} == {"models", "data", "schedules"}
    for path in bases:
        config = load_config(path.relative_to(CONFIG_DIR).as_posix())
        assert set(config) - {"name"} <= {"model", "data", "train", "eval"}, path
