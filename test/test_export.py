"""Exported backends (ONNX Runtime, OpenVINO) against torch eager, with a trained checkpoint.

Random weights give flat heatmaps (empty cells score alike), whose argmax ties may flip between engines, so
a session fixture trains a small pillars MSSG on a simulated dataroot first (BERT frozen: its text features
are computed once per command, as the node's text cache does). Then on the real 34,688-point nuScenes sweep
and on every simulated val keyframe (>= 30, all their commands in one grouped batch) each backend's box equals
torch's to 1e-3 m / 1e-3 rad, its score to 1e-4, and the argmax cell is the same. Two trained models: a tiny
mssg_sim (the paper's order) and a tiny copy of the main job's mssg_paint_sim (late fusion, attribute grounding
on painted points).
"""
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")
pytest.importorskip("openvino")
pytest.importorskip("onnxscript")

from models.backends import OnnxRuntimeBackend, OpenVINOBackend, TorchBackend, load_backend  # noqa: E402
from models.export import (ExportError, cache_folder, cached_export, convert_to_openvino, exportable,  # noqa: E402
                           is_exported, read_manifest)
from models.inputs import GroundingSample, collate, collate_grouped  # noqa: E402
from models.text_encoders import TextFeatures  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
STEPS = 120
# mssg_sim.yaml's grid and bev_coords, thinner: 1 m pillars, 1 BERT layer, 1 WSA block; word attention on, so the
# frame graph's token inputs are covered too (the main job's mssg_late_sim has it)
TINY_OVERRIDES = {
    "point_encoder": {"voxel_size": [1.0, 1.0, 8.0], "num_filters": [16]},
    "bev_backbone": {"layer_nums": [1, 1], "layer_strides": [1, 2], "num_filters": [16, 32],
                     "upsample_strides": [1, 2], "num_upsample_filters": [16, 16]},
    "text_encoder": {"num_layers": 1},
    "fusion": {"channels": 32, "word_attention": 8},
    "wsa": {"num_blocks": 1, "num_heads": 2, "window_size": 8},
    "head": {"head_channels": 16},
}


def tiny_config(dataroot, name: str = "mssg_sim.yaml") -> dict:
    from training.config import load_config

    config = load_config(name)
    for section, values in TINY_OVERRIDES.items():
        config["model"][section].update(values)
    config["data"]["dataroot"] = str(dataroot)
    return config


