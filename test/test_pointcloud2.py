"""PointCloud2 <-> numpy against an independent per-point ``struct`` oracle.

sensor_msgs_py (the reference ``read_points_numpy``) is not shipped in the ROS wheels; when it is
importable it is compared too.
"""
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_grounding_ros.messages import make_header, rclpy_types, rosbags_types, typestore
from lidar_grounding_ros.pointcloud2 import DATATYPES, CloudError, array_to_cloud, cloud_to_array

STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
RANGES = {1: (-128, 127), 2: (0, 255), 3: (-32768, 32767), 4: (0, 65535), 5: (-2**24, 2**24), 6: (0, 2**24),
          7: (-1e4, 1e4), 8: (-1e4, 1e4)}


def oracle(msg, fields):
    """Read the cloud point by point with struct, from the raw bytes and the PointField list only."""
    order = ">" if msg.is_bigendian else "<"
    layout = {f.name: f for f in msg.fields}
    data = bytes(msg.data)
    rows = []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            values = [struct.unpack_from(order + STRUCT_CODES[layout[n].datatype], data, base + layout[n].offset)[0]
                      for n in fields]
            if all(math.isfinite(v) for v in values):
                rows.append(values)
    return np.array(rows, dtype=np.float32).reshape(-1, len(fields))


def values_for(datatypes, n, rng):
    columns = []
    for d in datatypes:
        lo, hi = RANGES[d]
        if d in (7, 8):
            columns.append(rng.uniform(lo, hi, n).astype(np.float32))  # float32-exact so every type round-trips
        else:
            columns.append(rng.integers(lo, hi, n, endpoint=True).astype(np.float64))
    return np.stack(columns, axis=1) if columns else np.zeros((n, 0))


@pytest.fixture(params=["rclpy", "rosbags"])
def types(request):
    return rclpy_types() if request.param == "rclpy" else rosbags_types()


@pytest.mark.parametrize("is_bigendian", [False, True])
@pytest.mark.parametrize("datatype", sorted(DATATYPES))
def test_round_trip_every_datatype(types, datatype, is_bigendian):
    rng = np.random.default_rng(datatype)
    fields = ("x", "y", "z", "value")
    datatypes = [7, 7, 7, datatype]
    points = values_for(datatypes, 50, rng)
    msg = array_to_cloud(points, make_header(types, 5, "lidar"), fields, types=types, datatypes=datatypes,
                         is_bigendian=is_bigendian)
    assert msg.point_step == 12 + np.dtype(DATATYPES[datatype]).itemsize
    out = cloud_to_array(msg, fields)
    np.testing.assert_array_equal(out, points.astype(np.float32))
    np.testing.assert_array_equal(out, oracle(msg, fields))


@pytest.mark.parametrize("is_bigendian", [False, True])
def test_padded_point_step_row_step_and_height(types, is_bigendian):
    rng = np.random.default_rng(0)
    fields = ("x", "y", "z", "intensity", "ring")
    datatypes = [8, 7, 7, 2, 4]  # float64 x, uint8 intensity, uint16 ring: like real drivers, unaligned
    points = values_for(datatypes, 4 * 30, rng)
    msg = array_to_cloud(points, make_header(types, 5, "lidar"), fields, types=types, datatypes=datatypes,
                         is_bigendian=is_bigendian, point_step=32, height=4, row_step=32 * 30 + 24)
    assert (msg.height, msg.width, msg.row_step) == (4, 30, 984)
    out = cloud_to_array(msg, fields)
    np.testing.assert_array_equal(out, oracle(msg, fields))
    np.testing.assert_array_equal(out, points.astype(np.float32))
    # The fields come out in the order asked for, whatever their order in the cloud.
    np.testing.assert_array_equal(cloud_to_array(msg, ("ring", "x", "z")), oracle(msg, ("ring", "x", "z")))


