"""Config composition: _base_ chains merge recursively and --set overrides keep YAML types."""
import pytest

from training.config import apply_overrides, load_config, merge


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