def train_tiny(config: dict, dataroot: Path, folder: Path):
    """(checkpoint dir, config, model): STEPS AdamW steps of ``config`` on the train split, then saved."""
    from training.checkpoint import build_model, save_model
    from training.data.builder import build_dataset

    torch.set_num_threads(2)
    dataset = build_dataset(config, "train", dataroot=dataroot)
    samples = [dataset[i] for i in range(len(dataset))]
    torch.manual_seed(0)
    model = build_model(config)
    for p in model.text_encoder.parameters():
        p.requires_grad_(False)
    model.eval()
    with torch.no_grad():
        text = model.encode_text([s.command for s in samples])
    model.train()
    model.text_encoder.eval()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(STEPS):
        pick = rng.choice(len(samples), size=8, replace=False)
        batch = collate([samples[i] for i in pick])
        outputs = model(batch, TextFeatures(*(t[torch.from_numpy(pick)] for t in text)))
        loss = model.loss(outputs, batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    save_model(model, config, folder)
    return folder, config, model


def export_both(folder: Path) -> dict:
    """{format: folder}: the ONNX export through the node's cache, and its OpenVINO IR conversion."""
    onnx_folder = cached_export(folder, "onnx")
    return {"onnx": onnx_folder, "openvino": convert_to_openvino(onnx_folder, folder.parent / "model.openvino")}


def backends_of(trained, exported: dict) -> dict:
    _, config, model = trained
    return {"torch": TorchBackend(model, config), "onnxruntime": OnnxRuntimeBackend(exported["onnx"], threads=2),
            "openvino": OpenVINOBackend(exported["openvino"], threads=2)}


def keyframe_batches(dataroot: Path, config: dict, reference) -> list:
    """[(keyframe token, grouped batch of all its commands, ``reference``'s grounding)] of every val keyframe."""
    from training.data.builder import build_dataset
    from training.data.grouped import keyframe_groups, load_group

    dataset = build_dataset(config, "val", dataroot=dataroot)
    batches = [(g[0].sample_token, collate_grouped([g])) for g in (load_group(dataset, k)
                                                                  for k in keyframe_groups(dataset))]
    return [(token, batch, ground(reference, batch)) for token, batch in batches]


@pytest.fixture(scope="module")
def export_dataroot(tmp_path_factory) -> Path:
    """A simulated dataroot with ~37 val keyframes (the conftest one has 10 val commands)."""
    out = tmp_path_factory.mktemp("export_sim") / "dataroot"
    subprocess.run([sys.executable, "-m", "training.sim", "--out", str(out), "--train", "40", "--val", "160",
                    "--workers", "2", "-q"], check=True, cwd=REPO, timeout=900)
    return out


@pytest.fixture(scope="module")
def trained(export_dataroot, tmp_path_factory):
    """(checkpoint dir, config, model) of the tiny mssg_sim (the paper's order, word attention) with the spatial prior
    (model.spatial_prior) and candidate re-ranking (model.rerank), so that the graph has them too."""
    config = tiny_config(export_dataroot)
    config["model"]["spatial_prior"] = {"basis": 4, "hidden": 8}
    config["model"]["rerank"] = {"candidates": 8, "dim": 16, "heads": 2, "layers": 1}
    trained = train_tiny(config, export_dataroot, tmp_path_factory.mktemp("trained") / "model")
    assert trained[2].spatial_prior.mixture.weight.abs().max() > 0  # trained away from its zero start
    return trained


@pytest.fixture(scope="module")
def exported(trained):
    folders = export_both(trained[0])
    assert folders["onnx"] == cache_folder(trained[0], "onnx") and folders["onnx"].parent.name == "model.export-onnx"
    return folders


@pytest.fixture(scope="module")
def backends(trained, exported):
    return backends_of(trained, exported)


@pytest.fixture(scope="module")
def val_batches(export_dataroot, trained, backends):
    return keyframe_batches(export_dataroot, trained[1], backends["torch"])


@pytest.fixture(scope="module")
def painted_backends(export_dataroot, tmp_path_factory):
    """The main job's model (mssg_paint_sim: late fusion, word attention, attribute grounding on painted points),
    tiny, trained and exported."""
    config = tiny_config(export_dataroot, "mssg_paint_sim.yaml")
    config["model"]["attributes"]["painted_channels"] = 8
    trained = train_tiny(config, export_dataroot, tmp_path_factory.mktemp("painted") / "model")
    return backends_of(trained, export_both(trained[0]))


@pytest.fixture(scope="module")
def painted_val_batches(export_dataroot, painted_backends):
    return keyframe_batches(export_dataroot, painted_backends["torch"].config, painted_backends["torch"])


def assert_same(reference: dict, out: dict, where: str) -> None:
    ref_boxes, boxes = reference["boxes"].numpy().astype(np.float64), out["boxes"].numpy().astype(np.float64)
    np.testing.assert_array_equal(out["index"].numpy(), reference["index"].numpy(), err_msg=f"{where}: argmax cell")
    np.testing.assert_allclose(boxes[:, :6], ref_boxes[:, :6], rtol=0, atol=1e-3, err_msg=f"{where}: box (m)")
    yaw = np.angle(np.exp(1j * (boxes[:, 6] - ref_boxes[:, 6])))
    np.testing.assert_allclose(yaw, 0.0, atol=1e-3, err_msg=f"{where}: yaw (rad)")
    np.testing.assert_allclose(out["scores"].numpy(), reference["scores"].numpy(), rtol=0, atol=1e-4,
                               err_msg=f"{where}: score")


def ground(backend, batch):
    text = backend.encode_text(batch["commands"])
    return backend.coder.decode_grounding(backend.head_maps(batch, text))


# ----------------------------------------------------------------------------------------------- parity


@pytest.mark.parametrize("name", ["onnxruntime", "openvino"])
def test_backend_equals_torch_on_the_real_sweep(name, backends, nuscenes_samples_dir):
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    assert len(points) == 34_688
    commands = ["the car in front of us", "park behind the white truck on the right", "the pedestrian"]
    batch = collate([GroundingSample(command_token=f"c{i}", command=c, points=points) for i, c in enumerate(commands)])
    assert_same(ground(backends["torch"], batch), ground(backends[name], batch), f"{name}, real sweep")


@pytest.mark.parametrize("name", ["onnxruntime", "openvino"])
def test_backend_equals_torch_on_simulated_val_keyframes(name, backends, val_batches):
    assert len(val_batches) >= 30
    for token, batch, reference in val_batches:  # one cloud, all its commands (the text rows broadcast)
        assert_same(reference, ground(backends[name], batch), f"{name}, keyframe {token}")


def test_the_trained_heatmaps_are_not_flat(backends, val_batches):
    """The parity above means something only away from ties: the argmax beats the runner-up cell clearly."""
    torch_backend = backends["torch"]
    for _, batch, _ in val_batches[:5]:
        maps = torch_backend.head_maps(batch, torch_backend.encode_text(batch["commands"]))
        top2 = maps["heatmap"].flatten(1).topk(2, dim=1).values
        assert (top2[:, 0] - top2[:, 1]).min() > 1e-3, "heatmap argmax nearly tied: train the fixture longer"


@pytest.mark.parametrize("name", ["onnxruntime", "openvino"])
def test_the_main_jobs_painted_model_equals_torch_on_the_real_sweep_and_val_keyframes(name, painted_backends,
                                                                                       painted_val_batches,
                                                                                       nuscenes_samples_dir):
    """Attribute grounding on painted points is in the frame graph: the real sweep painted from its real JPEG
    (points behind the camera and outside the head's grid included), and every simulated val keyframe."""
    from models.inputs import paint_points
    from training.data.nuscenes import read_image

    info = json.loads(next(nuscenes_samples_dir.glob("*_info.json")).read_text())["data_list"][0]
    cam = info["images"]["CAM_FRONT"]
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    painted = paint_points(points, read_image(nuscenes_samples_dir / cam["img_path"], "real"),
                           np.array(cam["lidar2cam"]), np.array(cam["cam2img"]), (1600, 900))
    commands = ["the white car in front of us", "park behind the black truck on the right", "the red car"]
    batch = collate([GroundingSample(command_token=f"c{i}", command=c, points=painted)
                     for i, c in enumerate(commands)])
    torch_backend, backend = painted_backends["torch"], painted_backends[name]
    assert_same(ground(torch_backend, batch), ground(backend, batch), f"{name}, painted real sweep")
    black = painted.copy()
    black[:, 5:] = 0.0
    blind = collate([GroundingSample(command_token=f"c{i}", command=c, points=black) for i, c in enumerate(commands)])
    text = backend.encode_text(commands)
    change = (backend.head_maps(batch, text)["heatmap"] - backend.head_maps(blind, text)["heatmap"]).abs().max()
    assert change > 1e-3, "the painted colours do not reach the exported heatmap"
    assert len(painted_val_batches) >= 30
    for token, batch, reference in painted_val_batches:
        assert_same(reference, ground(backend, batch), f"{name}, painted keyframe {token}")
    maps = torch_backend.head_maps(batch, torch_backend.encode_text(batch["commands"]))
    top2 = maps["heatmap"].flatten(1).topk(2, dim=1).values
    assert (top2[:, 0] - top2[:, 1]).min() > 1e-3, "heatmap argmax nearly tied: train the fixture longer"


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="OpenVINO fuses attention on x86 CPUs")
@pytest.mark.parametrize("commands", [1, 3])
def test_window_attention_is_one_fused_kernel_on_openvino(commands, tmp_path):
    """The engine graph's window attention (4D, padding mask) runs in OpenVINO's fused attention kernel: no MatMul
    or Softmax node of its own (the 5D form ran as three nodes, 1.2x the time), and equals the torch block."""
    import openvino as ov

    from models.export import _graph_modules, _onnx_export
    from models.wsa import WindowAttention

    torch.manual_seed(0)
    attn = WindowAttention(32, 2, 8).eval()
    graph = _graph_modules()[2](attn, (20, 12)).eval()  # padded to 24 x 16
    x = torch.randn(commands, 20, 12, 32)
    _onnx_export(graph, (x,), ["x"], ["y"], {}, tmp_path / "attention.onnx")
    compiled = ov.Core().compile_model(ov.convert_model(str(tmp_path / "attention.onnx")), "CPU",
                                       {"INFERENCE_PRECISION_HINT": "f32"})
    layers = {op.get_rt_info()["layerType"].astype(str) for op in compiled.get_runtime_model().get_ordered_ops()}
    assert not layers & {"MatMul", "Softmax"}, sorted(layers)
    with torch.no_grad():
        np.testing.assert_allclose(compiled(x.numpy())[0], attn(x).numpy(), rtol=0, atol=1e-5)


