"""Export a pillars MSSG checkpoint to ONNX / OpenVINO IR: two graphs, a tokenizer and a manifest.

    python -m training.export --checkpoint RUN/model --format onnx --out DIR     # the CLI over export_checkpoint

What runs where (the exported backends, ``models.backends``):

- **Tokenizer** (python, the ``tokenizers`` package; no transformers, no torch): the checkpoint's
  ``tokenizer.json``, truncated to ``text_encoder.max_length`` as the torch model does.
- **text graph** (``text.onnx`` / ``text.xml``), once per command: ``input_ids`` (B, T) int64 and
  ``attention_mask`` (B, T) int64 -> ``text_pooled`` (B, C) (the [CLS] vector the fusion reads),
  ``text_tokens`` (B, T, C) and ``text_mask`` (B, T) bool (what a word-level head reads).
- **Voxelisation** (numpy, ``models.backends.PillarVoxelizer``): range filter, pillar index, the first
  ``max_points_per_voxel`` points of each pillar in input order, as ``models.point_encoders.Voxelizer``
  (``torch.unique`` + a stable rank do not map onto ONNX / OpenVINO operators cleanly). Output: the dense
  PointPillars layout ``voxels`` (P, Np, F) float32, ``voxel_mask`` (P, Np) float32 and ``voxel_coords``
  (P, 2) int64 (row, column); P (the pillar count, so the point count) is dynamic.
- **frame graph** (``frame.onnx`` / ``frame.xml``), once per cloud: ``voxels``, ``voxel_mask``,
  ``voxel_coords`` and ``text_pooled`` (B, C) -> pillar feature net (offsets to the pillar mean and
  centre, linear + BN + ReLU, masked max), scatter to the BEV canvas, BEV backbone, fusion, WSA, head:
  ``heatmap`` (B, 1, H, W) logits, ``offset``, ``z``, ``size``, ``rot`` (the maps of ``MSSG.forward``).
  B commands share the cloud (the text vector broadcasts over the one BEV map). With
  ``model.fusion.word_attention`` it also takes the text graph's ``text_tokens`` (B, W, C) and ``text_mask``
  (B, W) bool (W dynamic; the commands' tokens zero-padded to the longest, the padding masked). With attribute
  grounding on painted points (``model.attributes.painted_columns``, the main job's ``mssg_paint_sim``) it takes
  the tokens too (the attribute text head pools them) and ``painted`` (N, 4) float32 (each point's r, g, b, z / 4)
  with ``painted_cells`` (N,) int64 (its flat cell on the head's grid, ``h * w`` outside it), from numpy
  (``models.backends.PaintedCells``); N (every point of the cloud) is dynamic. Inside the graph: the colour
  map (point net, ScatterElements max to the cells, max-pool) and the attribute score added to the heatmap.
  With ``model.spatial_prior`` the command's prior over the cells (from the tokens) is added to the heatmap in the
  graph.
  With ``model.rerank`` the candidate re-ranking runs last in the graph (TopK of the peaks, gather, the small
  transformer, ScatterElements back), on the tokens too.
- **Decoding** (torch, ``CenterGridCoder.decode_grounding``), after the graph and shared with the torch
  backend, so a heatmap prior (``logit_bonus``) applies to every backend alike.

Not exportable (``ExportError``, a ValueError, naming the reason): VoxelNet (spconv sparse 3D convolutions
have no ONNX / OpenVINO operator; retrain with pillars), GBD and the detector (not single-shot grounders:
proposals, RoI pooling and NMS), MSSG + Img and attribute grounding on its map (the image branch is not exported
yet), a Bi-GRU text encoder (torch.export fixes its token count).

Files of an exported folder: ``manifest.json`` (format, graphs with input/output names, dtypes and shapes,
the voxelizer and grid, the config it came from, the source weights' hash, tool versions),
``tokenizer.json``, and the graphs (``*.onnx``, or ``*.xml`` + ``*.bin`` for OpenVINO IR in f32).
The exporter needs torch, onnx and onnxscript (``.[onnx]``), plus openvino for IR (``.[openvino]``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Optional

MANIFEST = "manifest.json"
TOKENIZER = "tokenizer.json"
EXPORT_VERSION = 1  # the folder's interface (manifest, graph inputs and outputs): readers refuse another
GRAPH_REVISION = 2  # how the graphs compute it (2: WSA on tokens); in the cache key, so a cache re-exports
FORMATS = ("onnx", "openvino")
OPSET = 18
FRAME_INPUTS = ("voxels", "voxel_mask", "voxel_coords", "text_pooled")
FRAME_WORD_INPUTS = ("text_tokens", "text_mask")  # also, with model.fusion.word_attention or model.attributes
FRAME_PAINTED_INPUTS = ("painted", "painted_cells")  # also, with model.attributes.painted_columns
TEXT_INPUTS = ("input_ids", "attention_mask")
TEXT_OUTPUTS = ("text_pooled", "text_tokens", "text_mask")
HEAD_OUTPUTS = ("heatmap", "offset", "z", "size", "rot")


def frame_word_inputs(config: dict) -> tuple:
    """The frame graph's token inputs for ``config``: FRAME_WORD_INPUTS with word attention, attribute grounding (its
    text head attention-pools the tokens), the spatial prior (it does too) or candidate re-ranking (it attends to them),
    else none."""
    model = config.get("model") or {}
    needs_words = ((model.get("fusion") or {}).get("word_attention") or model.get("attributes") is not None
                   or model.get("rerank") is not None or model.get("spatial_prior") is not None)
    return FRAME_WORD_INPUTS if needs_words else ()


def frame_painted_inputs(config: dict) -> tuple:
    """The frame graph's painted-point inputs for ``config``: FRAME_PAINTED_INPUTS with attribute grounding on
    painted points (``model.attributes.painted_columns``), else none."""
    return FRAME_PAINTED_INPUTS if ((config.get("model") or {}).get("attributes") or {}).get("painted_columns") else ()


class ExportError(ValueError):
    """This checkpoint cannot be exported; the message says why (bad input: exit code 2)."""


def exportable(config: dict) -> None:
    """Raise :class:`ExportError` naming the reason when ``config`` (a checkpoint's) is not an exportable MSSG."""
    model = config.get("model") if isinstance(config, dict) else None
    if not isinstance(model, dict):
        raise ExportError("the checkpoint config has no 'model' section")
    kind = model.get("type", "mssg")
    if kind == "gbd":
        raise ExportError("GBD checkpoints are not exported: GBD is detect-then-match (a CenterPoint detector's "
                          "proposals, NMS and RoI pooling, then text matching), only single-shot MSSG pillars "
                          "checkpoints are; run GBD with backend torch")
    if kind != "mssg":
        raise ExportError(f"model.type {kind!r} is not exported: only MSSG (pillars) checkpoints are")
    encoder = (model.get("point_encoder") or {}).get("type")
    if encoder == "voxelnet":
        raise ExportError("VoxelNet checkpoints are not exported: their point encoder is spconv sparse 3D "
                          "convolution, which has no ONNX / OpenVINO operator (and spconv has no ONNX export); "
                          "use a pillars config (e.g. mssg_lite_talk2car.yaml) or backend torch")
    if encoder != "pillars":
        raise ExportError(f"model.point_encoder.type {encoder!r} is not exported: only pillars")
    if model.get("image_encoder") is not None:
        raise ExportError("MSSG + Img (model.image_encoder) is not exported yet: the image branch and its "
                          "pseudo-cube lifting run only with backend torch (painted points, data.paint_points with "
                          "model.attributes.painted_columns, bring the camera's colour to an exportable model; "
                          "attribute grounding on the image branch needs that branch)")
    # model.aux_detection is a train-only head that predict never runs: exported without it
    text = (model.get("text_encoder") or {}).get("type")
    if text == "gru":
        raise ExportError("model.text_encoder.type 'gru' is not exported: torch.export unrolls the Bi-GRU over a fixed "
                          "token count (no dynamic command length); use a bert text encoder or backend torch")
    if text != "bert":
        raise ExportError(f"model.text_encoder.type {text!r} is not exported (bert only)")


def weights_hash(model_dir) -> str:
    """sha256 of a checkpoint's weights and config (the export cache key)."""
    from models.checkpoint import CONFIG_FILE, WEIGHTS_FILE

    digest = hashlib.sha256(f"export-v{EXPORT_VERSION}-r{GRAPH_REVISION}".encode())
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        with open(Path(model_dir) / name, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def is_exported(folder) -> bool:
    return (Path(folder) / MANIFEST).is_file()


def read_manifest(folder) -> dict:
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {folder} is not an exported model folder")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    if manifest.get("export_version") != EXPORT_VERSION or manifest.get("format") not in FORMATS:
        raise ValueError(f"{path}: export_version {manifest.get('export_version')} / format "
                         f"{manifest.get('format')!r} is not one this code reads (version {EXPORT_VERSION}, "
                         f"formats {list(FORMATS)}); export the checkpoint again")
    return manifest


# --------------------------------------------------------------------------------------------- graphs


def _graph_modules():
    """The torch wrappers that become the graphs (defined lazily: importing this module needs no torch)."""
    import torch
    from torch import nn

    from models.text_encoders import POOLINGS

    class TextGraph(nn.Module):
        """(input_ids, attention_mask) -> (pooled, tokens, mask): the BERT text encoder's ``encode`` on ids."""

        def __init__(self, encoder):
            super().__init__()
            self.encoder = encoder

        def forward(self, input_ids, attention_mask):
            hidden = self.encoder.bert(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
            mask = attention_mask.bool()
            return POOLINGS[self.encoder.pooling](hidden, mask), hidden, mask

    class WindowAttentionGraph(nn.Module):
        """``models.wsa.WindowAttention`` on a fixed grid, written for the engines: the padding mask is a constant
        additive one (0 / -inf, every window has a real key) instead of scaled_dot_product_attention's exported
        boolean mask and NaN guard (a Where over every attention weight), and the attention is 4D (the windows of
        every command on one batch axis): OpenVINO's CPU plugin fuses a 4D MatMul -> Softmax -> MatMul into one
        kernel, and ran the 5D one as three nodes."""

        def __init__(self, attn, grid_shape):
            super().__init__()
            self.qkv, self.proj, self.num_heads, self.window = attn.qkv, attn.proj, attn.num_heads, attn.window
            h, w = int(grid_shape[0]), int(grid_shape[1])
            s = self.window
            self.pad_h, self.pad_w = (-h) % s, (-w) % s
            hp, wp = h + self.pad_h, w + self.pad_w
            valid = (torch.arange(hp) < h)[:, None] & (torch.arange(wp) < w)[None, :]
            valid = valid.view(hp // s, s, wp // s, s).permute(0, 2, 1, 3).reshape(-1, s * s)  # (windows, s*s)
            mask = torch.zeros(valid.shape).masked_fill(~valid, float("-inf"))[:, None, None, :]
            self.register_buffer("mask", mask, persistent=False)  # (windows, 1, 1, s*s): keys only
            self.padded = bool(self.pad_h or self.pad_w)

        def forward(self, x):
            b, h, w, c = x.shape
            s, heads = self.window, self.num_heads
            if self.padded:
                x = torch.nn.functional.pad(x, (0, 0, 0, self.pad_w, 0, self.pad_h))
            hp, wp = h + self.pad_h, w + self.pad_w
            n = (hp // s) * (wp // s)
            windows = x.reshape(b, hp // s, s, wp // s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(b * n, s * s, c)
            qkv = self.qkv(windows).reshape(b * n, s * s, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0], qkv[1], qkv[2]  # (B * windows, heads, s*s, d)
            scores = torch.matmul(q * (float(c // heads) ** -0.5), k.transpose(-1, -2))
            if self.padded:
                scores = scores + self.mask.repeat(b, 1, 1, 1)
            out = torch.matmul(torch.softmax(scores, dim=-1), v)
            out = self.proj(out.transpose(1, 2).reshape(b * n, s * s, c))
            out = out.reshape(b, hp // s, wp // s, s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, c)
            return out[:, :h, :w]

    class WSAGraph(nn.Module):
        """``models.wsa.WSA`` on a fixed grid, written for the engines: the blocks run on 3D tokens (B, H*W, C)
        (the map is taken to tokens once, at the entry), with ``WindowAttentionGraph`` for the attention. On 4D
        (B, H, W, C) maps OpenVINO's CPU plugin took W for a channel axis and put layout copies around the residual
        adds and LayerNorms of the first block (11 % of the lite frame graph's time)."""

        def __init__(self, wsa, grid_shape):
            super().__init__()
            self.blocks = wsa.blocks  # norms and Mix-FFNs used as they are; their attention is not called
            self.attentions = nn.ModuleList([WindowAttentionGraph(block.attn, grid_shape) for block in wsa.blocks])

        def forward(self, x):
            b, c, h, w = x.shape
            tokens = x.flatten(2).transpose(1, 2)
            for block, attention in zip(self.blocks, self.attentions):
                u = tokens + attention(tokens.reshape(b, h, w, c)).reshape(b, h * w, c)
                mlp = block.mlp
                hidden = mlp.fc1(block.norm1(u))
                hidden = mlp.conv(hidden.transpose(1, 2).reshape(b, -1, h, w)).flatten(2).transpose(1, 2)
                tokens = block.norm2(u + mlp.fc2(torch.nn.functional.gelu(hidden)))
            return tokens.transpose(1, 2).reshape(b, c, h, w)

    class FrameGraph(nn.Module):
        """Dense pillars + text vector -> head maps of MSSG (one cloud, B commands)."""

        def __init__(self, model):
            super().__init__()
            encoder = model.point_encoder
            voxelizer = encoder.voxelizer
            self.pfn = encoder.pfn
            self.bev_backbone, self.fusion, self.head = model.bev_backbone, model.fusion, model.head
            self.wsa = WSAGraph(model.wsa, _head_grid(model))  # same weights; the torch model is not changed
            self.attributes = model.attributes  # None, or attribute grounding on painted points (exportable())
            self.rerank = getattr(model, "rerank", None)
            self.spatial_prior = getattr(model, "spatial_prior", None)
            self.ny, self.nx = encoder.bev_shape
            self.register_buffer("range_min", voxelizer.range_min.clone(), persistent=False)
            self.register_buffer("voxel", voxelizer.voxel.clone(), persistent=False)

        def forward(self, voxels, voxel_mask, voxel_coords, text_pooled, text_tokens=None, text_mask=None,
                    painted=None, painted_cells=None):
            # voxels (P, Np, F), voxel_mask (P, Np), voxel_coords (P, 2) (row, col; row ny = the padding pillar)
            xyz = voxels[:, :, :3]
            mask = voxel_mask.unsqueeze(2)
            mean = (xyz * mask).sum(1) / mask.sum(1).clamp(min=1.0)
            col_row = voxel_coords.flip(1).to(voxels.dtype)
            centre = torch.cat([(col_row + 0.5) * self.voxel[:2] + self.range_min[:2],
                                col_row[:, :1] * 0.0 + (0.5 * self.voxel[2:] + self.range_min[2:])], dim=1)
            x = torch.cat([voxels, xyz - mean.unsqueeze(1), xyz - centre.unsqueeze(1)], dim=2)
            points_per_voxel = x.shape[1]
            pooled = x
            for i, layer in enumerate(self.pfn):
                y = layer["linear"](x)
                channels = y.shape[2]
                y = torch.relu(layer["norm"](y.reshape(-1, channels)).reshape(-1, points_per_voxel, channels))
                # ReLU >= 0 and every real pillar has a point: zeroing the padding keeps the max of the real ones
                pooled = (y * mask).amax(dim=1)
                if i < len(self.pfn) - 1:
                    x = torch.cat([y, pooled.unsqueeze(1).expand(-1, points_per_voxel, -1)], dim=2)
            flat = voxel_coords[:, 0] * self.nx + voxel_coords[:, 1]  # padding pillars land on the extra row
            canvas = pooled.new_zeros(self.ny * self.nx + self.nx, pooled.shape[1])
            canvas = canvas.index_put((flat,), pooled)
            bev = canvas[: self.ny * self.nx].reshape(1, self.ny, self.nx, -1).permute(0, 3, 1, 2)
            bev_maps = [self.bev_backbone(bev)]
            colour = None
            if self.attributes is not None:  # painted points -> colour map on the head's grid, as MSSG.forward
                h, w = bev_maps[0].shape[2:]
                colour = self.attributes.colour_map.pool_cells(painted, painted_cells, 1, h, w)
                if self.attributes.fuse_colour:
                    bev_maps.append(colour)
            words = (text_tokens, text_mask)  # (None, None) without word attention or attribute grounding
            if getattr(self.fusion, "late", False):  # WSA on the command-free map, the text product after it
                fused = self.fusion.modulate(self.wsa(self.fusion.project(bev_maps)), text_pooled, *words)
            else:
                fused = self.wsa(self.fusion(bev_maps, text_pooled, *words))
            maps = self.head(fused)
            if self.attributes is not None:  # every command reads the one cloud's colour map
                cloud_index = torch.zeros_like(text_mask[:, 0], dtype=torch.long)
                score = self.attributes(colour, text_tokens, text_mask, cloud_index)["attr_score"]
                maps["heatmap"] = maps["heatmap"] + score.to(maps["heatmap"].dtype)
            if self.spatial_prior is not None:  # the command's prior over the grid's cells, as MSSG.forward
                maps["heatmap"] = maps["heatmap"] + self.spatial_prior(text_tokens, text_mask,
                                                                       maps["heatmap"].shape[2:])
            if self.rerank is not None:
                maps["heatmap"] = self.rerank(maps["heatmap"], fused, text_tokens, text_mask)
            return tuple(maps[name] for name in HEAD_OUTPUTS)

    return TextGraph, FrameGraph, WindowAttentionGraph, WSAGraph


def _head_grid(model) -> tuple[int, int]:
    """(H, W) of the maps the WSA blocks and the head run on: the BEV backbone's output for the pillar canvas."""
    import torch

    ny, nx = model.point_encoder.bev_shape
    with torch.no_grad():
        probe = model.bev_backbone.eval()(torch.zeros(1, model.point_encoder.out_channels, ny, nx))
    return int(probe.shape[2]), int(probe.shape[3])


def _example_inputs(model):
    """Example inputs for tracing: a small random cloud through the numpy voxelizer, one short command."""
    import numpy as np
    import torch

    from models.backends import PillarVoxelizer

    voxelizer = PillarVoxelizer.from_torch(model.point_encoder.voxelizer)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(voxelizer.point_cloud_range[:3]), np.asarray(voxelizer.point_cloud_range[3:])
    n = 4096
    painter = painted_cells_of(model)
    columns = voxelizer.point_channels + (painter.columns if painter is not None else [])
    extra = max(0, max(columns) + 1 - 5)  # time lag, painted colours, ...: in [0, 1)
    points = np.concatenate([rng.uniform(lo, hi, (n, 3)), rng.uniform(0, 255, (n, 1)), rng.integers(0, 32, (n, 1)),
                             rng.uniform(0, 1, (n, extra))], axis=1).astype(np.float32)
    points = np.concatenate([points, points[: n // 2] + 0.01], axis=0)  # several points per pillar
    voxels, mask, coords = voxelizer(points)
    frame = {"voxels": voxels, "voxel_mask": mask, "voxel_coords": coords}
    if painter is not None:
        frame["painted"], frame["painted_cells"] = painter(points)
    tokens = model.tokenizer(["the car in front of us"], return_tensors="pt")
    return ({k: torch.from_numpy(v) for k, v in frame.items()},
            {"input_ids": tokens["input_ids"], "attention_mask": tokens["attention_mask"]})


def painted_cells_of(model):
    """The numpy painted-point inputs (``models.backends.PaintedCells``) of a model with attribute grounding on
    painted points, else None."""
    from models.backends import PaintedCells

    colour_map = getattr(getattr(model, "attributes", None), "colour_map", None)
    if colour_map is None:
        return None
    return PaintedCells(colour_map.columns, colour_map.origin, colour_map.cell_size, _head_grid(model))


def _onnx_export(module, args: tuple, names_in, names_out, dynamic: dict, path: Path) -> None:
    """torch.export (non-strict; a shape it had to fix fails here, instead of a silently static graph) -> ONNX."""
    import logging
    import warnings

    import onnx
    import torch

    module.eval()
    for name in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript"):
        logging.getLogger(name).setLevel(logging.ERROR)  # (the exporter's notes, e.g. torchvision ops it skips)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.export.export(module, args, dynamic_shapes=dynamic, strict=False)
        # hypot (the fusion's bev_coords range) has no ONNX translation; the value is a constant of the grid
        table = torch.export.default_decompositions()
        table[torch.ops.aten.hypot.default] = lambda a, b: torch.sqrt(a * a + b * b)
        program = program.run_decompositions(table)
        onnx_program = torch.onnx.export(program, args, dynamo=True, input_names=list(names_in),
                                         output_names=list(names_out), opset_version=OPSET, external_data=False,
                                         optimize=True, verbose=False)
    onnx_program.save(str(path), external_data=False)
    graph = onnx.load(str(path)).graph
    for graph_input in graph.input:
        for axis in dynamic.get(graph_input.name, {}):
            if not graph_input.type.tensor_type.shape.dim[axis].dim_param:
                raise RuntimeError(f"{path.name}: input {graph_input.name} axis {axis} came out static")


def _spec(shape, dtype) -> dict:
    return {"shape": list(shape), "dtype": dtype}


def export_model(model, config: dict, out_dir, fmt: str = "onnx", source: Optional[dict] = None) -> Path:
    """Write the exported folder of an in-memory MSSG ``model`` (eval mode, built from ``config``) to ``out_dir``
    (created; must not exist or be empty). Returns ``out_dir``."""
    import torch
    from torch.export import Dim

    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    exportable(config)
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty")
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    TextGraph, FrameGraph = _graph_modules()[:2]
    text_graph, frame_graph = TextGraph(model.text_encoder), FrameGraph(model)
    frame_inputs, text_inputs = _example_inputs(model)
    with torch.no_grad():  # two commands on the cloud, so the command axis is not taken for a broadcast 1
        pooled, token_states, token_mask = text_graph(**text_inputs)
        pooled = pooled.repeat(2, 1).contiguous()
    words = frame_word_inputs(config)
    word_args = (token_states.repeat(2, 1, 1).contiguous(), token_mask.repeat(2, 1).contiguous()) if words else ()
    onnx_dir = out_dir if fmt == "onnx" else Path(tempfile.mkdtemp(prefix="onnx-", dir=out_dir))
    # the text graph runs once per command (B = 1, unpadded); T up to BERT's position table
    positions = getattr(getattr(getattr(model.text_encoder, "bert", None), "config", None), "max_position_embeddings",
                        4096)
    commands, tokens, pillars = Dim("commands", min=1, max=1024), Dim("tokens", min=2, max=int(positions)), \
        Dim("pillars", min=1, max=1 << 22)
    _onnx_export(text_graph, (text_inputs["input_ids"], text_inputs["attention_mask"]), TEXT_INPUTS, TEXT_OUTPUTS,
                 {"input_ids": {1: tokens}, "attention_mask": {1: tokens}}, onnx_dir / "text.onnx")
    word_count = Dim("words", min=2, max=int(positions))
    word_dims = {name: {0: commands, 1: word_count} for name in words}
    painted = frame_painted_inputs(config)
    painted_points = Dim("points", min=1, max=1 << 24)
    frame_args = (frame_inputs["voxels"], frame_inputs["voxel_mask"], frame_inputs["voxel_coords"], pooled, *word_args,
                  *(frame_inputs[name] for name in painted))
    _onnx_export(frame_graph, frame_args, FRAME_INPUTS + words + painted, HEAD_OUTPUTS,
                 {"voxels": {0: pillars}, "voxel_mask": {0: pillars}, "voxel_coords": {0: pillars},
                  "text_pooled": {0: commands}, **word_dims, **{name: {0: painted_points} for name in painted}},
                 onnx_dir / "frame.onnx")
    versions = {"torch": torch.__version__}
    import onnx

    versions["onnx"] = onnx.__version__
    if fmt == "openvino":
        versions["openvino"] = _onnx_to_ir(onnx_dir, out_dir)
        shutil.rmtree(onnx_dir)
    suffix = "onnx" if fmt == "onnx" else "xml"
    voxelizer = model.point_encoder.voxelizer
    tokenizer_file = _save_tokenizer(model.tokenizer, out_dir)
    ny, nx = model.point_encoder.bev_shape
    with torch.no_grad():
        head = frame_graph(*frame_args)
    text_channels, point_features = int(pooled.shape[1]), int(frame_inputs["voxels"].shape[2])
    manifest = {
        "export_version": EXPORT_VERSION,
        "graph_revision": GRAPH_REVISION,
        "format": fmt,
        "graphs": {
            "text": {"file": f"text.{suffix}", "run": "once per command",
                     "inputs": {"input_ids": _spec([1, "tokens"], "int64"),
                                "attention_mask": _spec([1, "tokens"], "int64")},
                     "outputs": {"text_pooled": _spec([1, text_channels], "float32"),
                                 "text_tokens": _spec([1, "tokens", text_channels], "float32"),
                                 "text_mask": _spec([1, "tokens"], "bool")}},
            "frame": {"file": f"frame.{suffix}", "run": "once per cloud",
                      "inputs": {"voxels": _spec(["pillars", voxelizer.max_points_per_voxel, point_features],
                                                 "float32"),
                                 "voxel_mask": _spec(["pillars", voxelizer.max_points_per_voxel], "float32"),
                                 "voxel_coords": _spec(["pillars", 2], "int64"),
                                 "text_pooled": _spec(["commands", text_channels], "float32"),
                                 **({"text_tokens": _spec(["commands", "words", text_channels], "float32"),
                                     "text_mask": _spec(["commands", "words"], "bool")} if words else {}),
                                 **({"painted": _spec(["points", 4], "float32"),
                                     "painted_cells": _spec(["points"], "int64")} if painted else {})},
                      "outputs": {name: _spec(["commands", *map(int, t.shape[1:])], "float32")
                                  for name, t in zip(HEAD_OUTPUTS, head)}},
        },
        "voxelizer": {"point_cloud_range": voxelizer.point_cloud_range, "voxel_size": voxelizer.voxel_size,
                      "max_points_per_voxel": voxelizer.max_points_per_voxel,
                      "point_channels": voxelizer.point_channels, "intensity_scale": voxelizer.intensity_scale,
                      "grid_size": voxelizer.grid_size},
        "grid": {"origin": list(model.coder.origin), "cell_size": list(model.coder.cell_size),
                 "shape": [int(s) for s in head[0].shape[2:]], "pillar_shape": [ny, nx]},
        **({"painted": painted_cells_of(model).to_manifest()} if painted else {}),
        "text_encoder": {"type": (config["model"]["text_encoder"]).get("type"),
                         "max_length": int(model.text_encoder.max_length), "tokenizer": tokenizer_file},
        "opset": OPSET,
        "versions": versions,
        "source": source or {},
        "config": config,
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return out_dir


def _onnx_to_ir(onnx_dir: Path, out_dir: Path) -> str:
    """text.onnx / frame.onnx -> text.xml/.bin / frame.xml/.bin (f32 weights); returns the OpenVINO version."""
    try:
        import openvino as ov
    except ImportError as e:
        raise ExportError("--format openvino needs the openvino package: pip install '.[openvino]'") from e
    for name in ("text", "frame"):
        # f32 weights (save_model would compress them to f16 by default)
        ov.save_model(ov.convert_model(str(onnx_dir / f"{name}.onnx")), str(out_dir / f"{name}.xml"),
                      compress_to_fp16=False)
    return ov.get_version()


def convert_to_openvino(onnx_folder, out_dir) -> Path:
    """An ONNX export folder -> the same export as OpenVINO IR (no torch needed: the graphs are converted)."""
    manifest = read_manifest(onnx_folder)
    if manifest["format"] != "onnx":
        raise ExportError(f"{onnx_folder} is a {manifest['format']} export, not onnx")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=False)
    manifest["versions"]["openvino"] = _onnx_to_ir(Path(onnx_folder), out_dir)
    manifest["format"] = "openvino"
    for graph in manifest["graphs"].values():
        graph["file"] = Path(graph["file"]).with_suffix(".xml").name
    tokenizer = manifest["text_encoder"]["tokenizer"]
    shutil.copy(Path(onnx_folder) / tokenizer, out_dir / tokenizer)
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return out_dir


def _save_tokenizer(tokenizer, out_dir: Path) -> str:
    backend = getattr(tokenizer, "backend_tokenizer", None) or getattr(tokenizer, "_tokenizer", None)
    if backend is None:
        raise ExportError(f"the checkpoint's tokenizer ({type(tokenizer).__name__}) is not a fast tokenizer: no "
                          "tokenizer.json to export")
    backend.save(str(out_dir / TOKENIZER))
    return TOKENIZER


def export_checkpoint(model_dir, fmt: str, out_dir) -> Path:
    """A checkpoint directory -> an exported folder at ``out_dir``. ExportError (a ValueError) names why a
    checkpoint cannot be exported; a missing or corrupt checkpoint raises as ``load_model`` does."""
    from models.checkpoint import checkpoint_dir, load_config_of, load_model

    model_dir = checkpoint_dir(model_dir)
    config = load_config_of(model_dir)
    exportable(config)
    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"{out_dir} exists and is not an empty folder")
    model = load_model(model_dir)
    source = {"checkpoint": str(Path(model_dir).resolve()), "weights_sha256": weights_hash(model_dir)}
    # written beside the target and renamed: an interrupted export never leaves a half folder behind
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        export_model(model, config, tmp, fmt, source)
        if out_dir.exists():
            out_dir.rmdir()  # empty (checked above)
        os.rename(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def cache_folder(model_dir, fmt: str) -> Path:
    """Where the node keeps the export of a checkpoint: ``MODEL.export-<fmt>/<hash of weights + config>``."""
    model_dir = Path(model_dir).resolve()
    return model_dir.parent / f"{model_dir.name}.export-{fmt}" / weights_hash(model_dir)[:16]


def _export_in_child(model_dir, fmt: str, folder) -> Path:
    """:func:`export_checkpoint` in a spawned process. Tracing and conversion leave hundreds of MB of graphs and
    allocator arenas behind that a process never returns (a node exporting on start held 1,009 MB against 571 MB
    given the exported folder); they leave with the child. Its exceptions reach the caller with their types."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(export_checkpoint, str(model_dir), fmt, str(folder)).result()


def cached_export(model_dir, fmt: str, log=None) -> Path:
    """The export of ``model_dir`` in :func:`cache_folder`, written first when absent (atomically: into a temp
    folder beside it, then renamed, so concurrent starts and interrupted exports never leave half a folder)."""
    folder = cache_folder(model_dir, fmt)
    if is_exported(folder):
        return folder
    from models.checkpoint import load_config_of

    exportable(load_config_of(model_dir))
    if log is not None:
        log(f"exporting {model_dir} to {fmt} in {folder} (once per checkpoint)")
    try:
        _export_in_child(model_dir, fmt, folder)
    except (FileExistsError, OSError):
        if not is_exported(folder):  # not a concurrent start that exported it first: a real failure
            raise
    return folder
