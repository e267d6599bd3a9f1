"""Correct CPU kernels for spconv 2.3's native sparse convolution (imported by models.point_encoders).

spconv 2.3.8's CPU path (gather -> mm -> scatter_add through its C++ ``gather_cpu`` /
``scatter_add_cpu``) returns wrong features for strided ``SparseConv3d`` as soon as torch runs more
than one intra-op thread (measured: 0.6 absolute error on outputs of magnitude 0.7 versus a dense
``conv3d`` with 2 threads, exact with 1), and its backward asks ``torch.cuda`` for a stream, which
raises on a CPU-only torch. Here the same gather -> mm -> scatter-add is done with torch ops
(``index_select`` / ``mm`` / ``index_add_``) for CPU tensors; spconv still builds the index pairs,
and CUDA tensors keep spconv's own kernels. ``test_models.py`` checks both against dense conv3d.
"""
from __future__ import annotations

import torch
from cumm.tensorview.gemm import Activation
from spconv import constants as _constants
from spconv.pytorch import ops as _ops

_original_conv = _ops.indice_conv
_original_conv_backward = _ops.indice_conv_backward


def _pair_counts(indice_pair_num: torch.Tensor, kv: int, subm: bool) -> list[int]:
    counts = indice_pair_num.cpu().tolist()
    if subm:  # spconv stores the counts of the first half of a submanifold kernel only (it is symmetric)
        counts = [counts[kv - i - 1] if i > kv // 2 else counts[i] for i in range(kv)]
    return counts


def _kernel_view(filters: torch.Tensor) -> torch.Tensor:
    """KRSC filters (C_out, *kernel, C_in) -> (C_out, kv, C_in)."""
    return filters.reshape(filters.shape[0], -1, filters.shape[-1])


def indice_conv(features, filters, indice_pairs, indice_pair_num, num_activate_out, inverse=False, subm=False,
                **options):
    fused = options.get("bias") is not None or options.get("act_type", Activation.None_) != Activation.None_
    if features.is_cuda or fused:  # spconv fuses bias/activation on CUDA only; its CPU path rejects them
        return _original_conv(features, filters, indice_pairs, indice_pair_num, num_activate_out, inverse, subm,
                              **options)
    weights = _kernel_view(filters)
    kv = weights.shape[1]
    pair_in, pair_out = indice_pairs[int(inverse)].long(), indice_pairs[int(not inverse)].long()
    if subm:
        out = features @ weights[:, kv // 2].T
    else:
        out = features.new_zeros(num_activate_out, weights.shape[0])
    for k, n in enumerate(_pair_counts(indice_pair_num, kv, subm)):  # loop over kernel offsets, not points
        if n <= 0 or (subm and k == kv // 2):
            continue
        out.index_add_(0, pair_out[k, :n], features.index_select(0, pair_in[k, :n]) @ weights[:, k].T)
    return out


def indice_conv_backward(features, filters, out_bp, indice_pairs, indice_pair_num, inverse=False, subm=False,
                         **options):
    if features.is_cuda:
        return _original_conv_backward(features, filters, out_bp, indice_pairs, indice_pair_num, inverse, subm,
                                       **options)
    weights = _kernel_view(filters)
    kv = weights.shape[1]
    pair_in, pair_out = indice_pairs[int(inverse)].long(), indice_pairs[int(not inverse)].long()
    out_bp = out_bp.contiguous()
    d_weights = torch.zeros_like(weights)
    if subm:
        d_weights[:, kv // 2] = out_bp.T @ features
        d_features = out_bp @ weights[:, kv // 2]
    else:
        d_features = torch.zeros_like(features)
    for k, n in enumerate(_pair_counts(indice_pair_num, kv, subm)):
        if n <= 0 or (subm and k == kv // 2):
            continue
        inputs = features.index_select(0, pair_in[k, :n])
        grads = out_bp.index_select(0, pair_out[k, :n])
        d_weights[:, k] = grads.T @ inputs
        d_features.index_add_(0, pair_in[k, :n], grads @ weights[:, k])
    return d_features, d_weights.reshape(filters.shape)


if not _constants.ALL_WEIGHT_IS_KRSC or _constants.FILTER_HWIO:
    raise ImportError("models.spconv_cpu expects spconv's KRSC filter layout (spconv 2.3); this spconv uses another")
_ops.indice_conv = indice_conv
_ops.indice_conv_backward = indice_conv_backward