@pytest.mark.parametrize("commands", [1, 3])
def test_the_engine_wsa_on_tokens_equals_the_torch_wsa(commands, tmp_path):
    """The frame graph's WSA (3D tokens, the engine attention) equals ``models.wsa.WSA`` on both engines, on a grid
    the windows pad on both axes, with a full Mix-FFN conv."""
    import onnxruntime
    import openvino as ov

    from models.export import _graph_modules, _onnx_export
    from models.wsa import WSA

    torch.manual_seed(0)
    wsa = WSA(32, num_blocks=2, num_heads=2, window_size=8, mlp_conv="full").eval()
    graph = _graph_modules()[3](wsa, (20, 13)).eval()
    x = torch.randn(commands, 32, 20, 13)
    _onnx_export(graph, (x,), ["x"], ["y"], {}, tmp_path / "wsa.onnx")
    with torch.no_grad():
        expected = wsa(x).numpy()
    session = onnxruntime.InferenceSession(str(tmp_path / "wsa.onnx"), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"x": x.numpy()})[0], expected, rtol=0, atol=1e-5)
    compiled = ov.Core().compile_model(ov.convert_model(str(tmp_path / "wsa.onnx")), "CPU",
                                       {"INFERENCE_PRECISION_HINT": "f32"})
    np.testing.assert_allclose(compiled(x.numpy())[0], expected, rtol=0, atol=1e-5)


