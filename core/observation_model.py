"""What the detector gets wrong, by view: a table learned from rendered frames, looked up for any camera and pose.

``activemocap fit observation-model`` renders the skinned human from many views, runs the real
detector on the frames and fits this table (docs/perception.md "The learned observation model").
Both the simulator (``observation.model = "learned"``: its noise, misses and swaps drawn by view)
and the planner (``planning.view_weights``: a candidate from which the detector errs or misses
more gets less information) read it, so it lives in the core: a frozen dataclass, its JSON file
loader with validation, and a vectorised lookup. Pure numpy.

A view of the subject from a camera is three numbers (:func:`view_of`):

* ``distance_m``: camera centre to the pelvis, metres;
* ``elevation_rad``: the camera's angle above the pelvis's horizontal plane (positive above);
* ``yaw_rad``: the camera's bearing around the subject from the way it faces, in [-pi, pi)
  (0 = in front, +pi/2 = on the subject's right, -pi/2 on its left, +-pi behind; NED yaw sense);
  the facing is the horizontal perpendicular of the hips' and shoulders' right-pointing vectors.

Each axis is cut into bins by its inner edges (values beyond the outer edges fall in the end bins;
the yaw bins wrap: their edges are increasing and the last bin runs on to the first edge + 2 pi).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.files import read_json_file
from core.observation import InputError
from core.skeleton import (JOINT_NAMES, L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, NUM_JOINTS, PELVIS, R_ANKLE,
                           R_ELBOW, R_HIP, R_KNEE, R_SHOULDER, R_WRIST)

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL_FILE = "config/observation_model.json"
"""The shipped model (``observation.model_file``), relative to the repository root."""
MIRROR = np.arange(NUM_JOINTS)
for _right, _left in ((R_SHOULDER, L_SHOULDER), (R_ELBOW, L_ELBOW), (R_WRIST, L_WRIST), (R_HIP, L_HIP),
                      (R_KNEE, L_KNEE), (R_ANKLE, L_ANKLE)):
    MIRROR[_right], MIRROR[_left] = _left, _right
MIRROR.setflags(write=False)
"""Joint index -> the same joint on the other side (a swapped detection reads joint j where MIRROR[j] is)."""
SCHEMA = "activemocap.observation_model"
VERSION = 1


class ObservationModelError(InputError):
    """The model file is missing or malformed; the message names the file and the field."""


@dataclass(frozen=True)
class ViewErrors:
    """The model's figures for views of shape S (:meth:`ObservationModel.lookup`).

    ``std_2d_px`` (S + (15,)): pixel error spread per image coordinate; ``miss`` (S + (15,)): probability
    that the joint has zero confidence (a missed frame included); ``frame_miss`` (S): probability that the
    detector finds nobody; ``swap`` (S): probability that a found frame has left and right exchanged;
    ``confidence`` (S + (15,)): the mean confidence of a found joint; ``std_3d_m`` (S + (15,)): the lift's
    error spread per camera-frame coordinate, metres; ``joint_miss`` (S + (15,)): zero confidence in a found frame.
    """

    std_2d_px: np.ndarray
    miss: np.ndarray
    frame_miss: np.ndarray
    swap: np.ndarray
    confidence: np.ndarray
    std_3d_m: np.ndarray
    joint_miss: np.ndarray


@dataclass(frozen=True)
class ObservationModel:
    """The detector's errors per view cell (D distance x E elevation x Y yaw bins) and joint.

    * ``distance_edges_m`` (D - 1,), ``elevation_edges_rad`` (E - 1,): increasing inner bin edges;
      ``yaw_edges_rad`` (Y,): increasing bin starts within one turn (the last bin wraps to the first).
    * ``std_2d_px`` (D, E, Y, 15) > 0, ``joint_miss`` (D, E, Y, 15) in [0, 1] (zero confidence in a
      found frame), ``frame_miss`` (D, E, Y) in [0, 1], ``swap`` (D, E, Y) in [0, 1],
      ``confidence`` (D, E, Y, 15) in (0, 1], ``std_3d_m`` (D, E, Y, 15) > 0: see :class:`ViewErrors`.
    * ``frames`` (D, E, Y) >= 0: detected frames behind each cell (a cell with few is pulled towards
      its distance's figures when fitted).
    * ``correlation_s`` >= 0: correlation time of the pixel and lift errors from frame to frame (AR(1)), seconds.
    * ``source``: where it was loaded from (for messages).
    """

    distance_edges_m: np.ndarray
    elevation_edges_rad: np.ndarray
    yaw_edges_rad: np.ndarray
    std_2d_px: np.ndarray
    joint_miss: np.ndarray
    frame_miss: np.ndarray
    swap: np.ndarray
    confidence: np.ndarray
    std_3d_m: np.ndarray
    frames: np.ndarray
    correlation_s: float = 0.0
    source: str = "<memory>"

    def __post_init__(self) -> None:
        where = self.source

        def edges(name: str, value, min_len: int) -> np.ndarray:
            arr = np.asarray(value, dtype=float).reshape(-1)
            if arr.size < min_len or not np.all(np.isfinite(arr)) or np.any(np.diff(arr) <= 0):
                raise ObservationModelError(f"{where}: {name}: need at least {min_len} finite, increasing values")
            return arr

        d = edges("distance_edges_m", self.distance_edges_m, 0)
        e = edges("elevation_edges_rad", self.elevation_edges_rad, 0)
        y = edges("yaw_edges_rad", self.yaw_edges_rad, 1)
        if y[-1] - y[0] >= 2 * math.pi:
            raise ObservationModelError(f"{where}: yaw_edges_rad: the bin starts must lie within one turn (2 pi)")
        cells = (d.size + 1, e.size + 1, y.size)
        for name, value in (("distance_edges_m", d), ("elevation_edges_rad", e), ("yaw_edges_rad", y)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        for name, shape, lo, hi, open_lo in (
            ("std_2d_px", cells + (NUM_JOINTS,), 0.0, 1e4, True),
            ("joint_miss", cells + (NUM_JOINTS,), 0.0, 1.0, False),
            ("frame_miss", cells, 0.0, 1.0, False),
            ("swap", cells, 0.0, 1.0, False),
            ("confidence", cells + (NUM_JOINTS,), 0.0, 1.0, True),
            ("std_3d_m", cells + (NUM_JOINTS,), 0.0, 100.0, True),
            ("frames", cells, 0.0, np.inf, False),
        ):
            try:
                arr = np.asarray(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise ObservationModelError(f"{where}: {name}: not an array of numbers") from None
            if arr.shape != shape:
                raise ObservationModelError(f"{where}: {name}: expected shape {shape} (from the bin edges), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ObservationModelError(f"{where}: {name}: has a value that is not finite")
            if np.any(arr > hi) or np.any(arr <= lo if open_lo else arr < lo):
                raise ObservationModelError(f"{where}: {name}: values must lie in {'(' if open_lo else '['}{lo:g}, {hi:g}]")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        c = self.correlation_s
        if not isinstance(c, (int, float)) or not math.isfinite(c) or c < 0:
            raise ObservationModelError(f"{where}: correlation_s: must be a finite number >= 0, got {c!r}")
        object.__setattr__(self, "correlation_s", float(c))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D, E, Y): the number of distance, elevation and yaw bins."""
        return self.frame_miss.shape

    @property
    def miss(self) -> np.ndarray:
        """(D, E, Y, 15) probability of a zero-confidence joint, a missed frame included."""
        f = self.frame_miss[..., None]
        return f + (1.0 - f) * self.joint_miss

    def cells(self, distance_m, elevation_rad, yaw_rad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bin indices (d, e, y), each of the broadcast shape of the three view arrays."""
        distance, elevation, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (distance_m, elevation_rad, yaw_rad)))
        d = np.searchsorted(self.distance_edges_m, distance, side="right")
        e = np.searchsorted(self.elevation_edges_rad, elevation, side="right")
        start = self.yaw_edges_rad[0]
        wrapped = start + np.mod(yaw - start, 2 * math.pi)
        y = np.searchsorted(self.yaw_edges_rad, wrapped, side="right") - 1
        return d, e, np.clip(y, 0, self.yaw_edges_rad.size - 1)

    def lookup(self, camera_position_m, joints_m) -> ViewErrors:
        """The figures of the views of poses ``joints_m`` (S + (15, 3)) NED from cameras at ``camera_position_m`` (S + (3,))."""
        d, e, y = self.cells(*view_of(camera_position_m, joints_m))
        return ViewErrors(self.std_2d_px[d, e, y], self.miss[d, e, y], self.frame_miss[d, e, y], self.swap[d, e, y],
                          self.confidence[d, e, y], self.std_3d_m[d, e, y], self.joint_miss[d, e, y])

    @property
    def nominal_information(self) -> float:
        """(1 - miss) / std_2d_px^2 over every view and joint, weighted by the frames behind each cell, 1/px^2."""
        w = np.broadcast_to(self.frames[..., None], self.std_2d_px.shape)
        total = float(w.sum())
        info = (1.0 - self.miss) / self.std_2d_px**2
        return float((info * w).sum() / total) if total > 0 else float(info.mean())

    def information_weight(self, camera_position_m, joints_m) -> np.ndarray:
        """(S + (15,)) ``(1 - miss) / std_2d_px^2`` of each joint's view relative to :attr:`nominal_information`:
        what a virtual projection of that joint is worth to the planner (1 = an average view)."""
        v = self.lookup(camera_position_m, joints_m)
        return (1.0 - v.miss) / v.std_2d_px**2 / self.nominal_information

    def to_json(self, meta: dict | None = None) -> str:
        """The model as the JSON text :func:`load_observation_model` reads (``meta``: how it was made)."""

        def r(a, digits: int) -> list:
            return np.round(np.asarray(a, dtype=float), digits).tolist()

        body = {"schema": SCHEMA, "version": VERSION, "joints": list(JOINT_NAMES),
                "distance_edges_m": r(self.distance_edges_m, 4), "elevation_edges_rad": r(self.elevation_edges_rad, 5),
                "yaw_edges_rad": r(self.yaw_edges_rad, 5), "correlation_s": round(self.correlation_s, 4),
                "frames": r(self.frames, 0), "frame_miss": r(self.frame_miss, 4), "swap": r(self.swap, 4),
                "std_2d_px": r(self.std_2d_px, 3), "joint_miss": r(self.joint_miss, 4),
                "confidence": r(self.confidence, 4), "std_3d_m": r(self.std_3d_m, 4), "meta": meta or {}}
        return "{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in body.items()) + "\n}\n"


def view_of(camera_position_m, joints_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance_m, elevation_rad, yaw_rad), each of shape S, of poses ``joints_m`` (S + (15, 3)) NED seen from
    cameras at ``camera_position_m`` (S + (3,)) (module docstring; broadcast against each other)."""
    joints = np.asarray(joints_m, dtype=float)
    cam = np.asarray(camera_position_m, dtype=float)
    if joints.shape[-2:] != (NUM_JOINTS, 3) or cam.shape[-1:] != (3,):
        raise InputError(f"view_of: expected joints (..., 15, 3) and camera positions (..., 3), got {joints.shape}, {cam.shape}")
    offset = cam - joints[..., PELVIS, :]
    horizontal = np.hypot(offset[..., 0], offset[..., 1])
    distance = np.sqrt(horizontal**2 + offset[..., 2] ** 2)
    elevation = np.arctan2(-offset[..., 2], horizontal)
    right = (joints[..., R_HIP, :] - joints[..., L_HIP, :]) + (joints[..., R_SHOULDER, :] - joints[..., L_SHOULDER, :])
    facing = np.arctan2(right[..., 1], right[..., 0]) - math.pi / 2
    bearing = np.arctan2(offset[..., 1], offset[..., 0])
    yaw = np.mod(bearing - facing + math.pi, 2 * math.pi) - math.pi
    return distance, elevation, yaw


def resolve_model_path(path: str | Path) -> Path:
    """``path`` as given when absolute or when it names a file from the working directory, else from the
    repository root (where the shipped model lies)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() or p.is_file() else REPO_ROOT / p


def load_observation_model(path: str | Path = DEFAULT_MODEL_FILE) -> ObservationModel:
    """The model in the JSON file ``path`` (relative: from the repository root), validated; ObservationModelError
    naming the file and the field otherwise."""
    file = resolve_model_path(path)
    body = read_json_file(file, ObservationModelError,
                          "no such observation model file (make one: activemocap fit observation-model)",
                          "not a readable JSON observation model")
    if not isinstance(body, dict) or body.get("schema") != SCHEMA:
        raise ObservationModelError(f"{file}: schema: expected {SCHEMA!r}, got {body.get('schema') if isinstance(body, dict) else body!r}")
    if body.get("version") != VERSION:
        raise ObservationModelError(f"{file}: version: expected {VERSION}, got {body.get('version')!r}")
    if body.get("joints") != list(JOINT_NAMES):
        raise ObservationModelError(f"{file}: joints: expected the project's 15 joints in order {list(JOINT_NAMES)}")
    fields = ("distance_edges_m", "elevation_edges_rad", "yaw_edges_rad", "std_2d_px", "joint_miss", "frame_miss", "swap",
              "confidence", "std_3d_m", "frames", "correlation_s")
    missing = [name for name in fields if name not in body]
    if missing:
        raise ObservationModelError(f"{file}: {missing[0]}: missing")
    return ObservationModel(**{name: body[name] for name in fields}, source=str(file))


__all__ = ["DEFAULT_MODEL_FILE", "MIRROR", "ObservationModel", "ObservationModelError", "ViewErrors", "load_observation_model",
           "resolve_model_path", "view_of"]
