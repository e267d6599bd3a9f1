"""Box geometry against independent oracles: shapely polygons for IoU, nuscenes-devkit for Box."""
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion
from shapely.geometry import Polygon

from models import boxes as B

torch.set_num_threads(2)


def shapely_ious(a: np.ndarray, b: np.ndarray):
    """Oracle (BEV IoU, 3D IoU) of two boxes from their shapely footprints, built from yaw directly."""

    def footprint(box):
        x, y, _, w, l, _, yaw = box
        c, s = math.cos(yaw), math.sin(yaw)
        local = [(l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)]
        return Polygon([(x + u * c - v * s, y + u * s + v * c) for u, v in local])

    pa, pb = footprint(a), footprint(b)
    inter = pa.intersection(pb).area
    bev = inter / (pa.area + pb.area - inter)
    dz = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    vol_inter = inter * dz
    iou3d = vol_inter / (pa.area * a[5] + pb.area * b[5] - vol_inter)
    return bev, iou3d


# Simple values make shared edges, equal centres and contained boxes likely, the hard cases for clipping.
# No subnormal floats: the oracle is wrong on them (a yaw of 5e-324 puts corners at +-1e-323, and GEOS drops a
# vertex of the intersection: 0.0775 instead of 0.1006, which this module's float32 and float64 both give).
coord = st.one_of(st.sampled_from([0.0, 1.0, -1.0, 2.0]), st.floats(-4, 4, allow_nan=False, allow_subnormal=False))
size = st.one_of(st.sampled_from([1.0, 2.0, 4.0]), st.floats(0.2, 6, allow_nan=False))
# Yaws include the exact degenerate values (multiples of 90 degrees) as well as arbitrary ones.
yaw = st.one_of(st.sampled_from([0.0, math.pi / 2, -math.pi / 2, math.pi, 3 * math.pi / 2]),
                st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False, allow_subnormal=False))
box = st.tuples(coord, coord, st.floats(-1, 1), size, size, size, yaw).map(lambda t: np.array(t, dtype=np.float64))
box_list = st.lists(box, min_size=1, max_size=6).map(np.stack)


@settings(max_examples=150, deadline=None)
@given(box_list, box_list)
def test_pairwise_iou_matches_shapely(a, b):
    bev = B.bev_iou(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    i3d = B.iou3d(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert bev.shape == i3d.shape == (len(a), len(b))
    for i in range(len(a)):
        for j in range(len(b)):
            want_bev, want_3d = shapely_ious(a[i], b[j])
            assert bev[i, j] == pytest.approx(want_bev, abs=1e-4)
            assert i3d[i, j] == pytest.approx(want_3d, abs=1e-4)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(box, box), min_size=1, max_size=8))