def test_text_graph_and_tokenizer_equal_torch(backends):
    torch_backend = backends["torch"]
    long_command = "drive up to the " + "very " * 80 + "red car"  # truncated to max_length tokens
    commands = ["the car in front of us", "Stop next to the guy in the yellow JACKET!", "caf\u00e9 au lait van",
                long_command]
    for name in ("onnxruntime", "openvino"):
        backend = backends[name]
        for command in commands:
            ids, mask = backend.tokenizer.ids(command)
            reference = torch_backend.tokenizer([command], truncation=True, max_length=torch_backend.max_length)
            assert ids[0].tolist() == reference["input_ids"][0] and mask[0].tolist() == reference["attention_mask"][0]
            text, expected = backend.encode_text([command]), torch_backend.encode_text([command])
            np.testing.assert_allclose(text.pooled, expected.pooled.numpy(), atol=1e-4)
            np.testing.assert_allclose(text.tokens, expected.tokens.numpy(), atol=1e-4)
            assert text.mask.tolist() == expected.mask.tolist()


def test_manifest_describes_the_graphs(exported, trained):
    manifest = read_manifest(exported["onnx"])
    assert manifest["format"] == "onnx" and manifest["config"]["model"] == trained[1]["model"]
    frame = manifest["graphs"]["frame"]
    assert list(frame["inputs"]) == ["voxels", "voxel_mask", "voxel_coords", "text_pooled", "text_tokens", "text_mask"]
    assert frame["inputs"]["text_tokens"]["shape"][:2] == ["commands", "words"]  # word attention's token inputs
    assert frame["inputs"]["voxels"]["shape"][0] == "pillars"  # the point count is dynamic
    assert list(frame["outputs"]) == ["heatmap", "offset", "z", "size", "rot"]
    assert list(manifest["graphs"]["text"]["outputs"]) == ["text_pooled", "text_tokens", "text_mask"]
    assert manifest["source"]["weights_sha256"].startswith(exported["onnx"].name)
    assert read_manifest(exported["openvino"])["graphs"]["frame"]["file"] == "frame.xml"


