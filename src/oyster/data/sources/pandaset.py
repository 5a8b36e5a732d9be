"""``pandaset``: reads the PandaSet devkit's on-disk layout directly (no devkit needed).

Layout per sequence (``root/<seq>/``)::

    lidar/00.pkl.gz … 79.pkl.gz     pandas DataFrames, world frame: x, y, z, i, t, d
                                    (d = 0: the 360° Pandar64, d = 1: the forward PandarGT)
    lidar/poses.json                per frame {"position": {x, y, z}, "heading": {w, x, y, z}}:
                                    world_from_lidar, lidar axes x right, y forward, z up
    lidar/timestamps.json           per frame, seconds (float)
    annotations/cuboids/00.pkl.gz   DataFrames: uuid, label, yaw, position.x/y/z (world, centre),
                                    dimensions.x = width, dimensions.y = length, dimensions.z =
                                    height, cuboids.sensor_id (-1 both, 0 Pandar64, 1 PandarGT), …

Plain ``.pkl`` files are accepted as well as ``.pkl.gz`` (mirrors differ).

**Security**: these files are Python pickles. Unpickling runs code chosen by whoever wrote the
file, so only read PandaSet files that come from a source you trust (the official download).

Conversion to the ego frame of ``docs/conventions.md`` (x forward, y left, z up, origin on the
road). PandaSet's lidar poses are not gravity-levelled (about 2° of roll on real sequences), so the
ego frame is not the lidar frame: it keeps only the lidar's heading (its forward axis +y_lidar
projected onto the world x-y plane is ego +x) and drops roll and pitch, with ego z = world z (up).
Its origin is ``sensor_height`` metres below the sensor, at the sensor's world x-y::

    world_from_ego = [R_z(heading) | sensor_position - (0, 0, sensor_height)]

and every world point is mapped by ``ego_from_world``. The sensor height is the ``sensor_height``
option or, by default, estimated once per sequence (so the frame does not jump from frame to
frame): :func:`oyster.geometry.plane.fit_road_plane` fits the road (RANSAC on the lower half of the
5-30 m ring, tilt <= 10°) on up to :data:`HEIGHT_FRAMES` evenly spaced frames, each expressed in the
levelled frame centred at the sensor, and the height is minus the median of the fitted planes'
heights at the origin. When no frame gives a fit, :data:`DEFAULT_SENSOR_HEIGHT` is used with a
warning naming the sequence. A cuboid's yaw is measured from world +y (the devkit's convention);
its heading vector is turned into the ego frame, and its centre is mapped with the same
``ego_from_world``. Beam ids are inferred from each point's elevation in the lidar's own frame (the
beams are fixed in the tilted sensor, not in the levelled frame) against the Pandar64 table.
pandas is imported only here.
"""

from __future__ import annotations

import json
import math
import numbers
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from oyster.data.sources.base import (
    Source,
    check_poses,
    check_timestamps,
    count_points_in_boxes,
    stable_track_ids,
)
from oyster.data.sources.sensor import infer_beam
from oyster.errors import ConfigError, DataError
from oyster.geometry.plane import fit_road_plane
from oyster.geometry.transforms import invert_rigid, se3_from_quaternion, transform_points
from oyster.registry import SOURCES
from oyster.structures import Boxes, Frame

PICKLE_WARNING = (
    "PandaSet .pkl.gz/.pkl files are Python pickles: reading one runs code chosen by whoever "
    "wrote it. Only read PandaSet files from a source you trust (the official download)."
)

#: PandaSet's 28 cuboid classes → oyster's classes (the paper groups vehicles, pedestrians and
#: cyclists; everything else is "other", which class-agnostic evaluation leaves out).
CLASS_MAP: dict[str, str] = {
    "Car": "vehicle",
    "Pickup Truck": "vehicle",
    "Medium-sized Truck": "vehicle",
    "Semi-truck": "vehicle",
    "Towed Object": "vehicle",
    "Other Vehicle - Construction Vehicle": "vehicle",
    "Other Vehicle - Uncommon": "vehicle",
    "Emergency Vehicle": "vehicle",
    "Bus": "vehicle",
    "Train": "vehicle",
    "Trolley": "vehicle",
    "Tram / Subway": "vehicle",
    "Pedestrian": "pedestrian",
    "Pedestrian with Object": "pedestrian",
    "Bicycle": "cyclist",
    "Motorcycle": "cyclist",
    "Personal Mobility Device": "cyclist",
    "Motorized Scooter": "cyclist",
    "Other Vehicle - Pedicab": "cyclist",
    "Animals - Bird": "other",
    "Animals - Other": "other",
    "Pylons": "other",
    "Road Barriers": "other",
    "Signs": "other",
    "Cones": "other",
    "Construction Signs": "other",
    "Temporary Construction Barriers": "other",
    "Rolling Containers": "other",
}

