"""Roads of the synthetic world: centreline polylines and fast nearest-segment queries.

A :class:`SegmentIndex` holds polylines as straight segments and a uniform grid of square cells;
each cell lists only the segments that can be the nearest one for some point of the cell (and
lie within ``radius`` of it). A query then measures a handful of segments instead of all, which
is what lets the renderer shade every ground pixel from its signed offset to, and its arc length
along, the nearest road. Points farther than ``radius`` from every segment are "off road".

The same index type answers the world builder's clearance questions (is this footprint clear
of every road? of every lane a car drives?), in numpy; the renderer runs the query in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

CELL_M = 3.0


@dataclass(frozen=True, eq=False)
class SegmentIndex:
    """Straight segments with a nearest-segment lookup grid.

    Attributes:
        a, b: ``(S, 2)`` segment end points. along0: ``(S,)`` arc length of ``a`` on its polyline.
        polyline: ``(S,)`` int index of the polyline each segment belongs to.
        radius: queries report points farther than this from every segment as off-road.
        origin: ``(2,)`` corner of the cell grid. cell: cell side in metres.
        cell_row: ``(ny, nx)`` int32 row of each cell in ``candidates``, -1 for cells near nothing.
        candidates: ``(R, M)`` int32 segment indices per row, padded with -1.
    """

    a: np.ndarray
    b: np.ndarray
    along0: np.ndarray
    polyline: np.ndarray
    radius: float
    origin: np.ndarray
    cell: float
    cell_row: np.ndarray
    candidates: np.ndarray

    @classmethod
    def build(cls, polylines: list, radius: float, cell: float = CELL_M) -> "SegmentIndex":
        """Index ``polylines`` (a list of ``(M_i, 2)`` arrays, ``M_i >= 2``) for queries within ``radius``."""
        a, b, along0, poly = [], [], [], []
        for i, line in enumerate(polylines):
            line = np.asarray(line, dtype=np.float64)
            length = np.linalg.norm(np.diff(line, axis=0), axis=1)
            keep = length > 1e-9
            a.append(line[:-1][keep])
            b.append(line[1:][keep])
            along0.append(np.concatenate([[0.0], np.cumsum(length)[:-1]])[keep])
            poly.append(np.full(int(keep.sum()), i))
        a, b = np.concatenate(a), np.concatenate(b)
        along0, poly = np.concatenate(along0), np.concatenate(poly)
        # Two cells of margin: the border cells are off-road, so queries may clamp onto them.
        lo = np.minimum(a, b).min(0) - radius - 2 * cell
        hi = np.maximum(a, b).max(0) + radius + 2 * cell
        nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()

        # Candidate (segment, cell) pairs: every cell overlapping a segment's box grown by radius.
        seg_lo = np.floor((np.minimum(a, b) - radius - lo) / cell).astype(np.int64)
        seg_hi = np.floor((np.maximum(a, b) + radius - lo) / cell).astype(np.int64)
        span = seg_hi - seg_lo + 1
        counts = span[:, 0] * span[:, 1]
        seg = np.repeat(np.arange(len(a)), counts)
        local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        cx = seg_lo[seg, 0] + local % span[seg, 0]
        cy = seg_lo[seg, 1] + local // span[seg, 0]
        centre = lo + (np.stack([cx, cy], 1) + 0.5) * cell
        dist = _point_segment_distance(centre, a[seg], b[seg])
        half_diag = cell * np.sqrt(0.5)
        near = dist <= radius + half_diag
        seg, cx, cy, dist = seg[near], cx[near], cy[near], dist[near]
        flat = cy * nx + cx
        # A segment whose nearest possible distance within the cell exceeds another's farthest
        # one is never the nearest there: drop it.
        best_far = np.full(nx * ny, np.inf)
        np.minimum.at(best_far, flat, dist + half_diag)
        useful = dist - half_diag <= best_far[flat]
        seg, flat = seg[useful], flat[useful]
        order = np.lexsort((seg, flat))
        seg, flat = seg[order], flat[order]
        cells, start, per_cell = np.unique(flat, return_index=True, return_counts=True)
        width = int(per_cell.max()) if len(per_cell) else 1
        candidates = np.full((len(cells), width), -1, dtype=np.int32)
        slot = np.arange(len(seg)) - np.repeat(start, per_cell)
        candidates[np.repeat(np.arange(len(cells)), per_cell), slot] = seg
        cell_row = np.full(nx * ny, -1, dtype=np.int32)
        cell_row[cells] = np.arange(len(cells), dtype=np.int32)
        return cls(a=a, b=b, along0=along0, polyline=poly, radius=float(radius), origin=lo, cell=float(cell),
                   cell_row=cell_row.reshape(ny, nx), candidates=candidates)

    def __len__(self) -> int:
        return len(self.a)

    def _rows(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy - self.origin) / self.cell).astype(np.int64)
        ny, nx = self.cell_row.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        rows = np.full(len(xy), -1, dtype=np.int64)
        rows[inside] = self.cell_row[ij[inside, 1], ij[inside, 0]]
        return rows

    def nearest(self, xy) -> dict:
        """The nearest segment of each point, within :attr:`radius`.

        Args:
            xy: ``(n, 2)`` points.

        Returns:
            ``dict`` of ``(n,)`` arrays: ``distance`` (inf when off-road), ``offset`` (signed:
            positive left of the segment's direction), ``along`` (arc length of the foot point on
            its polyline), ``segment`` (-1 when off-road), ``polyline`` (-1 when off-road).
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        rows = self._rows(xy)
        on = rows >= 0
        cand = np.full((len(xy), self.candidates.shape[1]), -1, dtype=np.int64)
        cand[on] = self.candidates[rows[on]]
        valid = cand >= 0
        seg = np.where(valid, cand, 0)
        a, b = self.a[seg], self.b[seg]
        ab = b - a
        length2 = np.maximum((ab**2).sum(-1), 1e-18)
        tau = np.clip(((xy[:, None] - a) * ab).sum(-1) / length2, 0.0, 1.0)
        foot = a + tau[..., None] * ab
        dist = np.where(valid, np.linalg.norm(xy[:, None] - foot, axis=-1), np.inf)
        k = np.argmin(dist, 1)
        pick = lambda x: np.take_along_axis(x, k[:, None], 1)[:, 0]  # noqa: E731
        distance, best = pick(dist), pick(seg)
        off = distance <= self.radius
        ab_best, a_best = self.b[best] - self.a[best], self.a[best]
        cross = ab_best[:, 0] * (xy[:, 1] - a_best[:, 1]) - ab_best[:, 1] * (xy[:, 0] - a_best[:, 0])
        return {
            "distance": np.where(off, distance, np.inf),
            "offset": np.where(off, np.sign(cross) * distance, np.inf),
            "along": np.where(off, self.along0[best] + pick(tau) * np.sqrt(pick(length2)), 0.0),
            "segment": np.where(off, best, -1),
            "polyline": np.where(off, self.polyline[best], -1),
        }

    def distance(self, xy) -> np.ndarray:
        """``(n,)`` distance from each point to the nearest segment; inf beyond :attr:`radius`."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        rows = self._rows(xy)
        on = rows >= 0
        out = np.full(len(xy), np.inf)
        if not on.any():
            return out
        cand = self.candidates[rows[on]]
        seg = np.maximum(cand, 0)
        a, ab = self.a[seg], self.b[seg] - self.a[seg]
        p = xy[on][:, None]
        tau = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-18), 0.0, 1.0)
        d2 = np.where(cand >= 0, ((p - a - tau[..., None] * ab) ** 2).sum(-1), np.inf).min(1)
        out[on] = np.where(d2 <= self.radius**2, np.sqrt(d2), np.inf)
        return out


def _nearest_candidate(rt: "RoadTensors", p: torch.Tensor, cand: torch.Tensor):
    """Nearest of the candidate segments ``cand`` ``(m, M)`` (-1: none) of points ``p`` ``(m, 2)``.

    Returns:
        ``(segment, tau, squared distance, cross)`` each ``(m,)``; ``cross`` is positive when the
        point is left of the segment.
    """
    m, width = cand.shape
    seg = cand.clamp(min=0).reshape(-1)
    # One gather of packed rows, then component views: much faster than five separate gathers.
    rows = rt.packed.index_select(0, seg).view(m, width, 4)
    ax, ay, bx, by = rows.unbind(2)
    px, py = p[:, 0:1] - ax, p[:, 1:2] - ay
    tau = ((px * bx).add_(py * by)).mul_(rt.inv_len2.index_select(0, seg).view(m, width)).clamp_(0.0, 1.0)
    dx, dy = px - tau * bx, py - tau * by
    dist2 = (dx * dx).add_(dy * dy).masked_fill_(cand < 0, torch.inf)
    if width == 1:
        pick = lambda x: x[:, 0]  # noqa: E731
    else:
        best = dist2.argmin(1, keepdim=True)
        pick = lambda x: x.gather(1, best)[:, 0]  # noqa: E731
    cross = pick(bx) * pick(py) - pick(by) * pick(px)
    return pick(cand), pick(tau), pick(dist2), cross


def _junction_before(junctions: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The last of the sorted ``junctions`` at or before each ``s``; -inf where there is none."""
    if len(junctions) == 0:
        return np.full(len(s), -np.inf)
    pos = np.searchsorted(junctions, s, side="right") - 1
    return np.where(pos >= 0, junctions[np.maximum(pos, 0)], -np.inf)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n,)`` distances from points ``p`` to segments ``(a, b)``, all ``(n, 2)``."""
    ab = b - a
    tau = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - (a + tau[:, None] * ab), axis=-1)


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """All roads of a world: centrelines, their cross-section and their junctions.

    Every road has two lanes per direction. Cross-section, from the centreline outwards: the
    inner lane (centre at ``half_width / 4``), the outer lane (``3 half_width / 4``, where cars
    park on streets), the curb at ``half_width``, then ``sidewalk_width`` of pavement (or of
    gravel shoulder on open roads) and the lots.

    Attributes:
        index: the centreline segments (one polyline per road), queried within
            ``half_width + sidewalk_width + margin``.
        junction_before, junction_after: ``(S,)`` arc length on the segment's road of the nearest
            junction before the segment's start and after its end (-inf / +inf if none).
            Segments are split at junctions, so these bound every point of a segment.
        open_road: ``(S,)`` bool: the segment has a shoulder instead of a sidewalk.
        half_width, sidewalk_width: metres.
    """

    index: SegmentIndex
    junction_before: np.ndarray
    junction_after: np.ndarray
    open_road: np.ndarray
    half_width: float
    sidewalk_width: float

    @property
    def lane_offset(self) -> float:
        """Centreline to the centre of the inner lane (where the route drives)."""
        return self.half_width / 4.0

    @property
    def lot_inset(self) -> float:
        """Centreline to where the lots begin."""
        return self.half_width + self.sidewalk_width

    def clearance(self, xy) -> np.ndarray:
        """``(n,)`` distance of points to the nearest centreline (inf when beyond the index radius)."""
        return self.index.distance(xy)


def build_road_network(polylines: list, junctions: list, open_road: list, half_width: float,
                       sidewalk_width: float) -> RoadNetwork:
    """A :class:`RoadNetwork` from centrelines.

    Args:
        polylines: list of ``(M_i, 2)`` centreline points per road.
        junctions: list of ``(J_i,)`` arc lengths of the junctions on each road.
        open_road: list of ``(M_i - 1,)`` bool per polyline edge (True: shoulder, no sidewalk).
        half_width, sidewalk_width: the cross-section.
    """
    split_lines, split_open = [], []
    for line, joints, open_edges in zip(polylines, junctions, open_road):
        line = np.asarray(line, dtype=np.float64)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        # Insert a vertex at every junction so that no segment straddles one.
        extra = np.setdiff1d(np.asarray(joints, dtype=np.float64), s)
        extra = extra[(extra > 0) & (extra < s[-1])]
        s_all = np.union1d(s, extra)
        edge = np.clip(np.searchsorted(s, s_all[:-1], side="right") - 1, 0, len(line) - 2)
        points = np.stack([np.interp(s_all, s, line[:, 0]), np.interp(s_all, s, line[:, 1])], 1)
        split_lines.append(points)
        split_open.append(np.asarray(open_edges, dtype=bool)[edge])
    index = SegmentIndex.build(split_lines, radius=half_width + sidewalk_width + 6.0)
    # Junctions before / after each (kept) segment.
    before, after, opened = [], [], []
    for i, (points, open_edges) in enumerate(zip(split_lines, split_open)):
        length = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = length > 1e-9
        s0 = np.concatenate([[0.0], np.cumsum(length)[:-1]])[keep]
        s1 = s0 + length[keep]
        j = np.sort(np.asarray(junctions[i], dtype=np.float64))
        before.append(_junction_before(j, s0 + 1e-6))
        after.append(-_junction_before(-j[::-1], -(s1 - 1e-6)))
        opened.append(open_edges[keep])
    return RoadNetwork(index=index, junction_before=np.concatenate(before), junction_after=np.concatenate(after),
                       open_road=np.concatenate(opened), half_width=float(half_width),
                       sidewalk_width=float(sidewalk_width))


@dataclass(frozen=True)
class RoadTensors:
    """A road network in the float32 tensor form the ground shader uses."""

    origin: tuple  # (x0, y0) floats
    cell: float
    nx: int
    cell_row: torch.Tensor  # (ny * nx,) int64
    candidates: torch.Tensor  # (R, M) int64, -1 padded (valid entries first)
    row_count: torch.Tensor  # (R,) int64 valid entries per row
    packed: torch.Tensor  # (S, 4) (a_x, a_y, ab_x, ab_y): starts relative to origin, segment vectors
    inv_len2: torch.Tensor  # (S,)
    segment_info: torch.Tensor  # (S, 4): along0 (float32: ~1 mm over a few km), length, junctions before / after
    open_road: torch.Tensor  # (S,) bool
    radius: float


def road_tensors(roads: RoadNetwork) -> RoadTensors:
    idx = roads.index
    f32 = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))  # noqa: E731
    ab = idx.b - idx.a
    length2 = np.maximum((ab**2).sum(1), 1e-18)
    return RoadTensors(
        origin=(float(idx.origin[0]), float(idx.origin[1])),
        cell=idx.cell,
        nx=idx.cell_row.shape[1],
        cell_row=torch.from_numpy(idx.cell_row.reshape(-1).astype(np.int64)),
        candidates=torch.from_numpy(idx.candidates.astype(np.int64)),
        row_count=torch.from_numpy((idx.candidates >= 0).sum(1).astype(np.int64)),
        packed=f32(np.concatenate([idx.a - idx.origin, ab], 1)),
        inv_len2=f32(1.0 / length2),
        segment_info=f32(np.stack([idx.along0, np.sqrt(length2), np.maximum(roads.junction_before, -1e6),
                                   np.minimum(roads.junction_after, 1e6)], 1)),
        open_road=torch.from_numpy(roads.open_road.astype(bool)),
        radius=idx.radius,
    )


def nearest_road(rt: RoadTensors, xy: torch.Tensor) -> dict:
    """Torch version of :meth:`SegmentIndex.nearest` for ground shading.

    Args:
        xy: ``(n, 2)`` float32 world points.

    Returns:
        ``dict`` of ``(n,)`` float32 tensors ``distance`` (``radius`` when off-road), ``offset``
        (signed, positive left of the road's direction), ``along``, ``to_junction`` (arc-length
        distance to the nearest junction on the same road, large when none) and bool ``open_road``.
    """
    n = xy.shape[0]
    rel = xy - torch.tensor(rt.origin, dtype=torch.float32)
    ny = len(rt.cell_row) // rt.nx
    # The grid's border cells are off-road, so points outside it can be clamped onto them.
    gx = torch.floor(rel[:, 0] / rt.cell).clamp_(0, rt.nx - 1)
    gy = torch.floor(rel[:, 1] / rt.cell).clamp_(0, ny - 1)
    rows = rt.cell_row.index_select(0, (gy * rt.nx + gx).to(torch.int64))
    on = torch.nonzero(rows >= 0).squeeze(1)
    out = {"distance": torch.full((n,), rt.radius), "offset": torch.full((n,), rt.radius), "along": torch.zeros(n),
           "to_junction": torch.full((n,), 1e6), "open_road": torch.zeros(n, dtype=torch.bool)}
    if len(on) == 0:
        return out
    on_rows = rows.index_select(0, on)
    p_on = rel.index_select(0, on)
    count = rt.row_count.index_select(0, on_rows)
    # Most cells list one or two segments: measure points in groups padded to their group's
    # widest row, not to the widest row of all.
    m = len(on)
    seg, tau, dist2, cross = (torch.empty(m, dtype=torch.int64), torch.empty(m), torch.empty(m), torch.empty(m))
    width_all = rt.candidates.shape[1]
    lower = 0
    for width in sorted({w for w in (1, 2, 4, width_all) if w <= width_all}):
        group = torch.nonzero((count > lower) & (count <= width)).squeeze(1)
        lower = width
        if len(group) == 0:
            continue
        cand = rt.candidates.index_select(0, on_rows.index_select(0, group))[:, :width]
        for target, value in zip((seg, tau, dist2, cross), _nearest_candidate(rt, p_on.index_select(0, group), cand)):
            target.index_copy_(0, group, value)
    dist = dist2.sqrt().clamp_(max=rt.radius)
    info = rt.segment_info.index_select(0, seg)  # (m, 4): along0, length, junction before, after
    along = torch.addcmul(info[:, 0], tau, info[:, 1])
    out["distance"].scatter_(0, on, dist)
    out["offset"].scatter_(0, on, torch.where(cross >= 0, dist, -dist))
    out["along"].scatter_(0, on, along)
    out["to_junction"].scatter_(0, on, torch.minimum(along - info[:, 2], info[:, 3] - along))
    out["open_road"].scatter_(0, on, rt.open_road.index_select(0, seg))
    return out
