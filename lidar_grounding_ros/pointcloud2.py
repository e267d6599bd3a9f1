"""sensor_msgs/PointCloud2 <-> numpy, vectorised.

The cloud's byte layout (field offsets and datatypes, ``point_step``, ``row_step`` with padding at
row ends, ``height > 1``, ``is_bigendian``) becomes one numpy structured dtype over a strided view of
``msg.data``, so reading a field is a single vectorised gather instead of a per-point loop. The common
layout of packed native float32 channels is read as one strided view (no per-field work at all).

Both rclpy messages and rosbags messages work (only attributes are read); ``array_to_cloud`` builds
whichever kind ``types`` names (see ``lidar_grounding_ros.messages``).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

# sensor_msgs/PointField datatype constants -> numpy type codes (without byte order).
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
DATATYPE_NAMES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32", 7: "FLOAT32",
                  8: "FLOAT64"}
FLOAT32 = 7
DEFAULT_FIELDS = ("x", "y", "z", "intensity", "ring")
REQUIRED_FIELDS = ("x", "y", "z")


class CloudError(ValueError):
    """A PointCloud2 whose layout is inconsistent or lacks what the grounder needs."""


def cloud_dtype(fields, point_step: int, is_bigendian: bool) -> np.dtype:
    """The structured dtype of one point: named fields at their offsets, itemsize ``point_step``."""
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in DATATYPES:
            raise CloudError(f"field {f.name!r} has unknown datatype {f.datatype} (PointField knows 1..8)")
        if f.name in names:
            raise CloudError(f"field {f.name!r} appears twice")
        count = max(int(f.count), 1)
        base = np.dtype(order + DATATYPES[f.datatype])
        end = int(f.offset) + base.itemsize * count
        if end > point_step:
            raise CloudError(f"field {f.name!r} ({DATATYPE_NAMES[f.datatype]} x{count} at offset {f.offset}) "
                             f"ends at byte {end}, beyond point_step {point_step}")
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def cloud_points(msg) -> np.ndarray:
    """A zero-copy ``(height, width)`` structured view of ``msg.data`` (row padding skipped by strides)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if point_step <= 0 and height * width > 0:
        raise CloudError(f"point_step is {point_step}")
    dtype = cloud_dtype(msg.fields, point_step, bool(msg.is_bigendian))
    if row_step < width * point_step:
        raise CloudError(f"row_step {row_step} is smaller than width x point_step = {width} x {point_step}")
    if data.size != row_step * height:
        raise CloudError(f"data has {data.size} bytes, expected row_step x height = {row_step} x {height} "
                         f"= {row_step * height} (width {width}, point_step {point_step})")
    if height * width == 0:
        return np.zeros((height, width), dtype=dtype)
    return np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))


def _float32_block(dtype: np.dtype, names: Sequence[str]) -> int | None:
    """Offset of ``names`` when they are consecutive native float32 scalars (one strided copy reads them)."""
    first = None
    for i, name in enumerate(names):
        ftype, offset = dtype.fields[name][:2]
        if ftype.shape or ftype.kind != "f" or ftype.itemsize != 4 or not ftype.isnative:
            return None
        if first is None:
            first = offset
        if offset != first + 4 * i:
            return None
    return first


