"""Grounding backends: one interface over torch eager, ONNX Runtime and OpenVINO, for the node and the benchmark.

Every backend turns a grounding batch (``models.inputs.collate`` / ``collate_grouped``) and the commands' text
features into the head maps of ``MSSG.forward`` (``heatmap`` logits, ``offset``, ``z``, ``size``, ``rot`` as
torch tensors); the caller decodes them with the one shared ``CenterGridCoder.decode_grounding`` (so a
heatmap prior applies to every backend alike):

    backend = load_backend("runs/mssg/model", "onnxruntime", threads=2)   # or an exported folder
    text = backend.encode_text(["the red car on the left"])               # once per command
    maps = backend.head_maps(collate([sample]), text)                      # once per cloud
    out = backend.coder.decode_grounding(maps)                              # boxes, scores, index

- ``torch``: the checkpoint's MSSG (``MSSG.encode_text`` / ``MSSG.forward(batch, text)``); any device.
- ``onnxruntime`` / ``openvino``: an exported folder (``models.export``): the tokenizer (``tokenizers``),
  numpy voxelisation (:class:`PillarVoxelizer`), the text graph once per command and the frame graph once per
  cloud, on the CPU. They import neither spconv nor transformers; torch only for the shared decode (a few ops on
  the head maps) and the batch format. OpenVINO runs with ``INFERENCE_PRECISION_HINT`` f32 (it would pick bf16
  on CPUs with AMX / AVX512-BF16). A checkpoint given to them is exported once into a cache folder beside it
  (``models.export.cached_export``: ``MODEL.export-<format>/<hash>``).
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

BACKENDS = ("torch", "onnxruntime", "openvino")
_FORMAT_OF = {"onnxruntime": "onnx", "openvino": "openvino"}


class BackendError(ValueError):
    """A backend that cannot run this model (or is not installed); the message says why."""


# --------------------------------------------------------------------------------------------- preprocessing


class PillarVoxelizer:
    """numpy twin of ``models.point_encoders.Voxelizer`` for pillars, in the dense PointPillars layout.

    Points (N, C) float32 -> ``voxels`` (P, Np, F) float32 (the point channels, intensity scaled, padding zeros),
    ``voxel_mask`` (P, Np) float32 (1 for a real point) and ``voxel_coords`` (P, 2) int64 (row, column of the
    BEV canvas). The same float32 arithmetic picks the same cells as the torch Voxelizer, and the same first
    ``max_points_per_voxel`` points of each pillar in input order. With no point in range, one padding
    pillar at row ``ny`` (outside the canvas, which the frame graph drops) keeps every shape non-empty.
    """

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float], max_points_per_voxel: int,
                 point_channels: Sequence[int], intensity_scale: float, grid_size: Sequence[int]):
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        self.voxel_size = [float(v) for v in voxel_size]
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.point_channels = [int(c) for c in point_channels]
        self.intensity_scale = float(intensity_scale)
        self.grid_size = [int(v) for v in grid_size]
        if self.grid_size[2] != 1:
            raise BackendError(f"PillarVoxelizer needs one voxel along z, got grid {self.grid_size}")
        self._lo = np.asarray(self.point_cloud_range[:3], dtype=np.float32)
        self._size = np.asarray(self.voxel_size, dtype=np.float32)
        self._grid = np.asarray(self.grid_size, dtype=np.int64)

    @classmethod
    def from_torch(cls, voxelizer) -> "PillarVoxelizer":
        return cls(voxelizer.point_cloud_range, voxelizer.voxel_size, voxelizer.max_points_per_voxel,
                   voxelizer.point_channels, voxelizer.intensity_scale, voxelizer.grid_size)

    @classmethod
    def from_manifest(cls, spec: dict) -> "PillarVoxelizer":
        return cls(spec["point_cloud_range"], spec["voxel_size"], spec["max_points_per_voxel"],
                   spec["point_channels"], spec["intensity_scale"], spec["grid_size"])

    @property
    def num_point_features(self) -> int:
        return len(self.point_channels)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        points = np.asarray(points)
        need = max(self.point_channels) + 1
        if points.ndim != 2 or points.shape[1] < need:
            raise ValueError(f"points must be (N, >={need}) for point_channels {self.point_channels}, "
                             f"got {points.shape}")
        feats = points[:, self.point_channels].astype(np.float32)  # a copy, in the model's channel order
        if feats.shape[1] > 3:
            feats[:, 3] /= np.float32(self.intensity_scale)
        cell = np.floor((feats[:, :3] - self._lo) / self._size).astype(np.int64)
        inside = ((cell >= 0) & (cell < self._grid)).all(axis=1)
        feats, cell = feats[inside], cell[inside]
        nx, ny, _ = self.grid_size
        np_max = self.max_points_per_voxel
        if len(feats) == 0:
            return (np.zeros((1, np_max, feats.shape[1]), np.float32), np.zeros((1, np_max), np.float32),
                    np.array([[ny, 0]], dtype=np.int64))
        key = cell[:, 1] * nx + cell[:, 0]
        unique_keys, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        order = np.argsort(inverse, kind="stable")
        first = np.cumsum(counts) - counts
        rank = np.empty_like(inverse)
        rank[order] = np.arange(len(order)) - first[inverse[order]]
        keep = rank < np_max
        voxels = np.zeros((len(unique_keys), np_max, feats.shape[1]), np.float32)
        mask = np.zeros((len(unique_keys), np_max), np.float32)
        voxels[inverse[keep], rank[keep]] = feats[keep]
        mask[inverse[keep], rank[keep]] = 1.0
        coords = np.stack([unique_keys // nx, unique_keys % nx], axis=1).astype(np.int64)
        return voxels, mask, coords


class PaintedCells:
    """numpy twin of ``models.attributes.PaintedColourBEV``'s point inputs, for the exported frame graph.

    Painted points (N, C) -> ``painted`` (N, 4) float32 (r, g, b, z / 4) and ``painted_cells`` (N,) int64: each
    point's flat cell on the head's grid (row * w + column, the same float32 floor as the torch module), ``h * w``
    for a point outside it (a cell the graph drops, as the torch module drops the point)."""

    def __init__(self, columns: Sequence[int], origin: Sequence[float], cell_size: Sequence[float],
                 shape: Sequence[int]):
        self.columns = [int(c) for c in columns]
        self.origin = [float(v) for v in origin][:2]
        self.cell_size = [float(v) for v in cell_size][:2]
        self.shape = [int(v) for v in shape]

    @classmethod
    def from_manifest(cls, spec: dict) -> "PaintedCells":
        return cls(spec["columns"], spec["origin"], spec["cell_size"], spec["shape"])

    def to_manifest(self) -> dict:
        return {"columns": self.columns, "origin": self.origin, "cell_size": self.cell_size, "shape": self.shape}

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.asarray(points)
        need = max(self.columns) + 1
        if points.ndim != 2 or points.shape[1] < need:
            raise ValueError(f"points must be (N, >={need}) with r, g, b in columns {self.columns} "
                             f"(data.paint_points), got {points.shape}")
        h, w = self.shape
        xy = points[:, :2].astype(np.float32)
        col = np.floor((xy[:, 0] - np.float32(self.origin[0])) / np.float32(self.cell_size[0])).astype(np.int64)
        row = np.floor((xy[:, 1] - np.float32(self.origin[1])) / np.float32(self.cell_size[1])).astype(np.int64)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        cells = np.where(inside, row * w + col, h * w).astype(np.int64)
        features = np.concatenate([points[:, self.columns], points[:, 2:3] / 4.0], axis=1).astype(np.float32)
        return features, cells


class TextTokenizer:
    """The checkpoint's fast tokenizer from its ``tokenizer.json`` (the ``tokenizers`` package, no transformers),
    truncated to ``max_length`` tokens as the torch text encoder's. Called like a transformers tokenizer for the
    node's truncation check (``tokenizer(text, truncation=True, max_length=..., return_offsets_mapping=True)``)."""

    def __init__(self, path, max_length: int):
        from tokenizers import Tokenizer

        self.max_length = int(max_length)
        self._tokenizer = Tokenizer.from_file(str(path))
        self._tokenizer.no_padding()
        self._tokenizer.enable_truncation(self.max_length)

    def ids(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """(input_ids (1, T), attention_mask (1, T)) int64 of one command."""
        encoding = self._tokenizer.encode(text)
        return (np.asarray([encoding.ids], dtype=np.int64), np.asarray([encoding.attention_mask], dtype=np.int64))

    def __call__(self, text: str, truncation: bool = True, max_length: Optional[int] = None,
                 return_offsets_mapping: bool = False, **_):
        if not truncation or (max_length is not None and int(max_length) != self.max_length):
            raise NotImplementedError("TextTokenizer truncates to the model's max_length only")
        encoding = self._tokenizer.encode(text)
        out = {"input_ids": list(encoding.ids), "attention_mask": list(encoding.attention_mask)}
        if return_offsets_mapping:
            out["offset_mapping"] = [tuple(o) for o in encoding.offsets]
        return out


# --------------------------------------------------------------------------------------------- backends


class TorchBackend:
    """The checkpoint's MSSG in torch eager: ``encode_text`` = ``MSSG.encode_text``, ``head_maps`` = ``forward``."""

    name = "torch"

    def __init__(self, model, config: Optional[dict] = None, device: str = "cpu"):
        if not hasattr(model, "encode_text") or not hasattr(model, "coder"):
            raise BackendError(f"{type(model).__name__} is not a single-shot grounder (MSSG): the grounding backends "
                               "need head maps (GBD and the detector run offline, with training.evaluate)")
        self.model = model
        self.config = config or {}
        self.device = device
        self.coder = model.coder
        self.tokenizer = model.tokenizer
        self.max_length = int(model.text_encoder.max_length)
        self.uses_image = getattr(model, "image_branch", None) is not None

    def encode_text(self, commands: Sequence[str]):
        import torch

        with torch.no_grad():
            return self.model.encode_text(list(commands))

    def head_maps(self, batch: dict, text) -> dict:
        import torch

        with torch.no_grad():
            return self.model(batch, text)

    def predict(self, batch: dict, logit_bonus=None, text=None) -> dict:
        """``MSSG.predict``: head maps (``text`` = cached :meth:`encode_text`, else computed) + the shared decode."""
        return self.model.predict(batch, logit_bonus, text)

    def describe(self) -> str:
        return f"torch {self.device}"


class ExportedBackend:
    """Shared part of the ONNX Runtime and OpenVINO backends: tokenizer, voxelisation, batching, output tensors."""

    name = "exported"

    def __init__(self, folder, threads: int = 0):
        from models.export import TOKENIZER, read_manifest

        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        self.config = self.manifest["config"]
        self.threads = int(threads)
        self.voxelizer = PillarVoxelizer.from_manifest(self.manifest["voxelizer"])
        painted = self.manifest.get("painted")  # attribute grounding on painted points
        self.painter = None if painted is None else PaintedCells.from_manifest(painted)
        text = self.manifest["text_encoder"]
        self.max_length = int(text["max_length"])
        self.tokenizer = TextTokenizer(self.folder / text.get("tokenizer", TOKENIZER), self.max_length)
        self.uses_image = False
        grid = self.manifest["grid"]
        self._coder = None
        self._grid = grid
        self._text_lock, self._frame_lock = threading.Lock(), threading.Lock()
        graphs = self.manifest["graphs"]
        self._text = self._load(self.folder / graphs["text"]["file"])
        self._frame = self._load(self.folder / graphs["frame"]["file"])

    @property
    def coder(self):
        if self._coder is None:  # the shared decode (torch), built from the manifest's grid
            from models.heads import CenterGridCoder

            lo = self._grid["origin"]
            self._coder = CenterGridCoder([lo[0], lo[1], 0.0, 0.0, 0.0, 0.0], self._grid["cell_size"])
        return self._coder

    # subclasses: _load(path) -> graph, _run(graph, inputs: dict) -> list of numpy outputs (fresh arrays)
    def _load(self, path: Path):
        raise NotImplementedError

    def _run(self, graph, inputs: dict) -> list:
        raise NotImplementedError

    def encode_text(self, commands: Sequence[str]):
        """TextFeatures of numpy arrays: pooled (B, C), tokens (B, T, C) zero-padded, mask (B, T) bool; one text
        graph run per command (unpadded, as the torch encoder reads a single command)."""
        from models.text_encoders import TextFeatures

        rows = []
        for command in commands:
            ids, mask = self.tokenizer.ids(command)
            with self._text_lock:
                rows.append(self._run(self._text, {"input_ids": ids, "attention_mask": mask}))
        if len(rows) == 1:
            pooled, tokens, mask = rows[0]
            return TextFeatures(pooled, tokens, mask.astype(bool))
        length = max(r[1].shape[1] for r in rows)
        tokens = np.zeros((len(rows), length, rows[0][1].shape[2]), np.float32)
        mask = np.zeros((len(rows), length), bool)
        for i, (_, t, m) in enumerate(rows):
            tokens[i, : t.shape[1]], mask[i, : m.shape[1]] = t[0], m[0]
        return TextFeatures(np.concatenate([r[0] for r in rows]), tokens, mask)

    def predict(self, batch: dict, logit_bonus=None, text=None) -> dict:
        """As ``MSSG.predict``: the head maps of :meth:`head_maps`, decoded by ``CenterGridCoder.decode_grounding``."""
        if text is None:
            text = self.encode_text(batch["commands"])
        return self.coder.decode_grounding(self.head_maps(batch, text), logit_bonus)

    def head_maps(self, batch: dict, text) -> dict:
        """Head maps (torch tensors, B commands) of a grouped or ungrouped batch: the frame graph once per cloud
        with the text vectors of that cloud's commands."""
        import torch

        from models.inputs import grounding_inputs

        # a batch's images are not read: exported graphs have no image branch (models.export refuses such checkpoints)
        points, commands, cloud_index = grounding_inputs(batch)
        pooled = _numpy(text.pooled, np.float32)
        words = "text_tokens" in self.manifest["graphs"]["frame"]["inputs"]  # model.fusion.word_attention
        if words:
            tokens, token_mask = _numpy(text.tokens, np.float32), _numpy(text.mask, bool)
        if pooled.shape[0] != len(commands):
            raise ValueError(f"text features have {pooled.shape[0]} rows for {len(commands)} commands")
        index = np.arange(len(commands)) if cloud_index is None else cloud_index.cpu().numpy()
        parts: list = [None] * len(commands)
        for c, cloud in enumerate(points):
            rows = np.flatnonzero(index == c)
            if len(rows) == 0:
                continue
            cloud = _numpy(cloud)
            voxels, mask, coords = self.voxelizer(cloud)
            inputs = {"voxels": voxels, "voxel_mask": mask, "voxel_coords": coords,
                      "text_pooled": np.ascontiguousarray(pooled[rows])}
            if words:
                inputs["text_tokens"] = np.ascontiguousarray(tokens[rows])
                inputs["text_mask"] = np.ascontiguousarray(token_mask[rows])
            if self.painter is not None:
                inputs["painted"], inputs["painted_cells"] = self.painter(cloud)
            with self._frame_lock:
                outputs = self._run(self._frame, inputs)
            for j, row in enumerate(rows):
                parts[row] = [o[j] for o in outputs]
        from models.export import HEAD_OUTPUTS

        return {name: torch.from_numpy(np.stack([p[k] for p in parts])) for k, name in enumerate(HEAD_OUTPUTS)}


def _numpy(value, dtype=None) -> np.ndarray:
    """A torch tensor or numpy array -> numpy (of ``dtype``; None keeps its own): clouds and text features come as
    either."""
    return np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=dtype)