def test_empty_cloud_grounds_on_every_backend(backends):
    far = np.full((5, 5), 500.0, np.float32)  # every point outside the grid: the one padding pillar
    batch = collate([GroundingSample(command_token="e", command="the car", points=far)])
    reference = ground(backends["torch"], batch)
    for name in ("onnxruntime", "openvino"):
        assert_same(reference, ground(backends[name], batch), f"{name}, empty cloud")


# ----------------------------------------------------------------------------------------------- the node's path


def test_core_grounds_with_each_backend_and_reuses_the_export_cache(trained, exported, nuscenes_samples_dir):
    from lidar_grounding_ros import messages
    from lidar_grounding_ros.core import GrounderCore, GrounderParams
    from lidar_grounding_ros.pointcloud2 import array_to_cloud

    folder = trained[0]
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    types = messages.rosbags_types()
    msg = array_to_cloud(points, messages.make_header(types, 1, "LIDAR_TOP"), ("x", "y", "z", "intensity", "ring"),
                         types=types)
    results = {}
    before = sorted(p.name for p in cache_folder(folder, "onnx").parent.iterdir())
    for name, path in (("torch", folder), ("onnxruntime", folder), ("openvino", exported["openvino"])):
        core = GrounderCore.from_checkpoint(path, params=GrounderParams(), backend=name, num_threads=2)
        core.front_camera_filter = False
        assert core.backend.name == name
        core.set_command("the car in front of us")
        assert "the car in front of us" in core._text_cache  # encoded when the command arrived
        results[name] = core.ground(msg)
    assert sorted(p.name for p in cache_folder(folder, "onnx").parent.iterdir()) == before  # reused, not re-exported
    for name in ("onnxruntime", "openvino"):
        np.testing.assert_allclose(results[name].box, results["torch"].box, atol=1e-3)
        assert abs(results[name].score - results["torch"].score) < 1e-4


def test_the_cache_exports_in_a_child_process_and_its_errors_reach_the_caller(trained, tmp_path):
    """A node that exports on start keeps only what serving needs: the exporter's packages (and its graphs) stay
    in a child. A checkpoint that cannot load fails in the caller with the error load_model gives."""
    from models.checkpoint import load_model

    copy, broken = tmp_path / "model", tmp_path / "broken"
    shutil.copytree(trained[0], copy)
    shutil.copytree(trained[0], broken)
    child = ("import sys; from models.export import cached_export; cached_export(sys.argv[1], 'onnx'); "
             "print(sorted({'onnx', 'onnxscript', 'torch.onnx'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", child, str(copy)], capture_output=True, text=True, timeout=300,
                         cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert is_exported(cache_folder(copy, "onnx"))
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_model(broken)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        cached_export(broken, "onnx")
    assert not cache_folder(broken, "onnx").exists()