def cloud_to_array(msg, fields: Sequence[str] = DEFAULT_FIELDS, missing: str = "error") -> np.ndarray:
    """Read ``fields`` of every finite point as ``(N, len(fields))`` float32, in the order given.

    Points with a NaN/Inf in any requested channel are dropped (organised clouds mark empty returns
    so). ``x``, ``y``, ``z`` must exist; another requested field that the cloud lacks raises, or is
    filled with zeros when ``missing="zeros"`` (e.g. a driver that publishes no ``ring``).
    When the channels are packed native float32 and every point is finite, the result is a view of
    ``msg.data`` (no copy): copy it before writing into it.
    """
    fields = tuple(fields)
    structured = cloud_points(msg)
    present = structured.dtype.names or ()
    lacking = [name for name in fields if name not in present]
    required = [name for name in lacking if name in REQUIRED_FIELDS or missing != "zeros"]
    if required:
        raise CloudError(f"cloud lacks field(s) {required}; it has {list(present)}")
    for name in fields:
        if name in present and structured.dtype.fields[name][0].shape:
            raise CloudError(f"field {name!r} has count {structured.dtype.fields[name][0].shape[0]}; "
                             "only scalar fields can be read as a channel")
    height, width = structured.shape
    n = height * width
    block = _float32_block(structured.dtype, fields) if not lacking else None
    if block is not None and n:
        # Native float32 channels side by side in each point: one strided view, no per-field work.
        # It is zero-copy when the points are packed (point_step = 4 C, no row padding).
        data = np.frombuffer(msg.data, dtype=np.uint8)
        view = np.ndarray((height, width, len(fields)), dtype=np.float32, buffer=data, offset=block,
                          strides=(int(msg.row_step), int(msg.point_step), 4))
        out = view.reshape(n, len(fields))
    else:
        out = np.zeros((n, len(fields)), dtype=np.float32)
        grid = out.reshape(height, width, len(fields))
        for column, name in enumerate(fields):  # a loop over channels, each one vectorised
            if name in present:
                grid[..., column] = structured[name]
    finite = np.isfinite(out)
    if finite.all():
        return out
    # Row mask by and-ing columns: ~10x faster than finite.all(axis=1) on a (N, 5) array, and
    # np.compress gathers rows ~5x faster than boolean indexing.
    keep = finite[:, 0].copy()
    for column in range(1, len(fields)):
        keep &= finite[:, column]
    return np.compress(keep, out, axis=0)


def array_to_cloud(points: np.ndarray, header, fields: Sequence[str] = DEFAULT_FIELDS, types=None,
                   datatypes: Sequence[int] | None = None, is_bigendian: bool = False,
                   point_step: int | None = None, height: int = 1, row_step: int | None = None):
    """Pack ``(N, C)`` ``points`` into a PointCloud2 (rclpy message unless ``types`` says rosbags).

    Defaults give the dense float32 layout every driver and RViz reads. ``datatypes`` (PointField
    constants per field), ``is_bigendian``, a padded ``point_step``, ``height > 1`` (N must divide)
    and a padded ``row_step`` make any other layout, e.g. to test readers.
    """
    from lidar_grounding_ros.messages import rclpy_types

    types = types or rclpy_types()
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != len(fields):
        raise ValueError(f"points must be (N, {len(fields)}) for fields {list(fields)}, got {points.shape}")
    datatypes = list(datatypes) if datatypes is not None else [FLOAT32] * len(fields)
    if len(datatypes) != len(fields):
        raise ValueError(f"{len(datatypes)} datatypes for {len(fields)} fields")
    order = ">" if is_bigendian else "<"
    offsets, offset = [], 0
    for datatype in datatypes:
        if datatype not in DATATYPES:
            raise ValueError(f"unknown PointField datatype {datatype}")
        offsets.append(offset)
        offset += np.dtype(DATATYPES[datatype]).itemsize
    point_step = offset if point_step is None else int(point_step)
    if point_step < offset:
        raise ValueError(f"point_step {point_step} is smaller than the packed fields ({offset} bytes)")
    n = points.shape[0]
    if height < 1 or n % height:
        raise ValueError(f"{n} points do not split into {height} rows")
    width = n // height
    row_step = width * point_step if row_step is None else int(row_step)
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} is smaller than width x point_step = {width * point_step}")
    dtype = np.dtype({"names": list(fields), "formats": [order + DATATYPES[d] for d in datatypes],
                      "offsets": offsets, "itemsize": point_step})
    buffer = np.zeros(row_step * height, dtype=np.uint8)
    if n:
        rows = np.ndarray((height, width), dtype=dtype, buffer=buffer, strides=(row_step, point_step))
        for column, name in enumerate(fields):
            rows[name] = points[:, column].reshape(height, width)
    point_fields = [types.PointField(name=name, offset=off, datatype=d, count=1)
                    for name, off, d in zip(fields, offsets, datatypes)]
    return types.PointCloud2(header=header, height=height, width=width, fields=point_fields,
                             is_bigendian=bool(is_bigendian), point_step=point_step, row_step=row_step,
                             data=types.u8(buffer.tobytes()), is_dense=True)