class OnnxRuntimeBackend(ExportedBackend):
    name = "onnxruntime"

    def _load(self, path: Path):
        if path.suffix != ".onnx":
            raise BackendError(f"backend onnxruntime needs an ONNX export (python -m training.export --format onnx); "
                               f"{self.folder} holds {path.name}")
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise BackendError("backend onnxruntime needs the onnxruntime package: pip install '.[onnx]'") from e
        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        # no busy-waiting between ops: on a shared CPU spinning threads cost more than they save (median frame
        # 85-89 ms instead of 119-122 ms with spinning, on the lite config with the machine under load)
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def _run(self, graph, inputs: dict) -> list:
        return graph.run(None, inputs)

    def describe(self) -> str:
        import onnxruntime as ort

        return f"onnxruntime {ort.__version__} CPU, {self.threads or 'default'} threads, {self.folder}"


class OpenVINOBackend(ExportedBackend):
    """OpenVINO CPU in f32. The frame graph is compiled for static shapes, the pillar count padded up to a power of
    two (>= 256) with padding pillars (which land on the canvas row the graph drops): 20-25 % faster than its
    dynamic-shape compile on the lite config; each new (pillars, commands, token bucket) shape compiles once
    (~0.5 s)."""

    name = "openvino"
    MIN_PILLAR_BUCKET = 256
    WORD_BUCKET = 16

    def _compile(self, model, what: str):
        config = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": "1"}
        if self.threads > 0:
            config["INFERENCE_NUM_THREADS"] = str(self.threads)
        compiled = self._core.compile_model(model, "CPU", config)
        precision = str(compiled.get_property("INFERENCE_PRECISION_HINT"))
        if "32" not in precision:
            raise BackendError(f"OpenVINO compiled {what} with inference precision {precision}, not f32")
        return compiled, compiled.create_infer_request()

    def _load(self, path: Path):
        try:
            import openvino as ov
        except ImportError as e:
            raise BackendError("backend openvino needs the openvino package: pip install '.[openvino]'") from e
        if not hasattr(self, "_core"):
            self._core = ov.Core()
        model = self._core.read_model(str(path))
        static = "voxels" in {name for port in model.inputs for name in port.get_names()}
        return {"path": path, "dynamic": None if static else self._compile(model, path.name), "static": {}}

    def _run(self, graph, inputs: dict) -> list:
        if graph["dynamic"] is not None:  # the text graph (dynamic token count)
            compiled, request = graph["dynamic"]
        else:
            inputs = self._pad_words(self._pad_points(self._pad_pillars(inputs)))
            shapes = {name: list(value.shape) for name, value in inputs.items()}
            key = tuple(tuple(shape) for shape in shapes.values())  # the shapes it is compiled for
            if key not in graph["static"]:
                model = self._core.read_model(str(graph["path"]))
                model.reshape(shapes)
                graph["static"][key] = self._compile(model, f"{graph['path'].name} for {len(inputs['voxels'])} "
                                                            "pillars")
            compiled, request = graph["static"][key]
        request.infer(inputs)
        return [np.array(request.get_output_tensor(i).data) for i in range(len(compiled.outputs))]  # copies

    def _pad_words(self, inputs: dict) -> dict:
        """Word attention's token axis padded up to a multiple of WORD_BUCKET (masked tokens: exact), so commands
        of similar length share one compiled shape."""
        if "text_tokens" not in inputs:
            return inputs
        tokens, mask = inputs["text_tokens"], inputs["text_mask"]
        pad = (-tokens.shape[1]) % self.WORD_BUCKET
        if not pad:
            return inputs
        return {**inputs, "text_tokens": np.pad(tokens, ((0, 0), (0, pad), (0, 0))),
                "text_mask": np.pad(mask, ((0, 0), (0, pad)))}

    def _pad_pillars(self, inputs: dict) -> dict:
        pillars = len(inputs["voxels"])
        bucket = max(self.MIN_PILLAR_BUCKET, 1 << int(np.ceil(np.log2(max(pillars, 1)))))
        if bucket == pillars:
            return inputs
        pad = bucket - pillars
        voxels, mask, coords = inputs["voxels"], inputs["voxel_mask"], inputs["voxel_coords"]
        filler = np.array([[self.voxelizer.grid_size[1], 0]], dtype=np.int64)  # row ny: outside the canvas
        return {**inputs, "voxels": np.concatenate([voxels, np.zeros((pad, *voxels.shape[1:]), voxels.dtype)]),
                "voxel_mask": np.concatenate([mask, np.zeros((pad, mask.shape[1]), mask.dtype)]),
                "voxel_coords": np.concatenate([coords, np.repeat(filler, pad, axis=0)])}

    def _pad_points(self, inputs: dict) -> dict:
        """Painted points padded up to a power of two (>= MIN_PILLAR_BUCKET) with black points in the cell the
        graph drops (exact), so clouds of similar size share one compiled shape."""
        if "painted" not in inputs:
            return inputs
        painted, cells = inputs["painted"], inputs["painted_cells"]
        bucket = max(self.MIN_PILLAR_BUCKET, 1 << int(np.ceil(np.log2(max(len(painted), 1)))))
        pad = bucket - len(painted)
        if not pad:
            return inputs
        h, w = self.painter.shape
        return {**inputs, "painted": np.concatenate([painted, np.zeros((pad, painted.shape[1]), painted.dtype)]),
                "painted_cells": np.concatenate([cells, np.full(pad, h * w, cells.dtype)])}

    def describe(self) -> str:
        import openvino as ov

        return f"openvino {ov.get_version()} CPU f32, {self.threads or 'default'} threads, {self.folder}"