# Regression: a thin box spanning a square with shared, rotated edges (nearly collinear in float32).
@example([(np.array([3.0, 0, 0, 4, 4, 1, 1]), np.array([3.0, 0, 0, 4, 0.3125, 1, 1]))])
def test_paired_iou_matches_shapely_float32(pairs):
    a = np.stack([p[0] for p in pairs])
    b = np.stack([p[1] for p in pairs])
    bev = B.bev_iou_paired(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    i3d = B.iou3d_paired(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    assert bev.dtype == torch.float32 and bev.shape == (len(pairs),)
    for k, (pa, pb) in enumerate(pairs):
        want_bev, want_3d = shapely_ious(pa, pb)
        assert bev[k].item() == pytest.approx(want_bev, abs=1e-4)
        assert i3d[k].item() == pytest.approx(want_3d, abs=1e-4)


@settings(max_examples=100, deadline=None)
@given(box, st.floats(-1, 1), st.floats(-1, 1))
def test_far_from_origin_float32(b, dx, dy):
    """Boxes 50 m out (typical LiDAR range) keep float32 precision."""
    a = b.copy()
    a[:2] += 50.0
    other = a.copy()
    other[:2] += (dx, dy)
    got = B.bev_iou_paired(torch.tensor(a[None]).float(), torch.tensor(other[None]).float()).item()
    assert got == pytest.approx(shapely_ious(a, other)[0], abs=1e-4)


def test_identical_boxes_iou_one():
    b = torch.tensor([[3.0, -2.0, 0.5, 1.8, 4.5, 1.6, 0.7], [0, 0, 0, 1, 1, 1, math.pi / 2]], dtype=torch.float64)
    assert torch.allclose(B.bev_iou_paired(b, b), torch.ones(2, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(B.iou3d_paired(b, b), torch.ones(2, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(torch.diagonal(B.iou3d(b, b)), torch.ones(2, dtype=torch.float64), atol=1e-9)


def test_yaw_plus_pi_is_the_same_box():
    b = torch.tensor([[3.0, -2.0, 0.5, 1.8, 4.5, 1.6, 0.7], [1, 2, 0, 2, 5, 2, -math.pi / 2]], dtype=torch.float64)
    flipped = b.clone()
    flipped[:, 6] += math.pi
    assert torch.allclose(B.iou3d_paired(b, flipped), torch.ones(2, dtype=torch.float64), atol=1e-9)


def test_disjoint_and_touching_boxes_iou_zero():
    a = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0], [0, 0, 0, 2, 2, 2, 0], [0, 0, 0, 2, 2, 2, 0]])
    b = torch.tensor([[5.0, 0, 0, 2, 2, 2, 0.3], [2, 0, 0, 2, 2, 2, 0], [0, 0, 2, 2, 2, 2, 0]])
    assert B.bev_iou_paired(a, b)[:2].tolist() == [0.0, 0.0]  # far apart; edge-touching
    assert B.bev_iou_paired(a, b)[2].item() == pytest.approx(1.0)  # stacked: same footprint
    assert B.iou3d_paired(a, b).tolist() == [0.0, 0.0, 0.0]  # stacked boxes touch in z only


def test_contained_box_is_ratio_of_areas_and_volumes():
    outer = torch.tensor([[0.0, 0, 0, 4, 8, 4, 0.4]], dtype=torch.float64)
    inner = torch.tensor([[0.5, 0.3, 0.2, 1, 2, 1, 1.1]], dtype=torch.float64)
    assert B.bev_iou(outer, inner).item() == pytest.approx(2 / 32, abs=1e-12)
    assert B.iou3d(outer, inner).item() == pytest.approx(2 / 128, abs=1e-12)


def test_square_vs_rotated_rectangle():
    square = torch.tensor([[0.0, 0, 0, 2, 2, 1, 0]], dtype=torch.float64)
    rect = torch.tensor([[0.0, 0, 0, 1, 4, 1, math.pi / 2]], dtype=torch.float64)
    # overlap 1 (w, along x) x 2 (inside the square along y) = 2; union 4 + 4 - 2.
    assert B.bev_iou(square, rect).item() == pytest.approx(2 / 6, abs=1e-12)
    diamond = torch.tensor([[0.0, 0, 0, 2, 2, 1, math.pi / 4]], dtype=torch.float64)
    # square vs itself turned 45 degrees: octagon of area 8 (sqrt 2 - 1).
    octagon = 8 * (math.sqrt(2) - 1)
    assert B.bev_iou(square, diamond).item() == pytest.approx(octagon / (8 - octagon), abs=1e-12)


def test_numpy_in_numpy_out_and_empty_inputs():
    a = np.array([[0.0, 0, 0, 2, 2, 2, 0]])
    out = B.bev_iou(a, a)
    assert isinstance(out, np.ndarray) and out.shape == (1, 1)
    assert B.iou3d(a, np.zeros((0, 7))).shape == (1, 0)
    assert isinstance(B.corners(a), np.ndarray)


def test_bad_shapes_raise_clear_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        B.bev_iou(torch.zeros(2, 6), torch.zeros(2, 7))
    with pytest.raises(ValueError, match="as many boxes"):
        B.iou3d_paired(torch.zeros(2, 7), torch.zeros(3, 7))
    with pytest.raises(ValueError, match="points"):
        B.points_in_boxes(torch.zeros(5, 2), torch.zeros(1, 7))


def test_normalize_angle_range():
    yaw = torch.tensor([-3 * math.pi, -math.pi, 0.0, math.pi, 2 * math.pi + 0.1, -1e-20, 7.0], dtype=torch.float64)
    out = B.normalize_angle(yaw)
    assert (out >= -math.pi).all() and (out < math.pi).all()
    assert torch.allclose(torch.cos(out), torch.cos(yaw)) and torch.allclose(torch.sin(out), torch.sin(yaw))
    assert out[3].item() == pytest.approx(-math.pi)
    assert isinstance(B.normalize_angle(np.array([4.0])), np.ndarray)


def test_bev_corners_counter_clockwise_and_heading():
    b = torch.tensor([[1.0, 2.0, 0.0, 1.0, 3.0, 1.0, 2.5]], dtype=torch.float64)
    c = B.bev_corners(b)[0]
    x, y = c[:, 0], c[:, 1]
    signed_area = 0.5 * (x * torch.roll(y, -1) - torch.roll(x, -1) * y).sum()
    assert signed_area.item() == pytest.approx(3.0)  # positive = counter-clockwise, area w * l
    front = (c[0] + c[3]) / 2 - b[0, :2]  # mid-point of the front edge lies l/2 along the heading
    assert torch.allclose(front, 1.5 * torch.tensor([math.cos(2.5), math.sin(2.5)], dtype=torch.float64))


def test_openpcdet_round_trip_and_field_order():
    ours = torch.tensor([[1.0, 2.0, 3.0, 1.9, 4.6, 1.7, 0.3]])
    pcdet = B.to_openpcdet(ours)
    assert pcdet.tolist()[0] == pytest.approx([1.0, 2.0, 3.0, 4.6, 1.9, 1.7, 0.3])  # dx = l, dy = w, dz = h
    assert torch.equal(B.from_openpcdet(pcdet), ours)
    assert np.array_equal(B.from_openpcdet(B.to_openpcdet(ours.numpy())), ours.numpy())


@settings(max_examples=50, deadline=None)
@given(box)
def test_nuscenes_box_round_trip_and_corners(b):
    nb = B.to_nuscenes_box(b, name="car", score=0.5)
    assert nb.name == "car" and nb.score == 0.5
    back = B.from_nuscenes_box(nb)
    assert np.allclose(back[:6], b[:6])
    assert math.cos(back[6] - b[6]) == pytest.approx(1.0)
    # Corners against the devkit's own Box.corners() (3 x 8, ordered differently): compare as sets.
    ours = B.corners(b)
    theirs = nb.corners().T
    dist = np.linalg.norm(ours[:, None, :] - theirs[None, :, :], axis=-1)
    assert np.allclose(dist.min(axis=1), 0, atol=1e-9) and np.allclose(dist.min(axis=0), 0, atol=1e-9)


def test_from_nuscenes_box_of_a_devkit_built_box():
    """A Box built by the devkit from a quaternion (not by us) reads back its yaw and wlh."""
    q = Quaternion(axis=[0, 0, 1], angle=-2.0)
    nb = Box([4.0, -1.0, 0.8], [2.0, 5.0, 1.5], q)
    back = B.from_nuscenes_box(nb)
    assert back[:6].tolist() == pytest.approx([4.0, -1.0, 0.8, 2.0, 5.0, 1.5])
    assert back[6] == pytest.approx(-2.0)
    # The devkit's own in-box test agrees with ours on a grid of points.
    from nuscenes.utils.geometry_utils import points_in_box

    grid = np.stack(np.meshgrid(np.linspace(0, 8, 33), np.linspace(-5, 3, 33), np.linspace(-0.5, 2, 11)), -1)
    pts = grid.reshape(-1, 3)
    assert np.array_equal(B.points_in_boxes(pts, back[None])[0], points_in_box(nb, pts.T))


def test_points_in_boxes_simple():
    boxes = torch.tensor([[0.0, 0, 0, 2, 4, 2, 0], [10, 0, 0, 2, 4, 2, math.pi / 2]])
    pts = torch.tensor([[1.9, 0.9, 0.0], [0.0, 1.5, 0.0], [10.0, 1.9, 0.5], [11.5, 0.0, 0.0], [0, 0, 1.5]])
    want = torch.tensor([[True, False, False, False, False], [False, False, True, False, False]])
    assert torch.equal(B.points_in_boxes(pts, boxes), want)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_gpu_matches_cpu():
    gen = torch.Generator().manual_seed(0)
    a = torch.cat([torch.rand(300, 3, generator=gen) * 8, torch.rand(300, 3, generator=gen) * 4 + 0.3,
                   torch.rand(300, 1, generator=gen) * 7], dim=1)
    b = a[torch.randperm(300, generator=gen)] + 0.3 * torch.randn(300, 7, generator=gen).clamp(-1, 1)
    b[:, 3:6] = b[:, 3:6].abs() + 0.1
    for fn in (B.bev_iou, B.iou3d, B.bev_iou_paired, B.iou3d_paired):
        assert torch.allclose(fn(a.cuda(), b.cuda()).cpu(), fn(a, b), atol=1e-4)
    assert torch.equal(B.points_in_boxes(a.cuda(), b.cuda()).cpu(), B.points_in_boxes(a, b))


def test_chunked_evaluation_matches_unchunked(monkeypatch):
    """Large inputs are split into chunks only to bound memory: results must not change."""
    gen = torch.Generator().manual_seed(1)
    a = torch.cat([torch.rand(40, 3, generator=gen) * 5, torch.rand(40, 3, generator=gen) * 3 + 0.5,
                   torch.rand(40, 1, generator=gen) * 6], dim=1).double()
    b = a.flip(0) + 0.2
    full = (B.iou3d(a, b), B.bev_iou_paired(a, b))
    monkeypatch.setattr(B, "_PAIR_CHUNK", 7)
    assert torch.equal(B.iou3d(a, b), full[0]) and torch.equal(B.bev_iou_paired(a, b), full[1])
    assert (full[0] > 0).sum() > 40  # overlapping pairs exist, so the comparison means something


def test_subnormal_yaw_is_yaw_zero():
    """The case the oracle gets wrong (see `coord`): checked against the same boxes at yaw 0 and shapely there."""
    a = np.array([0.0, 1.375, 0.0, 1.0, 0.201171875, 1.0, 3.25])
    b = np.array([1.0, 0.0, 0.0, 4.0, 2.0, 1.0, 5e-324])
    b0 = b.copy()
    b0[6] = 0.0
    for dtype in (torch.float32, torch.float64):
        got = B.bev_iou_paired(torch.tensor(a[None]).to(dtype), torch.tensor(b[None]).to(dtype)).item()
        assert got == pytest.approx(shapely_ious(a, b0)[0], abs=1e-4)