def test_fast_path_is_zero_copy_and_strided_path_matches(types):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(100, 5)).astype(np.float32)
    msg = array_to_cloud(points, make_header(types, 5, "lidar"), types=types)
    out = cloud_to_array(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(out, points)
    # float32 block inside a padded point (Velodyne-like 32-byte points) and row padding: strided copy.
    padded = array_to_cloud(points, make_header(types, 5, "lidar"), types=types, point_step=32, height=2,
                            row_step=32 * 50 + 8)
    np.testing.assert_array_equal(cloud_to_array(padded), points)
    np.testing.assert_array_equal(cloud_to_array(padded, ("x", "y", "z")), oracle(padded, ("x", "y", "z")))


def test_nan_and_inf_points_are_dropped_not_the_cloud(types):
    points = np.arange(40, dtype=np.float32).reshape(8, 5)
    points[1, 0] = np.nan
    points[4, 2] = np.inf
    points[6, 3] = -np.inf
    msg = array_to_cloud(points, make_header(types, 5, "lidar"), types=types)
    out = cloud_to_array(msg)
    np.testing.assert_array_equal(out, points[[0, 2, 3, 5, 7]])
    np.testing.assert_array_equal(out, oracle(msg, ("x", "y", "z", "intensity", "ring")))
    all_nan = array_to_cloud(np.full((3, 5), np.nan, np.float32), make_header(types, 5, "l"), types=types)
    assert cloud_to_array(all_nan).shape == (0, 5)


def test_empty_cloud(types):
    msg = array_to_cloud(np.zeros((0, 5), np.float32), make_header(types, 5, "lidar"), types=types)
    assert cloud_to_array(msg).shape == (0, 5)


def test_missing_fields(types):
    points = np.ones((4, 4), np.float32)
    msg = array_to_cloud(points, make_header(types, 5, "l"), ("x", "y", "z", "intensity"), types=types)
    with pytest.raises(CloudError, match=r"lacks field\(s\) \['ring'\]"):
        cloud_to_array(msg)
    out = cloud_to_array(msg, missing="zeros")
    np.testing.assert_array_equal(out, np.concatenate([points, np.zeros((4, 1), np.float32)], axis=1))
    no_z = array_to_cloud(points[:, :3], make_header(types, 5, "l"), ("x", "y", "intensity"), types=types)
    with pytest.raises(CloudError, match=r"lacks field\(s\) \['z'\]"):
        cloud_to_array(no_z, missing="zeros")


def test_inconsistent_layouts_are_named(types):
    points = np.ones((10, 5), np.float32)
    good = array_to_cloud(points, make_header(types, 5, "l"), types=types)
    short = types.PointCloud2(header=good.header, height=1, width=10, fields=good.fields, is_bigendian=False,
                              point_step=20, row_step=200, data=types.u8(bytes(good.data)[:-4]), is_dense=True)
    with pytest.raises(CloudError, match="data has 196 bytes, expected row_step x height"):
        cloud_to_array(short)
    narrow = types.PointCloud2(header=good.header, height=1, width=10, fields=good.fields, is_bigendian=False,
                               point_step=16, row_step=200, data=good.data, is_dense=True)
    with pytest.raises(CloudError, match=r"field 'ring' .* beyond point_step 16"):
        cloud_to_array(narrow)
    bad_row = types.PointCloud2(header=good.header, height=2, width=10, fields=good.fields, is_bigendian=False,
                                point_step=20, row_step=100, data=good.data, is_dense=True)
    with pytest.raises(CloudError, match="row_step 100 is smaller than width x point_step"):
        cloud_to_array(bad_row)
    weird = [types.PointField(name="x", offset=0, datatype=9, count=1)]
    unknown = types.PointCloud2(header=good.header, height=1, width=10, fields=weird, is_bigendian=False,
                                point_step=20, row_step=200, data=good.data, is_dense=True)
    with pytest.raises(CloudError, match="unknown datatype 9"):
        cloud_to_array(unknown)


def test_rclpy_wire_bytes_read_back_through_rosbags():
    """A cloud serialised by rclpy and deserialised by rosbags (the bag path) reads the same."""
    from rclpy.serialization import serialize_message

    points = np.random.default_rng(2).normal(size=(64, 5)).astype(np.float32)
    msg = array_to_cloud(points, make_header(rclpy_types(), 7, "LIDAR_TOP"), point_step=24, height=4,
                         row_step=24 * 16 + 4)
    back = typestore().deserialize_cdr(serialize_message(msg), "sensor_msgs/msg/PointCloud2")
    np.testing.assert_array_equal(cloud_to_array(back), points)


@settings(max_examples=40, deadline=None)
@given(datatypes=st.lists(st.sampled_from(sorted(DATATYPES)), min_size=0, max_size=4),
       is_bigendian=st.booleans(), pad=st.integers(0, 9), height=st.integers(1, 3), width=st.integers(0, 7),
       row_pad=st.integers(0, 11), seed=st.integers(0, 2**16))
def test_random_layouts_match_oracle(datatypes, is_bigendian, pad, height, width, row_pad, seed):
    types = rosbags_types()
    fields = ("x", "y", "z") + tuple(f"c{i}" for i in range(len(datatypes)))
    all_types = [7, 8, 7] + datatypes
    points = values_for(all_types, height * width, np.random.default_rng(seed))
    packed = sum(np.dtype(DATATYPES[d]).itemsize for d in all_types)
    msg = array_to_cloud(points, make_header(types, 1, "l"), fields, types=types, datatypes=all_types,
                         is_bigendian=is_bigendian, point_step=packed + pad, height=height,
                         row_step=(packed + pad) * width + row_pad)
    np.testing.assert_array_equal(cloud_to_array(msg, fields), oracle(msg, fields))


def test_against_sensor_msgs_py_when_available():
    point_cloud2 = pytest.importorskip("sensor_msgs_py.point_cloud2",
                                       reason="sensor_msgs_py is not in the ROS 2 PyPI wheels")
    points = np.random.default_rng(3).normal(size=(50, 5)).astype(np.float32)
    points[3, 1] = np.nan
    msg = array_to_cloud(points, make_header(rclpy_types(), 1, "l"), point_step=24)
    ref = point_cloud2.read_points_numpy(msg, field_names=("x", "y", "z", "intensity", "ring"), skip_nans=True)
    np.testing.assert_array_equal(cloud_to_array(msg), ref)
