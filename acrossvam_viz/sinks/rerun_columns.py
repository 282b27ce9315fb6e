"""Component columns for ``send_columns`` built straight from numpy: the cells ``rr.Boxes2D.columns`` &
co. give, at a fraction of their cost.

Why: an archetype's ``columns()`` builds and validates a whole archetype per call, and
``rr.LineStrips2D`` converts every strip on its own; a clip logs ~40 such columns, and that Python
work was a third of the Rerun sink's time. Here each component batch is converted once (the boxes and
the points of one overlay share their labels, class ids and colours), trajectories go in as one flat
array, and every column is cut into rows by one offsets array. Same descriptors, arrow types and values
as the archetype path (``tests/test_sinks.py`` compares the two cell by cell).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import rerun as rr

C = rr.components
STRIP_TYPE = C.LineStrip2DBatch._ARROW_DATATYPE  # list<fixed_size_list<float not null>[2] not null>
VEC2_TYPE = C.Position2DBatch._ARROW_DATATYPE  # fixed_size_list<float not null>[2]
BLOB_TYPE = C.ImageBufferBatch._ARROW_DATATYPE  # list<uint8 not null>


def row_offsets(rows: int, per_row: int) -> np.ndarray:
    """int32 (rows + 1,) offsets: ``rows`` rows of ``per_row`` instances each."""
    return np.arange(0, rows * per_row + 1, per_row, dtype=np.int32)


def column(
    descriptor: rr.ComponentDescriptor, batch: rr.ComponentBatchLike, offsets: np.ndarray
) -> rr.ComponentColumn:
    """One component column: ``batch`` (all rows' instances, flattened) cut into rows at ``offsets``."""
    return rr.ComponentColumn(descriptor, batch, offsets=offsets)


def vec2(xy: np.ndarray) -> pa.Array:
    """float (N, 2) → arrow ``fixed_size_list<float not null>[2]`` (Position2D, HalfSize2D, Vec2D)."""
    flat = pa.array(np.ascontiguousarray(xy, np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, type=VEC2_TYPE)


def growing_strips(xy: np.ndarray) -> C.LineStrip2DBatch:
    """(T, K, 2) positions → T · K strips, row-major over (frame i, part j): part j's path over frames
    0..i (what ``[xy[: i + 1, j] for i in range(T) for j in range(K)]`` gives, in one array)."""
    t, k = xy.shape[:2]
    lengths = np.repeat(np.arange(1, t + 1), k)  # strip (i, j) holds i + 1 points
    frame = np.concatenate([np.arange(n) for n in lengths]) if t else np.zeros(0, int)
    part = np.repeat(np.tile(np.arange(k), t), lengths)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    points = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(xy[frame, part], np.float32).reshape(-1)), type=STRIP_TYPE.value_type
    )
    return C.LineStrip2DBatch(pa.ListArray.from_arrays(pa.array(offsets), points, type=STRIP_TYPE))


@dataclass(frozen=True)
class Instances:
    """Per-instance components shared by an overlay's boxes, points and trajectories (converted once)."""

    labels: C.TextBatch
    show_labels: C.ShowLabelsBatch
    class_ids: C.ClassIdBatch | None
    colors: C.ColorBatch | None

    @classmethod
    def of(
        cls, labels: Sequence[str], class_ids: np.ndarray | None = None, colors: np.ndarray | None = None
    ) -> Instances:
        """Labels (hidden: shown on hover), and class ids (N,) or colours (N, 3) where given."""
        return cls(
            labels=C.TextBatch(pa.array(labels, pa.utf8())),
            show_labels=C.ShowLabelsBatch(pa.array(np.zeros(len(labels), bool))),
            class_ids=None if class_ids is None else C.ClassIdBatch(np.asarray(class_ids, np.uint16)),
            colors=None if colors is None else C.ColorBatch(colors),
        )


def boxes_columns(centers: np.ndarray, half: np.ndarray, inst: Instances, offsets: np.ndarray) -> list:
    """``rr.Boxes2D.columns(centers, half_sizes, labels, show_labels, class_ids, colors)``, partitioned."""
    b = rr.Boxes2D
    cols = [
        column(b.descriptor_half_sizes(), C.HalfSize2DBatch(vec2(half)), offsets),
        column(b.descriptor_centers(), C.Position2DBatch(vec2(centers)), offsets),
    ]
    if inst.colors is not None:
        cols.append(column(b.descriptor_colors(), inst.colors, offsets))
    cols += [
        column(b.descriptor_labels(), inst.labels, offsets),
        column(b.descriptor_show_labels(), inst.show_labels, offsets),
    ]
    if inst.class_ids is not None:
        cols.append(column(b.descriptor_class_ids(), inst.class_ids, offsets))
    return cols


def points_columns(centers: np.ndarray, radius: float, inst: Instances, offsets: np.ndarray) -> list:
    """``rr.Points2D.columns(positions, labels, radii, show_labels, class_ids, colors)``, partitioned."""
    p = rr.Points2D
    cols = [
        column(p.descriptor_positions(), C.Position2DBatch(vec2(centers)), offsets),
        column(p.descriptor_radii(), C.RadiusBatch(np.full(len(centers), radius, np.float32)), offsets),
    ]
    if inst.colors is not None:
        cols.append(column(p.descriptor_colors(), inst.colors, offsets))
    cols += [
        column(p.descriptor_labels(), inst.labels, offsets),
        column(p.descriptor_show_labels(), inst.show_labels, offsets),
    ]
    if inst.class_ids is not None:
        cols.append(column(p.descriptor_class_ids(), inst.class_ids, offsets))
    return cols


def strips_columns(xy: np.ndarray, inst: Instances, offsets: np.ndarray) -> list:
    """``rr.LineStrips2D.columns(strips=growing trajectories, class_ids, colors)``, partitioned."""
    s = rr.LineStrips2D
    cols = [column(s.descriptor_strips(), growing_strips(xy), offsets)]
    if inst.colors is not None:
        cols.append(column(s.descriptor_colors(), inst.colors, offsets))
    if inst.class_ids is not None:
        cols.append(column(s.descriptor_class_ids(), inst.class_ids, offsets))
    return cols


def scalars_column(values: np.ndarray) -> rr.ComponentColumn:
    """``rr.Scalars.columns(scalars=values)``: float64 (N,), one scalar per row."""
    return column(rr.Scalars.descriptor_scalars(), C.ScalarBatch(values), row_offsets(len(values), 1))


def buffers(rows: np.ndarray) -> pa.Array:
    """uint8 (N, B) → arrow ``list<uint8 not null>``, one blob of B bytes per row, without a copy."""
    num, size = rows.shape
    flat = pa.array(np.ascontiguousarray(rows, np.uint8).reshape(-1))
    return pa.ListArray.from_arrays(pa.array(row_offsets(num, size)), flat, type=BLOB_TYPE)


def buffer_column(descriptor: rr.ComponentDescriptor, rows: np.ndarray) -> list[rr.ComponentColumn]:
    """``rr.Image.columns(buffer=rows)`` (or DepthImage / SegmentationImage: their descriptor): one image
    buffer per row, uint8 (N, B)."""
    return [column(descriptor, C.ImageBufferBatch(buffers(rows)), row_offsets(len(rows), 1))]
