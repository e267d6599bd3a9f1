"""training.benchmark --backends: one row per (config, backend) with gflop and the matmul reference; a config a
backend cannot run (VoxelNet) is skipped with the reason. Small configs, so the run takes seconds per row."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("openvino")
pytest.importorskip("onnxscript")

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "training" / "configs"
# a thin mssg_lite_talk2car (1 m pillars, 1 BERT layer, 1 WSA block) and a thin VoxelNet MSSG
PILLARS = f"""_base_: [{CONFIGS / 'mssg_lite_talk2car.yaml'}]
model:
  point_encoder: {{voxel_size: [1.2, 1.2, 8.0], num_filters: [16]}}
  bev_backbone: {{layer_nums: [1, 1], num_filters: [16, 32], num_upsample_filters: [16, 16]}}
  text_encoder: {{num_layers: 1}}
  fusion: {{channels: 32}}
  wsa: {{num_blocks: 1, num_heads: 2, window_size: 8}}
  head: {{head_channels: 16}}
"""
VOXELNET = f"""_base_: [{CONFIGS / 'mssg_talk2car.yaml'}]
model:
  point_encoder: {{voxel_size: [0.6, 0.6, 0.4], channels: [8, 16], blocks_per_stage: 1, out_channels: 16}}
  bev_backbone: {{layer_nums: [1, 1], num_filters: [16, 32], num_upsample_filters: [16, 16]}}
  text_encoder: {{num_layers: 1}}
  fusion: {{channels: 32}}
  wsa: {{num_blocks: 1, num_heads: 2, window_size: 8}}
  head: {{head_channels: 16}}
"""


def test_rows_per_backend_with_gflop_matmul_reference_and_skips(tmp_path, nuscenes_samples_dir):
    (tmp_path / "thin_pillars.yaml").write_text(PILLARS)
    (tmp_path / "thin_voxelnet.yaml").write_text(VOXELNET)
    out = subprocess.run([sys.executable, "-m", "training.benchmark", "--configs", str(tmp_path / "thin_pillars.yaml"),
                          str(tmp_path / "thin_voxelnet.yaml"), "--backends", "torch", "onnxruntime", "openvino",
                          "--runs", "20", "--warmup", "1", "--json", str(tmp_path / "B.json")],
                         capture_output=True, text=True, cwd=REPO, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    bench = json.loads((tmp_path / "B.json").read_text())
    keys = [(r["name"], r["backend"]) for r in bench["rows"]]
    assert keys == [("thin_pillars", "torch"), ("thin_pillars", "onnxruntime"), ("thin_pillars", "openvino"),
                    ("thin_voxelnet", "torch")]
    assert bench["machine"]["matmul_gflops"] > 0 and bench["machine"]["matmul_gflops_after"] > 0
    pillars = [r for r in bench["rows"] if r["name"] == "thin_pillars"]
    assert len({r["gflop"] for r in pillars}) == 1 and pillars[0]["gflop"] > 0  # the config's work, counted once
    for r in bench["rows"]:
        assert r["ms_median"] > 0 and r["peak_rss_mb"] > 0 and r["pct_of_matmul"] > 0
        assert r["text_ms"] > 0 and r["ms_median_text_per_cloud"] > 0 and r["gflop_text"] > 0
    assert {(s["name"], s["backend"]) for s in bench["skipped"]} == {("thin_voxelnet", "onnxruntime"),
                                                                      ("thin_voxelnet", "openvino")}
    assert all("spconv" in s["reason"] for s in bench["skipped"])
    assert "thin_pillars_onnxruntime_over_torch" in bench["ratios"]
    assert "thin_pillars_over_thin_voxelnet" in bench["ratios"]  # torch rows against each other, as before
    assert "matmul 2048^2 fp32" in out.stdout


def test_rounds_interleave_backends_and_take_medians(tmp_path, nuscenes_samples_dir):
    """--rounds 2: each backend timed twice, interleaved; the row is the median of its rounds and the ratio the
    median of the per-round ratios."""
    (tmp_path / "thin_pillars.yaml").write_text(PILLARS)
    out = subprocess.run([sys.executable, "-m", "training.benchmark", "--configs", str(tmp_path / "thin_pillars.yaml"),
                          "--backends", "torch", "onnxruntime", "--runs", "20", "--warmup", "1", "--rounds", "2",
                          "--json", str(tmp_path / "B.json")], capture_output=True, text=True, cwd=REPO, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    bench = json.loads((tmp_path / "B.json").read_text())
    assert bench["rounds"] == 2 and [r["backend"] for r in bench["rows"]] == ["torch", "onnxruntime"]
    for r in bench["rows"]:
        assert len(r["ms_median_rounds"]) == 2 and r["ms_median"] == pytest.approx(sum(r["ms_median_rounds"]) / 2)
    per_round = bench["ratio_rounds"]["thin_pillars_onnxruntime_over_torch"]
    torch_row, ort_row = bench["rows"]
    expected = [o / t for o, t in zip(ort_row["ms_median_rounds"], torch_row["ms_median_rounds"])]
    assert per_round == pytest.approx(expected)
    assert bench["ratios"]["thin_pillars_onnxruntime_over_torch"] == pytest.approx(sum(per_round) / 2)
    order = [line.split(":")[0] for line in out.stderr.splitlines() if line.endswith(" ms")]
    assert order == ["thin_pillars / torch", "thin_pillars / onnxruntime"] * 2  # interleaved
