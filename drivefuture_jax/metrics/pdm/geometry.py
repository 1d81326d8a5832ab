"""Array geometry for the PDM scorer: oriented boxes, separating-axis tests, polygon rasters.

No shapely on the scoring path, but for the GEOS centroids of colliding boxes (`box_centroids`):
boxes are (..., 4, 2) corner arrays (`drivefuture_jax.geometry.box_corners`), map polygons are
padded vertex arrays with a bit raster that answers point-in-polygon queries exactly. Each raster
cell stores two bitmasks over the polygons of a group: polygons that contain the whole cell, and
polygons whose boundary touches the cell. Queries in boundary cells fall back to an exact
crossing-number test against that polygon's edges, so results do not depend on the resolution.

Shapes: N polygons, V vertices (padded), H x W raster cells, K = ceil(N / 64) bit words.
Corner order follows NAVSIM's `BBCoordsIndex`: front-left, rear-left, rear-right, front-right.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from drivefuture_jax.geometry import (
  nuplan_box_corners,
)


def box_centroids(boxes: np.ndarray) -> np.ndarray:
  """GEOS centroids of box polygons as nuPlan builds them: (..., 5) boxes -> (..., 2).

  NAVSIM takes `polygon.centroid` of nuPlan's `OrientedBox` corners (`nuplan_box_corners`); it
  differs from the box centre in the last bits, which decides nuPlan's NaN relative angle for an
  agent straight ahead (`submetrics._relative_angle`), so the collision and TTC checks use these
  centroids.
  """
  boxes = np.asarray(boxes, dtype=np.float64)
  corners = nuplan_box_corners(*np.moveaxis(boxes, -1, 0))
  return quad_centroids(corners)


def quad_centroids(corners: np.ndarray) -> np.ndarray:
  """GEOS centroids of the polygons with these four corners: (..., 4, 2) -> (..., 2), bit for bit.

  `shapely.centroid(shapely.polygons(corners))` without the geometry objects.
  """
  shape = corners.shape[:-2]
  corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
  # GEOS's `Centroid` of the closed ring p0 p1 p2 p3 p0: triangles fanned from p0, each adding
  # sign * area2 * (sum of its vertices) in ring order, sign -1 for a counter-clockwise ring;
  # the two triangles with a repeated p0 add zeros. Centroid = sum / 3 / area sum.
  (x0, y0), (x1, y1), (x2, y2), (x3, y3) = np.moveaxis(corners, (1, 2), (0, 1))
  a1 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
  a2 = (x2 - x0) * (y3 - y0) - (x3 - x0) * (y2 - y0)
  ccw = (a1 > 0) & (a2 > 0)
  sign = np.where(ccw, -1.0, 1.0)
  s1, s2 = sign * a1, sign * a2
  area = s1 + s2
  with np.errstate(invalid="ignore", divide="ignore"):
    out = np.stack(
      [
        (s1 * (x0 + x1 + x2) + s2 * (x0 + x2 + x3)) / 3 / area,
        (s1 * (y0 + y1 + y2) + s2 * (y0 + y2 + y3)) / 3 / area,
      ],
      -1,
    )
  # Rings whose orientation the two signs do not settle (degenerate or non-finite boxes): GEOS.
  odd = ~(ccw | ((a1 < 0) & (a2 < 0)))
  if odd.any():
    out[odd] = shapely.get_coordinates(shapely.centroid(shapely.polygons(corners[odd])))
  return out.reshape(shape + (2,))


def _box_axes(corners: np.ndarray) -> np.ndarray:
  """(..., 4, 2) corners -> (..., 2, 2) unit edge directions (longitudinal, lateral)."""
  a = corners[..., 0, :] - corners[..., 1, :]
  b = corners[..., 0, :] - corners[..., 3, :]
  axes = np.stack([a, b], axis=-2)
  return axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-12)


def boxes_intersect(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
  """Separating-axis test of oriented boxes; touching boxes intersect (shapely `intersects`).

  On each of the four edge normals n the boxes are separated when |(c_b - c_a) . n| exceeds
  the sum of their half-widths along n, r = |h_u . n| + |h_v . n| with the half edge vectors
  h_u, h_v; written elementwise, without reductions over the tiny corner axes.

  Args:
    a: (..., 4, 2) corners; b: (..., 4, 2) corners, broadcastable against `a`.

  Returns:
    (...) bool.
  """
  ua = 0.5 * (a[..., 0, :] - a[..., 1, :])
  va = 0.5 * (a[..., 0, :] - a[..., 3, :])
  ub = 0.5 * (b[..., 0, :] - b[..., 1, :])
  vb = 0.5 * (b[..., 0, :] - b[..., 3, :])
  d = 0.5 * (b[..., 0, :] + b[..., 2, :]) - 0.5 * (a[..., 0, :] + a[..., 2, :])
  separated = None
  for axis in (ua, va, ub, vb):
    norm = np.sqrt(axis[..., 0] ** 2 + axis[..., 1] ** 2)
    nx = axis[..., 0] / np.maximum(norm, 1e-12)
    ny = axis[..., 1] / np.maximum(norm, 1e-12)
    reach = (
      np.abs(ua[..., 0] * nx + ua[..., 1] * ny)
      + np.abs(va[..., 0] * nx + va[..., 1] * ny)
      + np.abs(ub[..., 0] * nx + ub[..., 1] * ny)
      + np.abs(vb[..., 0] * nx + vb[..., 1] * ny)
    )
    sep = np.abs(d[..., 0] * nx + d[..., 1] * ny) > reach + eps
    separated = sep if separated is None else separated | sep
  return ~separated


def oriented_boxes_intersect(
  dx: np.ndarray,
  dy: np.ndarray,
  cos_a: np.ndarray,
  sin_a: np.ndarray,
  half_length_a,
  half_width_a,
  cos_b: np.ndarray,
  sin_b: np.ndarray,
  half_length_b: np.ndarray,
  half_width_b: np.ndarray,
  eps: float = 1e-9,
) -> np.ndarray:
  """`boxes_intersect` on boxes given by centre offset, heading and half extents.

  The same separating-axis test without building corners: on the unit axes (u, v) of either box
  the reach is h_l |u' . n| + h_w |v' . n| of the other box plus the box's own half extent along
  n, and |u_a . u_b| = |v_a . v_b| = |cos(h_b - h_a)|, |u_a . v_b| = |v_a . u_b| =
  |sin(h_b - h_a)|. Like `boxes_intersect`, an axis of a box with a zero extent along it is not
  tested (that box has no such edge normal). NaN offsets give False.

  Args:
    dx, dy: (...) centre of box b minus centre of box a.
    cos_a, sin_a, half_length_a, half_width_a: heading and half extents of box a.
    cos_b, sin_b, half_length_b, half_width_b: the same for box b; all broadcastable.

  Returns:
    (...) bool, True when the boxes touch or overlap.
  """
  c = np.abs(cos_a * cos_b + sin_a * sin_b)
  s = np.abs(cos_a * sin_b - sin_a * cos_b)
  la, wa, lb, wb = half_length_a, half_width_a, half_length_b, half_width_b
  # Written as "within reach on every axis", so NaN inputs (masked boxes) never intersect.
  hit = np.abs(dx * cos_a + dy * sin_a) <= la + lb * c + wb * s + eps
  hit &= np.abs(dy * cos_a - dx * sin_a) <= wa + lb * s + wb * c + eps
  hit &= (np.abs(dx * cos_b + dy * sin_b) <= lb + la * c + wa * s + eps) | (lb <= 0)
  hit &= (np.abs(dy * cos_b - dx * sin_b) <= wb + la * s + wa * c + eps) | (wb <= 0)
  return hit


def segment_intersects_box(
  p0: np.ndarray, p1: np.ndarray, box: np.ndarray, eps: float = 1e-9
) -> np.ndarray:
  """Separating-axis test of a segment against an oriented box.

  Args:
    p0, p1: (..., 2) segment end points; box: (..., 4, 2) corners.

  Returns:
    (...) bool, True when they touch or overlap.
  """
  d = p1 - p0
  normal = np.stack([-d[..., 1], d[..., 0]], axis=-1)
  normal = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
  axes = np.concatenate([_box_axes(box), normal[..., None, :]], axis=-2)  # (..., 3, 2)
  seg = np.stack([p0, p1], axis=-2)
  ps = np.einsum("...kd,...vd->...kv", axes, seg)
  pb = np.einsum("...kd,...vd->...kv", axes, box)
  sep = (ps.max(-1) < pb.min(-1) - eps) | (pb.max(-1) < ps.min(-1) - eps)
  return ~sep.any(-1)


def points_in_boxes(points: np.ndarray, box: np.ndarray) -> np.ndarray:
  """Whether points lie in (or on) oriented boxes: (..., 2), (..., 4, 2) -> (...) bool."""
  axes = _box_axes(box)
  rel = points[..., None, :] - box[..., 0:1, :]
  proj = np.einsum("...kd,...kd->...k", axes, rel)
  ext_a = np.linalg.norm(box[..., 0, :] - box[..., 1, :], axis=-1)
  ext_b = np.linalg.norm(box[..., 0, :] - box[..., 3, :], axis=-1)
  eps = 1e-9
  return (
    (proj[..., 0] <= eps)
    & (proj[..., 0] >= -ext_a - eps)
    & (proj[..., 1] <= eps)
    & (proj[..., 1] >= -ext_b - eps)
  )


def segments_intersect(a0, a1, b0, b1) -> np.ndarray:
  """Whether closed segments a0-a1 and b0-b1 intersect (broadcasting, (..., 2) each)."""

  def orient(p, q, r):
    return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
      r[..., 0] - p[..., 0]
    )

  d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
  d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
  proper = (d1 * d2 <= 0) & (d3 * d4 <= 0)
  # Collinear pieces: require overlapping bounding boxes as well.
  lo_a, hi_a = np.minimum(a0, a1), np.maximum(a0, a1)
  lo_b, hi_b = np.minimum(b0, b1), np.maximum(b0, b1)
  bbox = np.all((lo_a <= hi_b) & (lo_b <= hi_a), axis=-1)
  return proper & bbox


# ---------------------------------------------------------------------------------------------
# Polygons


def _allclose(x: np.ndarray, y: np.ndarray) -> bool:
  """`np.allclose(x, y)` (rtol 1e-5, atol 1e-8) of two points, without its per-call overhead."""
  with np.errstate(invalid="ignore"):
    close = (np.abs(x - y) <= 1e-8 + 1e-5 * np.abs(y)) & np.isfinite(y) | (x == y)
  return bool(close.all())


def pad_polygons(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  """Packs closed rings into a padded edge array.

  Args:
    rings: per polygon, an (n_i, 2) array of exterior vertices, optionally followed by NaN rows
      and hole rings (each ring closed or open; rings are separated by a NaN row).

  Returns:
    edges (N, E, 4) as (x0, y0, x1, y1) with unused edges NaN, and the bounding boxes (N, 4)
    as (xmin, ymin, xmax, ymax).
  """
  all_edges = []
  for ring_set in rings:
    ring_set = np.asarray(ring_set, dtype=np.float64)
    breaks = np.flatnonzero(np.isnan(ring_set[:, 0]))
    parts = np.split(ring_set, breaks)
    edges = []
    for part in parts:
      part = part[~np.isnan(part[:, 0])]
      if len(part) < 3:
        continue
      closed = part if _allclose(part[0], part[-1]) else np.vstack([part, part[:1]])
      edges.append(np.concatenate([closed[:-1], closed[1:]], axis=1))
    all_edges.append(np.concatenate(edges, axis=0) if edges else np.zeros((0, 4)))
  n = len(all_edges)
  e = max([len(x) for x in all_edges], default=1)
  out = np.full((n, max(e, 1), 4), np.nan)
  for i, x in enumerate(all_edges):
    out[i, : len(x)] = x
  with np.errstate(invalid="ignore"):
    xs = np.concatenate([out[..., 0], out[..., 2]], axis=-1)
    ys = np.concatenate([out[..., 1], out[..., 3]], axis=-1)
    bbox = (
      np.stack([np.nanmin(xs, -1), np.nanmin(ys, -1), np.nanmax(xs, -1), np.nanmax(ys, -1)], -1)
      if n
      else np.zeros((0, 4))
    )
  return out, bbox


def crossing_parity(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
  """Even-odd point-in-polygon test (boundary points count as inside).

  Args:
    points: (M, 2); edges: (M, E, 4) edges of the polygon paired with each point (NaN padded).

  Returns:
    (M,) bool.
  """
  x, y = points[:, 0:1], points[:, 1:2]
  x0, y0, x1, y1 = edges[..., 0], edges[..., 1], edges[..., 2], edges[..., 3]
  with np.errstate(invalid="ignore", divide="ignore"):
    straddle = (y0 > y) != (y1 > y)
    xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    crosses = straddle & (xc > x)
    # Points on an edge are inside, as shapely's `intersects`/`covers`.
    cross = (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)
    on_line = np.abs(cross) <= 1e-9 * np.maximum(1.0, np.hypot(x1 - x0, y1 - y0))
    within = (
      (np.minimum(x0, x1) - 1e-9 <= x)
      & (x <= np.maximum(x0, x1) + 1e-9)
      & (np.minimum(y0, y1) - 1e-9 <= y)
      & (y <= np.maximum(y0, y1) + 1e-9)
    )
  on_edge = np.any(on_line & within, axis=-1)
  return (np.sum(crosses, axis=-1) % 2 == 1) | on_edge


@dataclasses.dataclass(frozen=True)
class PolygonRaster:
  """A group of polygons with a bit raster for exact, vectorized point-in-polygon queries.

  Attributes:
    edges: (N, E, 4) polygon edges, NaN padded.
    bbox: (N, 4) bounding boxes.
    origin: (2,) world coordinates of the raster's lower-left corner.
    resolution: cell size in metres.
    interior: (H, W, K) uint64, bit n set when polygon n contains the whole cell.
    boundary: (H, W, K) uint64, bit n set when polygon n's boundary touches the cell.
  """

  edges: np.ndarray
  bbox: np.ndarray
  origin: np.ndarray
  resolution: float
  interior: np.ndarray
  boundary: np.ndarray

  @property
  def num_polygons(self) -> int:
    return self.edges.shape[0]

  def validate(self) -> None:
    n = self.num_polygons
    k = max(1, -(-n // 64))
    assert self.edges.ndim == 3 and self.edges.shape[-1] == 4, self.edges.shape
    assert self.bbox.shape == (n, 4), self.bbox.shape
    assert self.interior.shape == self.boundary.shape, (self.interior.shape, self.boundary.shape)
    assert self.interior.ndim == 3 and self.interior.shape[-1] == k, self.interior.shape
    assert self.interior.dtype == np.uint64 and self.boundary.dtype == np.uint64


def rasterize_polygons(
  edges: np.ndarray,
  bbox: np.ndarray,
  *,
  origin: np.ndarray,
  size: tuple[int, int],
  resolution: float,
) -> PolygonRaster:
  """Builds the interior/boundary bit raster of a polygon group.

  A cell is interior to a polygon when its four corners are inside and no polygon vertex lies in
  it; it is a boundary cell when its corners disagree or it holds a vertex.

  Args:
    edges: (N, E, 4) from `pad_polygons`; bbox: (N, 4).
    origin: (2,) lower-left corner; size: (H, W) cells; resolution: cell size (m).

  Returns:
    The raster.
  """
  n = edges.shape[0]
  h, w = size
  k = max(1, -(-n // 64))
  interior = np.zeros((h, w, k), dtype=np.uint64)
  boundary = np.zeros((h, w, k), dtype=np.uint64)
  origin = np.asarray(origin, dtype=np.float64)
  for i in range(n):
    e = edges[i]
    e = e[~np.isnan(e[:, 0])]
    if len(e) == 0:
      continue
    c0 = np.floor((bbox[i, :2] - origin) / resolution).astype(int) - 1
    c1 = np.floor((bbox[i, 2:] - origin) / resolution).astype(int) + 2
    c0 = np.maximum(c0, 0)
    c1 = np.minimum(c1, [w, h])
    if np.any(c1 <= c0):
      continue
    cx = origin[0] + np.arange(c0[0], c1[0] + 1) * resolution  # corner x coordinates
    cy = origin[1] + np.arange(c0[1], c1[1] + 1) * resolution
    # Crossing parity of every grid corner: edges crossing each corner row, counted to the right.
    y = cy[:, None]
    x0, y0, x1, y1 = e[:, 0], e[:, 1], e[:, 2], e[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
      straddle = (y0[None] > y) != (y1[None] > y)
      xc = np.where(straddle, x0 + (y - y0) * (x1 - x0) / (y1 - y0), np.inf)
    right = (xc[:, None, :] > cx[None, :, None]) & straddle[:, None, :]
    inside = right.sum(axis=-1) % 2 == 1  # (rows, cols) of corners
    all4 = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
    any4 = inside[:-1, :-1] | inside[1:, :-1] | inside[:-1, 1:] | inside[1:, 1:]
    vert = np.zeros_like(all4)
    vc = np.floor((e[:, :2] - origin) / resolution).astype(int) - c0
    ok = (vc[:, 0] >= 0) & (vc[:, 0] < all4.shape[1]) & (vc[:, 1] >= 0) & (vc[:, 1] < all4.shape[0])
    vert[vc[ok, 1], vc[ok, 0]] = True
    # Edges crossing a cell without corner disagreement need a vertex in it, except straight
    # edges that clip a cell exactly; mark cells that edges pass through with few samples.
    seg_len = np.hypot(x1 - x0, y1 - y0)
    steps = np.maximum(2, np.ceil(seg_len / (0.5 * resolution)).astype(int) + 1)
    idx = np.repeat(np.arange(len(e)), steps)
    start = np.cumsum(steps) - steps
    t = (np.arange(idx.size) - start[idx]) / (steps[idx] - 1)
    px = x0[idx] + (x1[idx] - x0[idx]) * t
    py = y0[idx] + (y1[idx] - y0[idx]) * t
    pc_x = np.floor((px - origin[0]) / resolution).astype(int) - c0[0]
    pc_y = np.floor((py - origin[1]) / resolution).astype(int) - c0[1]
    ok = (pc_x >= 0) & (pc_x < all4.shape[1]) & (pc_y >= 0) & (pc_y < all4.shape[0])
    vert[pc_y[ok], pc_x[ok]] = True
    is_boundary = (any4 & ~all4) | vert
    is_interior = all4 & ~is_boundary
    word, bit = divmod(i, 64)
    mask = np.uint64(1) << np.uint64(bit)
    sub_i = interior[c0[1] : c1[1], c0[0] : c1[0], word]
    sub_b = boundary[c0[1] : c1[1], c0[0] : c1[0], word]
    sub_i[is_interior] |= mask
    sub_b[is_boundary] |= mask
  return PolygonRaster(
    edges=edges,
    bbox=bbox,
    origin=origin,
    resolution=float(resolution),
    interior=interior,
    boundary=boundary,
  )


def _unpack_bits(words: np.ndarray, n: int) -> np.ndarray:
  """(M, K) uint64 -> (M, n) bool."""
  as_bytes = words.astype("<u8").view(np.uint8).reshape(words.shape[0], -1)
  bits = np.unpackbits(as_bytes, axis=-1, bitorder="little")
  return bits[:, :n].astype(bool)


def points_in_polygons_packed(raster: PolygonRaster, points: np.ndarray) -> np.ndarray:
  """`points_in_polygons` as bit words: bit n of word n // 64 is set when polygon n holds the point.

  Args:
    raster: the polygon group.
    points: (..., 2) query points.

  Returns:
    (..., K) uint64 words (K = ceil(N / 64), at least 1).
  """
  shape = points.shape[:-1]
  pts = points.reshape(-1, 2)
  h, w, k = raster.interior.shape
  n = raster.num_polygons
  if n == 0:
    return np.zeros(shape + (k,), dtype=np.uint64)
  cell = np.floor((pts - raster.origin) / raster.resolution).astype(np.int64)
  cx, cy = cell[:, 0], cell[:, 1]
  valid = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
  flat = np.where(valid, cy * w + cx, 0)
  words = raster.interior.reshape(h * w, k)[flat]
  maybe = raster.boundary.reshape(h * w, k)[flat]
  words[~valid] = 0
  maybe[~valid] = 0
  rows = np.flatnonzero(maybe.any(axis=-1))
  if len(rows):
    bits = _unpack_bits(maybe[rows], n)
    ri, pj = np.nonzero(bits)
    pi = rows[ri]
    inside = crossing_parity(pts[pi], raster.edges[pj])
    pi, pj = pi[inside], pj[inside]
    word, bit = np.divmod(pj, 64)
    np.bitwise_or.at(words, (pi, word), np.left_shift(np.uint64(1), bit.astype(np.uint64)))
  return words.reshape(shape + (k,))


def polygon_mask(selected: np.ndarray) -> np.ndarray:
  """(N,) bool -> (K,) uint64 words with the bits of the selected polygons set."""
  n = len(selected)
  k = max(1, -(-n // 64))
  padded = np.zeros(k * 64, dtype=bool)
  padded[:n] = selected
  return (
    np.packbits(padded.reshape(k, 64), axis=-1, bitorder="little")
    .view("<u8")[:, 0]
    .astype(np.uint64)
  )


def points_in_polygons(raster: PolygonRaster, points: np.ndarray) -> np.ndarray:
  """Exact point-in-polygon for every (point, polygon) pair of a group.

  Args:
    raster: the polygon group.
    points: (..., 2) query points.

  Returns:
    (..., N) bool, True where the point lies in or on polygon n. Points outside the raster lie
    in no polygon.
  """
  shape = points.shape[:-1]
  pts = points.reshape(-1, 2)
  n = raster.num_polygons
  if n == 0:
    return np.zeros(shape + (0,), dtype=bool)
  h, w, _ = raster.interior.shape
  cell = np.floor((pts - raster.origin) / raster.resolution).astype(np.int64)
  valid = (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h)
  cx = np.clip(cell[:, 0], 0, w - 1)
  cy = np.clip(cell[:, 1], 0, h - 1)
  inside = _unpack_bits(raster.interior[cy, cx], n) & valid[:, None]
  maybe = _unpack_bits(raster.boundary[cy, cx], n) & valid[:, None]
  pi, pj = np.nonzero(maybe)
  if len(pi):
    inside[pi, pj] = crossing_parity(pts[pi], raster.edges[pj])
  return inside.reshape(shape + (n,))


# ---------------------------------------------------------------------------------------------
# Polylines


def _project_on_segments(points, a, ab, cum, seg_len2, seg):
  """Nearest point of each point over its candidate segments (..., M): (along, distance)."""
  ax, ay = a[seg, 0], a[seg, 1]
  bx, by = ab[seg, 0], ab[seg, 1]
  rx = points[..., None, 0] - ax
  ry = points[..., None, 1] - ay
  t = np.clip((rx * bx + ry * by) / seg_len2[seg], 0.0, 1.0)
  ex, ey = rx - t * bx, ry - t * by
  dist = np.sqrt(ex * ex + ey * ey)
  k = np.argmin(dist, axis=-1)[..., None]
  best = np.take_along_axis(seg, k, -1)[..., 0]
  d = np.take_along_axis(dist, k, -1)[..., 0]
  tt = np.take_along_axis(t, k, -1)[..., 0]
  return cum[best] + tt * np.sqrt(seg_len2[best]), d


def polyline_project(polyline: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Arc length of the nearest point on a polyline and the distance to it (shapely `project`).

  Exact: the nearest segment lies within d_v of the point, d_v being the distance to the nearest
  vertex, so one of its end points lies within d_v + L_max / 2 (L_max the longest segment). The k
  nearest vertices (a KD-tree query) hold all such vertices when the k-th is farther than that
  bound; the segments next to them are the candidates. Points that fail the bound are projected
  on every segment. Ties go to the first segment, as a scan over all segments does.

  Args:
    polyline: (C, 2) vertices.
    points: (..., 2).

  Returns:
    (along (...), distance (...)).
  """
  from scipy.spatial import cKDTree

  polyline = np.asarray(polyline, dtype=np.float64)
  shape = points.shape[:-1]
  flat = np.asarray(points, dtype=np.float64).reshape(-1, 2)
  a = polyline[:-1]
  ab = polyline[1:] - a
  seg_len2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
  cum = np.concatenate([[0.0], np.cumsum(np.sqrt(np.sum(ab * ab, axis=-1)))])
  n_seg = len(a)
  if n_seg <= 16 or len(flat) == 0:
    seg = np.broadcast_to(np.arange(n_seg), (len(flat), n_seg))
    along, dist = _project_on_segments(flat, a, ab, cum, seg_len2, seg)
    return along.reshape(shape), dist.reshape(shape)
  tree = cKDTree(polyline)
  half_seg = 0.5 * np.sqrt(seg_len2.max())
  along, dist = np.empty(len(flat)), np.empty(len(flat))
  rest = np.arange(len(flat))
  # 4 nearest vertices settle the points near the line; the others try 8, then every segment.
  for k in (4, 8):
    dv, iv = tree.query(flat[rest], k=k)
    exact = dv[:, -1] > dv[:, 0] + half_seg + 1e-9
    done = rest[exact]
    seg = np.sort(np.concatenate([iv[exact] - 1, iv[exact]], axis=1).clip(0, n_seg - 1), axis=1)
    along[done], dist[done] = _project_on_segments(flat[done], a, ab, cum, seg_len2, seg)
    rest = rest[~exact]
    if len(rest) == 0:
      return along.reshape(shape), dist.reshape(shape)
  all_seg = np.broadcast_to(np.arange(n_seg), (len(rest), n_seg))
  along[rest], dist[rest] = _project_on_segments(flat[rest], a, ab, cum, seg_len2, all_seg)
  return along.reshape(shape), dist.reshape(shape)