EXPORTED_BACKENDS = {"onnxruntime": OnnxRuntimeBackend, "openvino": OpenVINOBackend}


def as_backend(model, config: Optional[dict] = None, device: str = "cpu"):
    """A backend as is (anything with ``head_maps``); a torch MSSG wrapped in :class:`TorchBackend`."""
    return model if hasattr(model, "head_maps") else TorchBackend(model, config, device)


def check_backend(name: str) -> str:
    if name not in BACKENDS:
        raise BackendError(f"backend must be one of {list(BACKENDS)}, got {name!r}")
    return name


def load_backend(model_path, backend: str = "torch", device: str = "cpu", threads: int = 0, log=None):
    """``model_path`` (a checkpoint directory, or for the exported backends also an exported folder) -> a backend.

    The exported backends export a checkpoint once into ``models.export.cache_folder`` (needs the exporter's
    packages: torch, onnx, onnxscript, + openvino for IR) and then load only the exported folder.
    """
    from models.export import cached_export, is_exported

    check_backend(backend)
    path = Path(model_path).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint directory {path} does not exist (model_path takes a checkpoint or an "
                                "exported folder)")
    if backend == "torch":
        if is_exported(path):
            raise BackendError(f"{path} is an exported folder: backend torch needs the checkpoint "
                               "(config.json + model.safetensors)")
        from models.checkpoint import load_config_of, load_model

        config = load_config_of(path)
        return TorchBackend(load_model(path, device=device), config, device)
    if device != "cpu":
        raise BackendError(f"backend {backend} runs on the CPU here; got device {device!r} (use backend torch "
                           "for a GPU)")
    folder = path if is_exported(path) else cached_export(path, _FORMAT_OF[backend], log=log)
    return EXPORTED_BACKENDS[backend](folder, threads)