#: Sensor height (m) used when a sequence's road cannot be fitted (the Pandar64 on PandaSet's car
#: is about 1.8 m above the road; the synthetic sensor uses the same value).
DEFAULT_SENSOR_HEIGHT = 1.8

#: Number of evenly spaced frames of a sequence whose road planes estimate its sensor height.
HEIGHT_FRAMES = 5


def level_pose(world_from_lidar: np.ndarray, where: str = "pandaset source") -> np.ndarray:
    """Gravity-levelled ``(..., 4, 4)`` poses at the sensor: heading kept, roll and pitch dropped.

    The result's +x is the lidar's forward axis (+y_lidar) projected onto the world x-y plane, its
    +z is world +z and its origin is the sensor's position (metres, world frame).

    Args:
        world_from_lidar: ``(..., 4, 4)`` float64 SE(3) lidar poses (lidar x right, y forward).
        where: the file or log named in the error when a pose has no heading.

    Raises:
        DataError: a lidar's forward axis points straight up or down (no heading).
    """
    pose = np.asarray(world_from_lidar, dtype=np.float64)
    forward = pose[..., :3, 1]
    flat = np.hypot(forward[..., 0], forward[..., 1]).reshape(-1)
    if np.any(flat < 1e-6):
        raise DataError(f"{where}: the lidar pose (frame {int(np.flatnonzero(flat < 1e-6)[0])}) "
                        "points its forward axis (+y) straight up or down; its heading is "
                        "undefined")
    heading = np.arctan2(forward[..., 1], forward[..., 0])
    c, s = np.cos(heading), np.sin(heading)
    out = np.zeros(pose.shape)
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    out[..., 3, 3] = 1.0
    out[..., :3, 3] = pose[..., :3, 3]
    return out


def _pandas() -> Any:
    try:
        import pandas as pd
    except ImportError as exc:  # pragma: no cover - pandas is a declared extra
        raise ConfigError("the pandaset source needs pandas: pip install 'oyster-lidar[pandas]'"
                          ) from exc
    return pd


