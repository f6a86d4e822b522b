"""Static obstacles of the place the drone flies in, and their geometry: distances and lines of sight.

A :class:`Scene` holds, in NED metres, standing on the ground at down ``ground_d_m``:

* vertical cylinders (trees, posts): centre north/east, radius, height;
* boxes (buildings, walls): centre north/east, size along and across their yaw, yaw, height;
* no-fly polygons: north/east vertices of a vertical prism over every altitude (airspace, not a solid:
  it blocks flight, never the view).

Everything is vectorised over leading dimensions (candidates, path samples, joints). The product
keeps ``safety.obstacle_margin_m`` from the obstacles with :meth:`Scene.signed_distance` and
:meth:`Scene.path_distance`; the simulated camera drops the joints whose line of sight
:meth:`Scene.sight_blocked` says a cylinder or a box cuts; the simulator ends an episode when the
vehicle comes within its body radius of one. The empty scene (the default) changes nothing.

Sources: the ``[scene]`` config table (:func:`scene_from_config`), a JSON/GeoJSON file of the same
obstacles (:func:`load_scene_file`), or a seeded procedural place (:func:`procedural_scene`: ``park``,
``street``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PROCEDURAL_SCENES = ("park", "street", "grove", "hedge")
"""Names of the seeded procedural scenes (:func:`procedural_scene`)."""

_GOLDEN_ITERATIONS = 60
"""Golden-section steps of the convex segment distance: the bracket shrinks to 0.618^60 ~ 3e-13 of the segment."""


class SceneError(ValueError):
    """A scene's table, file or obstacle is wrong; the message names the key or file and the obstacle's index."""


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Scene:
    """Obstacles in NED metres (module docstring).

    * ``cylinders`` (K, 4): north, east, radius, height (m);
    * ``boxes`` (B, 6): north, east, length along the yaw, width across it, yaw (rad, NED), height (m);
    * ``no_fly``: polygons, each (V, 2) north/east vertices (V >= 3, in order, either way round);
    * ``ground_d_m``: the down coordinate the cylinders and boxes stand on.
    """

    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    no_fly: tuple = ()
    ground_d_m: float = 0.0

    def __post_init__(self) -> None:
        cyl = np.asarray(self.cylinders, dtype=float).reshape(-1, 4)
        box = np.asarray(self.boxes, dtype=float).reshape(-1, 6)
        for name, arr, positive in (("cylinder", cyl, (2, 3)), ("box", box, (2, 3, 5))):
            for i, row in enumerate(arr):
                if not np.all(np.isfinite(row)):
                    raise SceneError(f"scene: {name} {i} must be finite, got {row.tolist()}")
                if np.any(row[list(positive)] <= 0):
                    raise SceneError(f"scene: {name} {i}: its sizes and height must be > 0, got {row.tolist()}")
        polygons = []
        for i, poly in enumerate(self.no_fly):
            p = np.asarray(poly, dtype=float)
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
                raise SceneError(f"scene: no-fly polygon {i} must be >= 3 finite [north, east] vertices")
            polygons.append(_frozen(p))
        if not math.isfinite(self.ground_d_m):
            raise SceneError("scene: ground_d_m must be finite")
        object.__setattr__(self, "cylinders", _frozen(cyl))
        object.__setattr__(self, "boxes", _frozen(box))
        object.__setattr__(self, "no_fly", tuple(polygons))
        object.__setattr__(self, "ground_d_m", float(self.ground_d_m))

    @property
    def empty(self) -> bool:
        return not (len(self.cylinders) or len(self.boxes) or len(self.no_fly))

    @property
    def num_obstacles(self) -> int:
        return len(self.cylinders) + len(self.boxes) + len(self.no_fly)

    def shifted(self, offset_ned_m) -> "Scene":
        """The same obstacles moved by ``offset_ned_m`` (3,) NED m: the scene in another vehicle's local frame
        (``-home``); the ground moves with the down component."""
        off = np.asarray(offset_ned_m, dtype=float)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise SceneError(f"scene: an offset must be 3 finite numbers, got {offset_ned_m!r}")
        cyl, box = np.array(self.cylinders), np.array(self.boxes)
        cyl[:, :2] += off[:2]
        box[:, :2] += off[:2]
        return Scene(cylinders=cyl, boxes=box, no_fly=tuple(p + off[:2] for p in self.no_fly),
                     ground_d_m=self.ground_d_m + float(off[2]))

    def tables(self) -> dict:
        """The ``[scene]`` config table of these obstacles (``cylinders``, ``boxes``, ``no_fly``, ``ground_d_m``), as
        :func:`scene_from_tables` reads it back: for a config file another process loads."""
        return {"cylinders": [dict(zip(_CYLINDER_KEYS, map(float, row))) for row in self.cylinders],
                "boxes": [dict(zip(_BOX_KEYS, map(float, row))) for row in self.boxes],
                "no_fly": [{"vertices_ne_m": p.tolist()} for p in self.no_fly],
                "ground_d_m": self.ground_d_m}

    # --- signed distance ---------------------------------------------------------------------
    def _solid_distance(self, points: np.ndarray, aligned: bool = False) -> np.ndarray:
        """(..., K + B) signed distance (m, negative inside) to each cylinder and box: of ``points`` (..., 3), or with
        ``aligned`` of ``points`` (..., K + B, 3), the i-th point to the i-th obstacle."""
        k = len(self.cylinders)
        p = points if aligned else points[..., None, :]
        parts = []
        if k:
            c, q = self.cylinders, p[..., :k, :] if aligned else p
            altitude = self.ground_d_m - q[..., 2]
            radial = np.hypot(q[..., 0] - c[:, 0], q[..., 1] - c[:, 1]) - c[:, 2]
            parts.append(_box_sdf(radial, np.maximum(-altitude, altitude - c[:, 3])))
        if len(self.boxes):
            b, q = self.boxes, p[..., k:, :] if aligned else p
            altitude = self.ground_d_m - q[..., 2]
            dn, de = q[..., 0] - b[:, 0], q[..., 1] - b[:, 1]
            cos, sin = np.cos(b[:, 4]), np.sin(b[:, 4])
            along = np.abs(dn * cos + de * sin) - 0.5 * b[:, 2]
            across = np.abs(-dn * sin + de * cos) - 0.5 * b[:, 3]
            parts.append(_box_sdf(along, across, np.maximum(-altitude, altitude - b[:, 5])))
        if not parts:
            return np.full(p.shape[:-2] + (0,), np.inf)
        return np.concatenate(parts, axis=-1)

    def _polygon_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., P) signed horizontal distance (m, negative inside) of ``points`` (..., 3) to each no-fly polygon."""
        out = [_polygon_sdf(points[..., :2], poly) for poly in self.no_fly]
        if not out:
            return np.full(points.shape[:-1] + (0,), np.inf)
        return np.stack(out, axis=-1)

    def obstacle_distances(self, points_m) -> np.ndarray:
        """(..., N) signed distance (m, negative inside) of ``points_m`` (..., 3) to each obstacle: the cylinders, the
        boxes, then the no-fly polygons (N = :attr:`num_obstacles`)."""
        p = np.asarray(points_m, dtype=float)
        return np.concatenate([self._solid_distance(p), self._polygon_distance(p)], axis=-1)

    def obstacle_normals(self, points_m, step_m: float = 1e-4) -> np.ndarray:
        """(..., N, 3) unit gradient of each obstacle's signed distance at ``points_m`` (..., 3): the way out of it
        (central differences; (1, 0, 0) where the gradient vanishes)."""
        p = np.asarray(points_m, dtype=float)
        grad = np.zeros(p.shape[:-1] + (self.num_obstacles, 3))
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = step_m
            grad[..., axis] = (self.obstacle_distances(p + e) - self.obstacle_distances(p - e)) / (2.0 * step_m)
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        return np.where(norm > 1e-9, grad / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0]))

    def signed_distance(self, points_m) -> np.ndarray:
        """(...,) the smallest signed distance (m, negative inside) of ``points_m`` (..., 3) NED to any obstacle; inf if none."""
        p = np.asarray(points_m, dtype=float)
        every = np.concatenate([self._solid_distance(p), self._polygon_distance(p)], axis=-1)
        return every.min(axis=-1) if every.shape[-1] else np.full(p.shape[:-1], np.inf)

    # --- along a segment ---------------------------------------------------------------------
    def segment_distance(self, start_m, end_m) -> np.ndarray:
        """(...,) the smallest distance (m, >= 0; 0 where it touches or enters one) from the segments
        ``start_m``-``end_m`` (..., 3) NED to any obstacle; inf if the scene has none.

        Cylinders and boxes are convex, so their distance along the segment is convex in its parameter and a
        golden-section search finds the minimum; polygons are measured exactly in the horizontal plane."""
        a, b = np.broadcast_arrays(np.asarray(start_m, dtype=float), np.asarray(end_m, dtype=float))
        out = np.full(a.shape[:-1], np.inf)
        if len(self.cylinders) or len(self.boxes):
            out = np.minimum(out, np.maximum(self._convex_segment_distance(a, b), 0.0).min(axis=-1))
        for poly in self.no_fly:
            out = np.minimum(out, _polygon_segment_distance(a[..., :2], b[..., :2], poly))
        return out

    def path_distance(self, path_m) -> np.ndarray:
        """(...,) the smallest distance (m, >= 0) of the polyline ``path_m`` (..., S, 3), S >= 1, to any obstacle."""
        path = np.asarray(path_m, dtype=float)
        if path.shape[-2] == 1:
            return np.maximum(self.signed_distance(path[..., 0, :]), 0.0)
        return self.segment_distance(path[..., :-1, :], path[..., 1:, :]).min(axis=-1)

    def _convex_segment_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(..., K + B) the minimum over each segment ``a``-``b`` (..., 3) of the signed distance to each cylinder and box."""
        a, d = a[..., None, :], (b - a)[..., None, :]
        shape = a.shape[:-2] + (len(self.cylinders) + len(self.boxes),)

        def f(t):
            return self._solid_distance(a + t[..., None] * d, aligned=True)

        r = (math.sqrt(5.0) - 1.0) / 2.0
        lo, hi = np.zeros(shape), np.ones(shape)
        x1, x2 = hi - r * (hi - lo), lo + r * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(_GOLDEN_ITERATIONS):
            left = f1 < f2  # the minimum lies in [lo, x2], else in [x1, hi]
            hi, lo = np.where(left, x2, hi), np.where(left, lo, x1)
            new = np.where(left, hi - r * (hi - lo), lo + r * (hi - lo))
            f_new = f(new)
            x1, x2, f1, f2 = (np.where(left, new, x2), np.where(left, x1, new),
                              np.where(left, f_new, f2), np.where(left, f1, f_new))
        ends = np.minimum(f(np.zeros(shape)), f(np.ones(shape)))
        return np.minimum(np.minimum(f1, f2), ends)

    # --- lines of sight ----------------------------------------------------------------------
    def sight_blocked(self, origins_m, targets_m) -> np.ndarray:
        """(...,) bool: the segment from ``origins_m`` to ``targets_m`` (..., 3) NED (a camera centre to a joint) passes
        through a cylinder or a box (ray-cylinder and slab tests, exact). No-fly polygons never block a view."""
        a, b = np.broadcast_arrays(np.asarray(origins_m, dtype=float), np.asarray(targets_m, dtype=float))
        blocked = np.zeros(a.shape[:-1], dtype=bool)
        if not (len(self.cylinders) or len(self.boxes)):
            return blocked
        a, b = a[..., None, :], b[..., None, :]
        d = b - a
        alt0, dalt = self.ground_d_m - a[..., 2], -d[..., 2]
        if len(self.cylinders):
            c = self.cylinders
            t0, t1 = _slab(alt0, dalt, 0.0, c[:, 3])
            on, oe = a[..., 0] - c[:, 0], a[..., 1] - c[:, 1]
            qa = d[..., 0] ** 2 + d[..., 1] ** 2
            qb = 2.0 * (on * d[..., 0] + oe * d[..., 1])
            qc = on * on + oe * oe - c[:, 2] ** 2
            disc = qb * qb - 4.0 * qa * qc
            flat = qa < 1e-18  # a vertical segment: inside the circle or not at all
            root = np.sqrt(np.maximum(disc, 0.0))
            safe_qa = np.where(flat, 1.0, 2.0 * qa)
            r0 = np.where(flat, np.where(qc <= 0, -np.inf, np.inf), (-qb - root) / safe_qa)
            r1 = np.where(flat, np.where(qc <= 0, np.inf, -np.inf), (-qb + root) / safe_qa)
            r0, r1 = np.where(~flat & (disc < 0), np.inf, r0), np.where(~flat & (disc < 0), -np.inf, r1)
            lo = np.maximum(np.maximum(t0, r0), 0.0)
            hi = np.minimum(np.minimum(t1, r1), 1.0)
            blocked |= (lo <= hi).any(axis=-1)
        if len(self.boxes):
            bx = self.boxes
            t0, t1 = _slab(alt0, dalt, 0.0, bx[:, 5])
            cos, sin = np.cos(bx[:, 4]), np.sin(bx[:, 4])
            dn, de = a[..., 0] - bx[:, 0], a[..., 1] - bx[:, 1]
            u0, du = dn * cos + de * sin, d[..., 0] * cos + d[..., 1] * sin
            v0, dv = -dn * sin + de * cos, -d[..., 0] * sin + d[..., 1] * cos
            s0, s1 = _slab(u0, du, -0.5 * bx[:, 2], 0.5 * bx[:, 2])
            w0, w1 = _slab(v0, dv, -0.5 * bx[:, 3], 0.5 * bx[:, 3])
            lo = np.maximum(np.maximum(np.maximum(t0, s0), w0), 0.0)
            hi = np.minimum(np.minimum(np.minimum(t1, s1), w1), 1.0)
            blocked |= (lo <= hi).any(axis=-1)
        return blocked




def _box_sdf(*excess: np.ndarray) -> np.ndarray:
    """Signed distance from per-axis excesses (how far beyond each face pair, negative inside): outside the
    Euclidean norm of the positive parts, inside the largest (least negative) excess."""
    stacked = np.stack(np.broadcast_arrays(*excess), axis=-1)
    outside = np.linalg.norm(np.maximum(stacked, 0.0), axis=-1)
    return outside + np.minimum(stacked.max(axis=-1), 0.0)


def _slab(origin: np.ndarray, delta: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The parameter interval [t0, t1] where ``lo <= origin + t delta <= hi`` (empty: t0 > t1)."""
    origin, delta, lo, hi = np.broadcast_arrays(origin, delta, lo, hi)
    still = np.abs(delta) < 1e-15
    inside = (origin >= lo) & (origin <= hi)
    safe = np.where(still, 1.0, delta)
    ta, tb = (lo - origin) / safe, (hi - origin) / safe
    t0 = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    t1 = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    return t0, t1