def test_exported_runtime_needs_no_spconv_transformers_or_training(exported, nuscenes_samples_dir):
    child = r"""
import json, sys
import numpy as np
from models.backends import load_backend
from models.inputs import GroundingSample, collate
backend = load_backend(sys.argv[1], sys.argv[2], threads=2)
points = np.fromfile(sys.argv[3], dtype=np.float32).reshape(-1, 5)
out = backend.predict(collate([GroundingSample(command_token="t", command="the car", points=points)]))
heavy = ("spconv", "cumm", "transformers", "training", "nuscenes", "matplotlib", "shapely")
print(json.dumps({"loaded": sorted({m.split(".")[0] for m in sys.modules} & set(heavy)),
                  "box": out["boxes"][0].tolist()}))
"""
    for name, folder in (("onnxruntime", exported["onnx"]), ("openvino", exported["openvino"])):
        out = subprocess.run([sys.executable, "-c", child, str(folder), name, str(nuscenes_samples_dir / SWEEP)],
                             capture_output=True, text=True, timeout=300, cwd=REPO,
                             env=dict(os.environ, PYTHONPATH=str(REPO)))
        assert out.returncode == 0, out.stderr[-3000:]
        report = json.loads(out.stdout.strip().splitlines()[-1])
        assert report["loaded"] == [], f"{name} imported {report['loaded']}"
        assert np.isfinite(report["box"]).all()


# ----------------------------------------------------------------------------------------------- refusals, CLI


def test_voxelnet_gbd_and_image_checkpoints_are_refused_with_the_reason(tmp_path):
    from training.config import load_config
    from training.export import main

    for name, reason in (("mssg_talk2car.yaml", "spconv"), ("gbd_gru_sim.yaml", "GBD"),
                         ("mssg_img_sim.yaml", "image branch"), ("detector_sim.yaml", "only MSSG")):
        config = load_config(name)
        with pytest.raises(ExportError, match=reason):
            exportable(config)
        folder = tmp_path / name
        folder.mkdir()
        (folder / "config.json").write_text(json.dumps(config))
        assert main(["--checkpoint", str(folder), "--format", "onnx", "--out", str(tmp_path / "out")]) == 2
        assert not (tmp_path / "out").exists()
    gru = load_config("mssg_sim.yaml")
    gru["model"]["text_encoder"] = {"type": "gru"}
    with pytest.raises(ExportError, match="Bi-GRU"):
        exportable(gru)
    with pytest.raises(Exception, match="exported folder"):
        load_backend(tmp_path / "nothing-here", "onnxruntime")


def test_export_cli_writes_a_loadable_folder(trained, tmp_path, capsys):
    from training.export import main

    out = tmp_path / "cli.onnx"
    assert main(["--checkpoint", str(trained[0]), "--format", "onnx", "--out", str(out)]) == 0
    assert {"manifest.json", "tokenizer.json", "text.onnx", "frame.onnx"} <= {p.name for p in out.iterdir()}
    assert main(["--checkpoint", str(trained[0]), "--format", "onnx", "--out", str(out)]) == 2  # not empty
    assert "not an empty folder" in capsys.readouterr().err
    assert main(["--checkpoint", str(tmp_path / "missing"), "--format", "onnx", "--out", str(tmp_path / "x")]) == 2


def test_node_starts_on_an_exported_backend_and_refuses_an_unknown_one(exported, ros_env, tmp_path):
    """The grounder process: -p backend:=openvino with an exported folder starts (warm-up on that backend);
    an unknown backend, or torch with an exported folder, exits 2 with the reason."""
    import signal
    import time

    log_path = tmp_path / "node.log"
    with open(log_path, "w") as log:
        node = subprocess.Popen([sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", "-p",
                                 f"model_path:={exported['openvino']}", "-p", "backend:=openvino", "-p",
                                 "num_threads:=1"], cwd=REPO, env=ros_env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "warm-up prediction" not in log_path.read_text() and node.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        text = log_path.read_text()
        assert "warm-up prediction" in text, text[-3000:]
        assert "on openvino" in text and "CPU f32" in text, text[-3000:]
    finally:
        os.killpg(node.pid, signal.SIGINT)
        node.wait(timeout=30)
    folder = f"model_path:={exported['onnx']}"
    for args, expected in ((["-p", folder, "-p", "backend:=tensorrt"], "backend must be one of"),
                           (["-p", folder], "is an exported folder")):
        done = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", *args], cwd=REPO,
                              env=ros_env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and expected in done.stderr, done.stdout + done.stderr