@SOURCES.register("pandaset")
class PandaSetSource(Source):
    """PandaSet sequences read from ``root``.

    Args:
        root: the folder holding the sequence folders (``001``, ``002``, …).
        sequences: optional list of sequence ids to expose (default: all found).
        sensor_height: metres from the road to the Pandar64; ``None`` estimates it per sequence
            (road-plane fit on a few frames, ``DEFAULT_SENSOR_HEIGHT`` when none fits).
        lidar_device: ``0`` the 360° Pandar64 (default), ``1`` the forward PandarGT.
    """

    name = "pandaset"

    def __init__(self, root: str | None = None, sequences: list[str] | None = None,
                 sensor_height: float | None = None, lidar_device: int = 0) -> None:
        if root is None:
            raise ConfigError("pandaset source needs root: the folder holding the sequences")
        if sensor_height is not None and (isinstance(sensor_height, bool)
                                          or not isinstance(sensor_height, numbers.Real)
                                          or not math.isfinite(sensor_height)):
            raise ConfigError(f"pandaset source: sensor_height must be a finite number of metres "
                              f"or null (estimate it), got {sensor_height!r}")
        if lidar_device not in (0, 1):
            raise ConfigError(f"pandaset source: lidar_device must be 0 or 1, got {lidar_device}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"pandaset source: root {str(self.root)!r} is not a folder")
        warnings.warn(PICKLE_WARNING, UserWarning, stacklevel=2)
        found = sorted(p.name for p in self.root.iterdir()
                       if (p / "lidar" / "poses.json").is_file())
        if sequences is not None:
            missing = [s for s in sequences if s not in found]
            if missing:
                raise DataError(f"pandaset source {str(self.root)!r}: no sequence(s) {missing} "
                                f"with lidar/poses.json; found: {found}")
            found = [str(s) for s in sequences]
        self._ids = found
        self.sensor_height = None if sensor_height is None else float(sensor_height)
        self.lidar_device = lidar_device
        self._meta: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._height: dict[str, float] = {}
        self._level: dict[str, np.ndarray] = {}

    def log_ids(self) -> list[str]:
        return list(self._ids)

    def num_frames(self, log_id: str) -> int:
        return len(self._lidar_poses(log_id)[0])

    def timestamps(self, log_id: str) -> np.ndarray:
        return self._lidar_poses(log_id)[0].copy()

    def poses(self, log_id: str) -> np.ndarray:
        out = self._levelled(log_id).copy()
        out[:, 2, 3] -= self._sensor_height(log_id)
        return out

    # -- reading -------------------------------------------------------------------------------
    def _lidar_poses(self, log_id: str) -> tuple[np.ndarray, np.ndarray]:
        if log_id not in self._meta:
            self.check_log(log_id)
            folder = self.root / log_id / "lidar"
            poses_raw = _read_json(folder / "poses.json")
            ts_path = folder / "timestamps.json"
            ts_raw = _read_json(ts_path)
            if not isinstance(poses_raw, list) or not isinstance(ts_raw, list):
                raise DataError(f"{folder}: poses.json and timestamps.json must hold lists")
            if len(poses_raw) != len(ts_raw):
                raise DataError(f"{folder}: poses.json has {len(poses_raw)} frames but "
                                f"timestamps.json has {len(ts_raw)}")
            poses = []
            for i, p in enumerate(poses_raw):
                try:
                    pos, q = p["position"], p["heading"]
                    t = [float(pos[k]) for k in "xyz"]
                    quat = [float(q[k]) for k in "wxyz"]
                    if not all(math.isfinite(v) for v in t + quat):
                        raise ValueError("non-finite value")
                    poses.append(se3_from_quaternion(t, quat))
                except (KeyError, TypeError, ValueError) as exc:
                    raise DataError(f"{folder / 'poses.json'}, frame {i}: bad or missing pose "
                                    f"({type(exc).__name__}: {exc}); expected position.x/y/z "
                                    "and heading.w/x/y/z") from exc
            try:
                secs = np.asarray(ts_raw, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise DataError(f"{ts_path}: timestamps must be numbers (seconds)") from exc
            if not np.all(np.isfinite(secs)):
                raise DataError(f"{ts_path}: non-finite timestamp at frame "
                                f"{int(np.flatnonzero(~np.isfinite(secs))[0])}")
            ts = check_timestamps(np.round(secs * 1e9).astype(np.int64), str(ts_path))
            self._meta[log_id] = (ts, check_poses(np.stack(poses) if poses else
                                                  np.zeros((0, 4, 4)), str(folder / "poses.json")))
        return self._meta[log_id]

    def _pickle_path(self, folder: Path, index: int) -> Path:
        for name in (f"{index:02d}.pkl.gz", f"{index:02d}.pkl", f"{index}.pkl.gz", f"{index}.pkl"):
            if (folder / name).is_file():
                return folder / name
        raise DataError(f"{folder}: missing {index:02d}.pkl.gz (or .pkl) for frame {index}")

    def _read_pickle(self, path: Path) -> Any:
        pd = _pandas()
        try:
            df = pd.read_pickle(path)
        except Exception as exc:  # noqa: BLE001 - truncated/corrupt pickles raise many kinds
            raise DataError(f"{path}: cannot read pickle ({type(exc).__name__}: {exc})") from exc
        if not isinstance(df, pd.DataFrame):
            raise DataError(f"{path}: expected a pandas DataFrame, got {type(df).__name__}")
        return df

    def _world_points(self, log_id: str, index: int) -> np.ndarray:
        """``(N, 3) float64`` points of the chosen device, world frame (metres)."""
        path = self._pickle_path(self.root / log_id / "lidar", index)
        df = self._read_pickle(path)
        missing = [c for c in "xyz" if c not in df.columns]
        if missing:
            raise DataError(f"{path}: missing column(s) {missing}; expected x, y, z, i, t, d")
        if "d" in df.columns:
            df = df[df["d"].to_numpy() == self.lidar_device]
        world = df[["x", "y", "z"]].to_numpy(dtype=np.float64)
        if not np.all(np.isfinite(world)):
            bad = int(np.flatnonzero(~np.isfinite(world).all(axis=1))[0])
            raise DataError(f"{path} (log {log_id!r}, frame {index}): point {bad} has a "
                            f"non-finite coordinate {world[bad].tolist()}")
        return world

    def _levelled(self, log_id: str) -> np.ndarray:
        """``(F, 4, 4)`` gravity-levelled poses at the sensor (``level_pose``), cached per log."""
        if log_id not in self._level:
            self._level[log_id] = level_pose(self._lidar_poses(log_id)[1],
                                             str(self.root / log_id / "lidar" / "poses.json"))
        return self._level[log_id]

    def _sensor_height(self, log_id: str) -> float:
        """Metres from the road to the sensor: the option, or the per-log estimate (cached)."""
        if self.sensor_height is not None:
            return self.sensor_height
        if log_id not in self._height:
            self._height[log_id] = self._estimate_height(log_id)
        return self._height[log_id]

    def _estimate_height(self, log_id: str) -> float:
        """Sensor height of a log: minus the median road-plane height of a few levelled frames.

        Up to ``HEIGHT_FRAMES`` evenly spaced frames are read; each one's points are expressed in
        the levelled frame centred at the sensor (``level_pose``) and the road is fitted with
        ``fit_road_plane``. Fits with the road at or above the sensor are discarded. Without any
        fit, warns and returns ``DEFAULT_SENSOR_HEIGHT``.
        """
        n = self.num_frames(log_id)
        heights: list[float] = []
        picks = np.zeros(0, np.int64)
        if n > 0:
            picks = np.unique(np.round(np.linspace(0, n - 1, min(HEIGHT_FRAMES, n))).astype(int))
            levelled = self._levelled(log_id)[picks]
            for index, world_from_level in zip(picks.tolist(), levelled, strict=True):
                level_from_world = invert_rigid(world_from_level)
                pts = transform_points(level_from_world, self._world_points(log_id, index))
                road = fit_road_plane(pts)
                if road is not None and road.height < 0.0:
                    heights.append(road.height)
        if not heights:
            warnings.warn(f"pandaset source {str(self.root)!r}, log {log_id!r}: no road plane "
                          f"found 5-30 m around the sensor in {len(picks)} frame(s); "
                          f"using the default sensor_height {DEFAULT_SENSOR_HEIGHT} m (set the "
                          "sensor_height option to override)", UserWarning, stacklevel=3)
            return DEFAULT_SENSOR_HEIGHT
        return float(-np.median(heights))

    def _frame(self, log_id: str, index: int) -> Frame:
        ts, world_from_lidar = self._lidar_poses(log_id)
        h = self._sensor_height(log_id)
        world = self._world_points(log_id, index)
        beam = infer_beam(transform_points(invert_rigid(world_from_lidar[index]), world))
        pose = self._levelled(log_id)[index].copy()
        pose[2, 3] -= h
        pts = transform_points(invert_rigid(pose), world)
        gt, meta = self._cuboids(log_id, index, pose, pts)
        meta["sensor_height"] = float(h)
        return Frame(pts.astype(np.float32), beam, int(ts[index]), pose, log_id, index, gt, meta)

    def _cuboids(self, log_id: str, index: int, world_from_ego: np.ndarray,
                 pts: np.ndarray) -> tuple[Boxes | None, dict[str, Any]]:
        folder = self.root / log_id / "annotations" / "cuboids"
        if not folder.is_dir():
            return None, {}
        path = self._pickle_path(folder, index)
        df = self._read_pickle(path)
        need = ["uuid", "label", "yaw", "position.x", "position.y", "position.z",
                "dimensions.x", "dimensions.y", "dimensions.z"]
        missing = [c for c in need if c not in df.columns]
        if missing:
            raise DataError(f"{path}: missing cuboid column(s) {missing}")
        if "cuboids.sensor_id" in df.columns:
            # -1: one cuboid for both lidars; 0/1: the copy made for that lidar in the overlap.
            df = df[df["cuboids.sensor_id"].to_numpy() != 1 - self.lidar_device]
        ego_from_world = invert_rigid(world_from_ego)
        centre_w = df[["position.x", "position.y", "position.z"]].to_numpy(dtype=np.float64)
        centre = centre_w @ ego_from_world[:3, :3].T + ego_from_world[:3, 3]
        yaw_w = df["yaw"].to_numpy(dtype=np.float64)
        heading_w = np.stack([-np.sin(yaw_w), np.cos(yaw_w), np.zeros_like(yaw_w)], axis=1)
        heading = heading_w @ ego_from_world[:3, :3].T
        yaw = np.arctan2(heading[:, 1], heading[:, 0])
        length = df["dimensions.y"].to_numpy(dtype=np.float64)
        width = df["dimensions.x"].to_numpy(dtype=np.float64)
        height = df["dimensions.z"].to_numpy(dtype=np.float64)
        labels = np.array([CLASS_MAP.get(str(x), "other") for x in df["label"]], dtype=object)
        where = f"{path} (log {log_id!r}, frame {index})"
        vals = np.stack([centre[:, 0], centre[:, 1], centre[:, 2], length, width, height, yaw],
                        axis=1).reshape(-1, 7)
        if not np.all(np.isfinite(vals)):
            raise DataError(f"{where}: cuboid {int(np.flatnonzero(~np.isfinite(vals).all(1))[0])} "
                            "has a non-finite value")
        gt = Boxes({"x": vals[:, 0], "y": vals[:, 1], "l": vals[:, 3], "w": vals[:, 4],
                    "yaw": vals[:, 6], "z": vals[:, 2], "h": vals[:, 5], "label": labels,
                    "track_id": stable_track_ids(df["uuid"])}, context=where)
        return gt, {"gt_num_points": count_points_in_boxes(pts, vals)}


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read JSON ({exc})") from exc