def _point_segment_2d(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) distance from points ``p`` to segments ``a``-``b`` (all (..., 2), broadcast)."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


def _inside_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(...,) bool: points ``p`` (..., 2) inside ``poly`` (V, 2) (even-odd rule)."""
    vi, vj = poly, np.roll(poly, -1, axis=0)
    y = p[..., None, 1]
    crosses = (vi[:, 1] > y) != (vj[:, 1] > y)
    dy = np.where(vj[:, 1] == vi[:, 1], 1.0, vj[:, 1] - vi[:, 1])
    x_at = vi[:, 0] + (vj[:, 0] - vi[:, 0]) * (y - vi[:, 1]) / dy
    return (np.count_nonzero(crosses & (p[..., None, 0] < x_at), axis=-1) % 2) == 1


def _polygon_sdf(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(...,) signed horizontal distance of points ``p`` (..., 2) to polygon ``poly`` (V, 2), negative inside."""
    edge = _point_segment_2d(p[..., None, :], poly, np.roll(poly, -1, axis=0)).min(axis=-1)
    return np.where(_inside_polygon(p, poly), -edge, edge)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _polygon_segment_distance(a: np.ndarray, b: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(...,) horizontal distance (m, >= 0) of segments ``a``-``b`` (..., 2) to the filled polygon ``poly`` (V, 2):
    0 where an end lies inside or the segment cuts an edge, else the nearest of end-to-edge and vertex-to-segment."""
    a2, b2 = a[..., None, :], b[..., None, :]
    vi, vj = poly, np.roll(poly, -1, axis=0)
    cuts = ((_cross(a2, b2, vi) * _cross(a2, b2, vj) <= 0) & (_cross(vi, vj, a2) * _cross(vi, vj, b2) <= 0)).any(axis=-1)
    gap = np.minimum(np.minimum(_point_segment_2d(a2, vi, vj), _point_segment_2d(b2, vi, vj)),
                     _point_segment_2d(vi, a2, b2)).min(axis=-1)
    inside = _inside_polygon(a, poly) | _inside_polygon(b, poly)
    return np.where(inside | cuts, 0.0, gap)


# --- sources: the config table, a file, a procedural place -----------------------------------------

_CYLINDER_KEYS = ("north_m", "east_m", "radius_m", "height_m")
_BOX_KEYS = ("north_m", "east_m", "length_m", "width_m", "yaw_rad", "height_m")


def _number(where: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{where}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def _rows(where: str, entries, keys: tuple[str, ...], optional: dict[str, float] | None = None) -> np.ndarray:
    """(N, len(keys)) from a list of tables with exactly ``keys`` (those of ``optional`` may be left out)."""
    optional = optional or {}
    if not isinstance(entries, list):
        raise SceneError(f"{where}: must be a list of tables, got {type(entries).__name__}")
    rows = []
    for i, entry in enumerate(entries):
        at = f"{where}[{i}]"
        if not isinstance(entry, dict):
            raise SceneError(f"{at}: must be a table with {', '.join(keys)}, got {entry!r}")
        unknown = sorted(set(entry) - set(keys))
        if unknown:
            raise SceneError(f"{at}: unknown key(s) {', '.join(map(repr, unknown))}; expected {', '.join(keys)}")
        missing = [k for k in keys if k not in entry and k not in optional]
        if missing:
            raise SceneError(f"{at}: missing {', '.join(map(repr, missing))}")
        row = [_number(at, k, entry.get(k, optional.get(k))) for k in keys]
        for k, v in zip(keys, row):
            if k.endswith(("radius_m", "height_m", "length_m", "width_m")) and v <= 0:
                raise SceneError(f"{at}: '{k}' must be > 0, got {v}")
        rows.append(row)
    return np.array(rows, dtype=float).reshape(-1, len(keys))


def _polygons(where: str, entries) -> tuple[np.ndarray, ...]:
    if not isinstance(entries, list):
        raise SceneError(f"{where}: must be a list of tables, got {type(entries).__name__}")
    out = []
    for i, entry in enumerate(entries):
        at = f"{where}[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"vertices_ne_m"}:
            raise SceneError(f"{at}: must be a table with exactly 'vertices_ne_m' ([[north, east], ...], metres)")
        verts = entry["vertices_ne_m"]
        if (not isinstance(verts, list) or len(verts) < 3 or any(not isinstance(v, list) or len(v) != 2 for v in verts)):
            raise SceneError(f"{at}: 'vertices_ne_m' must be >= 3 [north, east] pairs")
        out.append(np.array([[_number(at, "vertices_ne_m", x) for x in v] for v in verts]))
    return tuple(out)


def scene_from_tables(where: str, cylinders=(), boxes=(), no_fly=(), ground_d_m: float = 0.0) -> Scene:
    """A :class:`Scene` from lists of tables (the config's and a JSON file's format); errors name ``where`` and the index."""
    return Scene(cylinders=_rows(f"{where}.cylinders", list(cylinders), _CYLINDER_KEYS),
                 boxes=_rows(f"{where}.boxes", list(boxes), _BOX_KEYS, {"yaw_rad": 0.0}),
                 no_fly=_polygons(f"{where}.no_fly", list(no_fly)), ground_d_m=_number(where, "ground_d_m", ground_d_m))


def merge_scenes(*scenes: Scene) -> Scene:
    """Every obstacle of ``scenes`` in one (the first one's ground)."""
    if not scenes:
        return Scene()
    return Scene(cylinders=np.concatenate([s.cylinders for s in scenes]), boxes=np.concatenate([s.boxes for s in scenes]),
                 no_fly=tuple(p for s in scenes for p in s.no_fly), ground_d_m=scenes[0].ground_d_m)


def load_scene_file(path: str | Path) -> Scene:
    """A scene from a JSON file (``{"cylinders": [...], "boxes": [...], "no_fly": [...], "ground_d_m": 0}``, the
    ``[scene]`` table's format) or a GeoJSON FeatureCollection in local metres, coordinates ``[east, north]``
    (GeoJSON's x, y): a Point with ``radius_m`` and ``height_m`` is a cylinder, a rectangular Polygon with
    ``height_m`` a box, a Polygon with ``"no_fly": true`` a no-fly zone."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SceneError(f"{path}: scene file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read the scene file: {exc}") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: a scene file is a JSON object")
    if doc.get("type") == "FeatureCollection":
        return _from_geojson(str(path), doc)
    unknown = sorted(set(doc) - {"cylinders", "boxes", "no_fly", "ground_d_m"})
    if unknown:
        raise SceneError(f"{path}: unknown key(s) {', '.join(map(repr, unknown))}; expected cylinders, boxes, no_fly, ground_d_m")
    return scene_from_tables(str(path), doc.get("cylinders", []), doc.get("boxes", []), doc.get("no_fly", []),
                             doc.get("ground_d_m", 0.0))


def _from_geojson(where: str, doc: dict) -> Scene:
    cylinders, boxes, no_fly = [], [], []
    features = doc.get("features")
    if not isinstance(features, list):
        raise SceneError(f"{where}: a FeatureCollection needs a 'features' list")
    for i, feature in enumerate(features):
        at = f"{where}: feature {i}"
        geometry = feature.get("geometry") if isinstance(feature, dict) else None
        props = (feature.get("properties") or {}) if isinstance(feature, dict) else {}
        kind = geometry.get("type") if isinstance(geometry, dict) else None
        coords = geometry.get("coordinates") if isinstance(geometry, dict) else None
        try:
            if kind == "Point":
                east, north = (_number(at, "coordinates", x) for x in coords)
                cylinders.append({"north_m": north, "east_m": east, "radius_m": props.get("radius_m"),
                                  "height_m": props.get("height_m")})
            elif kind == "Polygon":
                ring = [[_number(at, "coordinates", x) for x in v] for v in coords[0]]
                if len(ring) > 1 and ring[0] == ring[-1]:
                    ring = ring[:-1]
                ne = [[n, e] for e, n in ring]
                if props.get("no_fly") is True:
                    no_fly.append({"vertices_ne_m": ne})
                else:
                    boxes.append(_rectangle(at, np.array(ne), props.get("height_m")))
            else:
                raise SceneError(f"{at}: geometry must be a Point (a cylinder) or a Polygon (a box or a no-fly zone), got {kind!r}")
        except (TypeError, ValueError, IndexError) as exc:
            if isinstance(exc, SceneError):
                raise
            raise SceneError(f"{at}: malformed coordinates ({exc})") from None
    return scene_from_tables(where, cylinders, boxes, no_fly)


def _rectangle(where: str, corners: np.ndarray, height_m) -> dict:
    """The box table of a rectangle's 4 corners (4, 2) north/east; SceneError when it is not one."""
    if corners.shape != (4, 2):
        raise SceneError(f"{where}: a box polygon needs 4 corners (or set \"no_fly\": true), got {len(corners)}")
    sides = np.roll(corners, -1, axis=0) - corners
    lengths = np.linalg.norm(sides, axis=1)
    if np.any(lengths < 1e-6):
        raise SceneError(f"{where}: a box polygon has a zero-length side")
    cosines = np.abs(np.sum(sides * np.roll(sides, -1, axis=0), axis=1)) / (lengths * np.roll(lengths, -1))
    if np.any(cosines > 1e-3):
        raise SceneError(f"{where}: a box polygon must be a rectangle (its corners at right angles)")
    centre = corners.mean(axis=0)
    return {"north_m": float(centre[0]), "east_m": float(centre[1]), "length_m": float(lengths[0]),
            "width_m": float(lengths[1]), "yaw_rad": float(np.arctan2(sides[0, 1], sides[0, 0])), "height_m": height_m}


def procedural_scene(name: str, seed: int = 0, start_ne_m=(7.0, 0.0), heading_rad: float = math.pi,
                     home_ne_m=(0.0, 0.0)) -> Scene:
    """A seeded place around a subject who starts at ``start_ne_m`` and walks along ``heading_rad`` (NED yaw):

    * ``park``: trees (cylinders 0.15-0.4 m radius, 5-10 m tall, taller than the flight band) scattered over
      50 x 30 m around the walk, none within 2 m of the walk line nor 3 m of ``home_ne_m``, 4 m apart;
    * ``street``: buildings (boxes 6-14 m long, 8 m deep, 6-15 m tall) in a row on each side of the walk,
      their fronts 9-10 m from its line, with 1-3 m gaps, and lamp posts (0.12 m, 5 m tall) every 10 m on
      each side 4.5 m from the line;
    * ``grove``: trees (0.2-0.35 m radius, 6-9 m tall) close along the walk, every 2-3 m, alternately on
      its left and right 1.5-2.5 m from the line, none within 3 m of home: a place where a view from
      the side is often cut by a trunk;
    * ``hedge``: a hedge (a box 0.4 m wide, 1.1 m high) along each side of the walk, 1.6 m from its
      line, from 6 m behind the start to 38 m along it: low enough to fly over, high enough to hide the
      legs from a low view from the side.
    """
    if name not in PROCEDURAL_SCENES:
        raise SceneError(f"scene: {name!r} is not a procedural scene; choose from {', '.join(PROCEDURAL_SCENES)}")
    rng = np.random.default_rng(int(seed))
    start = np.asarray(start_ne_m, dtype=float)
    along = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    across = np.array([-along[1], along[0]])

    def place(s: float, lateral: float) -> np.ndarray:
        return start + s * along + lateral * across

    if name == "park":
        trees: list[np.ndarray] = []
        rows = []
        for _ in range(2000):
            if len(trees) >= 28:
                break
            s, lateral = rng.uniform(-8.0, 42.0), rng.uniform(-15.0, 15.0)
            p = place(s, lateral)
            if abs(lateral) < 2.0 or np.hypot(*(p - np.asarray(home_ne_m))) < 3.0:
                continue
            if trees and min(np.hypot(*(p - q)) for q in trees) < 4.0:
                continue
            trees.append(p)
            rows.append([p[0], p[1], rng.uniform(0.15, 0.4), rng.uniform(5.0, 10.0)])
        return Scene(cylinders=np.array(rows))
    if name == "grove":
        rows, s, side = [], -6.0, 1.0
        while s < 40.0:
            p = place(s, side * rng.uniform(1.5, 2.5))
            if np.hypot(*(p - np.asarray(home_ne_m))) > 3.0:
                rows.append([p[0], p[1], rng.uniform(0.2, 0.35), rng.uniform(6.0, 9.0)])
            s += rng.uniform(2.0, 3.0)
            side = -side
        return Scene(cylinders=np.array(rows))
    yaw = math.atan2(along[1], along[0])
    if name == "hedge":
        centre_s, length = 16.0, 44.0
        return Scene(boxes=np.array([[*place(centre_s, side * 1.6), length, 0.4, yaw, 1.1] for side in (-1.0, 1.0)]))
    boxes, posts = [], []
    for side in (-1.0, 1.0):
        s = -12.0 + rng.uniform(0.0, 3.0)
        while s < 48.0:
            length, front = rng.uniform(6.0, 14.0), rng.uniform(9.0, 10.0)
            centre = place(s + 0.5 * length, side * (front + 4.0))
            boxes.append([centre[0], centre[1], length, 8.0, yaw, rng.uniform(6.0, 15.0)])
            s += length + rng.uniform(1.0, 3.0)
        for s in np.arange(-10.0 + rng.uniform(0.0, 10.0), 48.0, 10.0):
            p = place(s, side * 4.5)
            if np.hypot(*(p - np.asarray(home_ne_m))) >= 3.0:
                posts.append([p[0], p[1], 0.12, 5.0])
    return Scene(cylinders=np.array(posts), boxes=np.array(boxes))


def scene_from_config(cfg) -> Scene:
    """The scene of a :class:`config.Config`: ``[scene]``'s obstacles, its ``file``'s and its ``procedural`` place
    (laid out around ``mission.subject_position_m`` and ``sim.subject_heading_rad``), all together."""
    if "scene" not in cfg:  # a config built without the table: an open field
        return Scene()
    s = cfg.section("scene")
    where = f"{cfg.source}: config key scene"
    parts = [scene_from_tables(where, s["cylinders"], s["boxes"], s["no_fly"], s["ground_d_m"])]
    if s["file"]:
        try:
            parts.append(load_scene_file(s["file"]))
        except SceneError as exc:
            raise SceneError(f"{cfg.source}: config key 'scene.file': {exc}") from None
    if s["procedural"]:
        parts.append(procedural_scene(s["procedural"], int(s["seed"]), tuple(cfg.get_key("mission.subject_position_m")),
                                      float(cfg.get_key("sim.subject_heading_rad"))))
    scene = merge_scenes(*parts)
    return Scene(scene.cylinders, scene.boxes, scene.no_fly, float(s["ground_d_m"]))




def scene_option(value: str) -> dict[str, str]:
    """The config overrides of a command's ``--scene NAME|FILE``: a procedural place by name, or a scene file
    (which must exist); SceneError naming the option otherwise."""
    if value in PROCEDURAL_SCENES:
        return {"scene.procedural": value}
    if Path(value).is_file():
        return {"scene.file": str(value)}
    raise SceneError(f"--scene: {value!r} is neither a procedural scene ({', '.join(PROCEDURAL_SCENES)}) nor a scene file")


__all__ = ["PROCEDURAL_SCENES", "Scene", "SceneError", "load_scene_file", "merge_scenes", "procedural_scene", "scene_option",
           "scene_from_config", "scene_from_tables"]
