"""``av2``: the Argoverse 2 Sensor dataset, read with pyarrow (the ``av2`` devkit is not needed).

Layout per log (``root/<log_id>/``, or ``root/<split>/<log_id>/``)::

    sensors/lidar/<timestamp_ns>.feather      x, y, z, intensity, laser_number, offset_ns:
                                              one sweep of the two stacked 32-beam lidars, in the
                                              egovehicle frame
    city_SE3_egovehicle.feather               timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m
                                              (poses at every sensor timestamp; the lidar
                                              sweeps' rows are used)
    annotations.feather                       timestamp_ns, track_uuid, category, length_m,
                                              width_m, height_m, qw…qz, tx_m…tz_m (egovehicle
                                              frame, box centre), num_interior_pts
    calibration/egovehicle_SE3_sensor.feather sensor_name, qw…qz, tx_m…tz_m
    map/*ground_height_surface*.npy           (H, W) float16 raster of the road's city z, metres,
                                              NaN off the drivable area
    map/*img_Sim2_city.json                   {"R": [r00, r01, r10, r11], "t": [tx, ty], "s": s}:
                                              the city x-y point p lies in raster cell
                                              (col, row) = round(s (R p + t)), read
                                              ``raster[row, col]`` (column = x, row = y)

Consecutive sweeps of a log are one sequence. ``laser_number`` is the beam id.

**Ego frame.** AV2's egovehicle frame is x forward, y left, z up with its origin at the centre of
the rear axle, about 0.3 m *above* the road. oyster's ego frame (``docs/conventions.md``: origin on
the road below the sensor) is that frame translated, never rotated, by::

    shift = (tx_up, ty_up, road_z)      ego point = AV2 point - shift      (boxes likewise)
    world_from_ego = city_SE3_egovehicle @ translation(shift)

where ``(tx_up, ty_up)`` is the ``up_lidar``'s x-y in ``egovehicle_SE3_sensor.feather`` (option
``origin_below_sensor``; off: 0, 0) and ``road_z`` (about -0.3 m) is the road height below that
point in AV2's frame. So ego points mapped by the pose are exactly the city points of the files.
``road_z`` is one value per log (the axle's height above the road is a constant of the vehicle, and
one value keeps the frame from jumping by the estimate's sweep-to-sweep noise, 2 cm std on
the real sample log), taken by the ``ground_source`` option:

* ``"map"`` (default): for each lidar sweep, the raster cells whose centres lie within
  :data:`MAP_RADIUS_M` of the new origin's city x-y are taken as city points (x, y, raster height),
  expressed in that sweep's egovehicle frame, and the median of their z is that sweep's road height
  (NaN cells skipped; a sweep with fewer than :data:`MAP_MIN_CELLS` valid cells has none);
  ``road_z`` is the median over the sweeps. A log without the two map files, or whose raster has
  no valid cells near the ego in any sweep, falls back to ``"lidar"`` with a warning naming it.
* ``"lidar"``: :func:`oyster.geometry.plane.fit_road_plane` (RANSAC on the lower half of the
  5-30 m ring) on up to :data:`LIDAR_SWEEPS` evenly spaced sweeps, median of the heights.
* ``"none"``: ``road_z = 0``, AV2's z kept (the road at z ≈ -0.3 m; not the oyster convention).

``frame.meta`` reports ``sensor_height`` (the up_lidar's height above the road: its ``tz_m`` minus
``road_z``; NaN without a calibration file), ``ground_source`` (``"map"``, ``"lidar"`` or
``"none"``: the one actually used) and ``axle_height`` (``-road_z``: AV2's origin above the road).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from oyster.data.sources.av2_map import (
    MAP_MIN_CELLS,
    MAP_RADIUS_M,
    SKIP_HINT,
    find_ground_map,
    read_ground_map,
)
from oyster.data.sources.base import (
    IndexedLogSource,
    check_poses,
    check_timestamps,
    stable_track_ids,
)
from oyster.errors import ConfigError, DataError
from oyster.geometry.plane import fit_road_plane
from oyster.geometry.transforms import se3_from_quaternion
from oyster.registry import SOURCES
from oyster.structures import Boxes, Frame

#: AV2 Sensor categories → oyster's classes. Two-wheelers and their riders are "cyclist"; the
#: rest that is neither a vehicle nor a pedestrian is "other" (left out of class-agnostic
#: evaluation).
CLASS_MAP: dict[str, str] = {
    "REGULAR_VEHICLE": "vehicle",
    "LARGE_VEHICLE": "vehicle",
    "BUS": "vehicle",
    "BOX_TRUCK": "vehicle",
    "TRUCK": "vehicle",
    "TRUCK_CAB": "vehicle",
    "VEHICULAR_TRAILER": "vehicle",
    "SCHOOL_BUS": "vehicle",
    "ARTICULATED_BUS": "vehicle",
    "RAILED_VEHICLE": "vehicle",
    "PEDESTRIAN": "pedestrian",
    "OFFICIAL_SIGNALER": "pedestrian",
    "BICYCLIST": "cyclist",
    "MOTORCYCLIST": "cyclist",
    "WHEELED_RIDER": "cyclist",
    "BICYCLE": "cyclist",
    "MOTORCYCLE": "cyclist",
}
SENSOR = "up_lidar"
#: Values of the ``ground_source`` option.
GROUND_SOURCES = ("map", "lidar", "none")
#: Most sweeps (evenly spaced over the log) fitted by the lidar road-plane estimate.
LIDAR_SWEEPS = 5
_POSE_COLS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def _read_feather(path: Path) -> Any:
    import pyarrow.feather as feather

    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return feather.read_table(path)
    except Exception as exc:  # noqa: BLE001 - truncated/corrupt files raise many kinds
        raise DataError(f"{path}: cannot read Feather ({type(exc).__name__}: {exc})") from exc


def _columns(table: Any, path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    missing = [c for c in names if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in names}


def _se3_rows(cols: dict[str, np.ndarray], path: Path, what: str) -> np.ndarray:
    """``(M, 4, 4)`` from quaternion + translation columns; errors name the row."""
    vals = np.stack([cols[c].astype(np.float64) for c in _POSE_COLS], axis=1)
    out = np.empty((len(vals), 4, 4))
    for i, v in enumerate(vals):
        if not np.all(np.isfinite(v)) or np.linalg.norm(v[:4]) < 1e-9:
            raise DataError(f"{path}: {what} {i} has a non-finite or zero quaternion/translation")
        out[i] = se3_from_quaternion(v[4:], v[:4])
    return out


def _translation(shift: np.ndarray) -> np.ndarray:
    """``(4, 4)`` pure translation by ``(3,)`` metres."""
    out = np.eye(4)
    out[:3, 3] = shift
    return out


def _read_points(path: Path, where: str) -> tuple[np.ndarray, Any]:
    """``(N, 3) float64`` x, y, z of a sweep file (AV2 egovehicle frame) and its table."""
    table = _read_feather(path)
    cols = _columns(table, path, ("x", "y", "z"))
    pts = np.stack([cols[c].astype(np.float64) for c in "xyz"], axis=1).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise DataError(f"{where}: point {bad} has a non-finite coordinate {pts[bad].tolist()}")
    return pts, table


@dataclass(frozen=True)
class _Ground:
    """How a log's AV2 frame becomes the ego frame: ``shift`` ``(3,)`` metres (ego = AV2 -
    shift), the up_lidar's height above the road (NaN if unknown) and the ground source used."""

    shift: np.ndarray
    sensor_height: float
    source: str


@SOURCES.register("av2")
class AV2Source(IndexedLogSource):
    """Argoverse 2 Sensor logs read from ``root``, in oyster's ego frame (module docstring).

    Args:
        root: a folder of log folders (or of split folders holding log folders).
        logs: optional list of log ids to expose (default: every log found).
        origin_below_sensor: move the origin in x, y to below the up_lidar (needs
            ``calibration/egovehicle_SE3_sensor.feather``); false keeps AV2's rear-axle x, y.
        ground_source: how the origin's z is put on the road: ``"map"`` (default: the log's
            ground-height raster, falling back to ``"lidar"`` with a warning when the log has no
            usable map), ``"lidar"`` (a road plane fitted to a few sweeps) or ``"none"`` (keep
            AV2's z: the road at about -0.3 m). ``frame.meta["ground_source"]`` says which one
            was used.
    """

    name = "av2"

    def __init__(self, root: str | None = None, logs: list[str] | None = None,
                 origin_below_sensor: bool = True, ground_source: str = "map") -> None:
        if root is None:
            raise ConfigError("av2 source needs root: the folder holding the log folders")
        if ground_source not in GROUND_SOURCES:
            raise ConfigError(f"av2 source: option ground_source must be one of "
                              f"{list(GROUND_SOURCES)}, got {ground_source!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"av2 source: root {str(self.root)!r} is not a folder")
        found: dict[str, Path] = {}
        for cand in sorted([*self.root.iterdir(), *self.root.glob("*/*")]):
            if (cand / "sensors" / "lidar").is_dir():
                found.setdefault(cand.name, cand)
        if logs is not None:
            missing = [x for x in logs if x not in found]
            if missing:
                raise DataError(f"av2 source {str(self.root)!r}: no log folder(s) {missing} with "
                                f"sensors/lidar; found: {sorted(found)}")
            found = {x: found[x] for x in logs}
        self._folders = found
        self.origin_below_sensor = bool(origin_below_sensor)
        self.ground_source = ground_source
        self._sweep_index: dict[str, tuple[np.ndarray, np.ndarray, list[Path]]] = {}
        self._index: dict[str, tuple[np.ndarray, np.ndarray, list[Path]]] = {}
        self._sensor_xyz: dict[str, np.ndarray] = {}
        self._grounds: dict[str, _Ground] = {}
        self._ann: dict[str, dict[int, dict[str, np.ndarray]] | None] = {}

    def log_ids(self) -> list[str]:
        return sorted(self._folders)

    def num_frames(self, log_id: str) -> int:
        return len(self._sweeps(log_id)[0])

    def timestamps(self, log_id: str) -> np.ndarray:
        return self._sweeps(log_id)[0].copy()

    def _calibration(self, log_id: str) -> tuple[np.ndarray, float]:
        """``(shift (3,), sensor_height)``: ego point = AV2 egovehicle point - shift, metres, and
        the up_lidar's height above the road (NaN if unknown). :func:`oyster.export.av2.av2_offset`
        adds ``shift`` back when writing AV2 annotations (the exact inverse of this source)."""
        ground = self._ground(log_id)
        return ground.shift.copy(), ground.sensor_height

    def _sensor_position(self, log_id: str) -> np.ndarray:
        """``(3,)`` the up_lidar's x, y, z in AV2's egovehicle frame, metres (NaN if unknown)."""
        if log_id not in self._sensor_xyz:
            path = self._folders[log_id] / "calibration" / "egovehicle_SE3_sensor.feather"
            if not path.is_file():
                if self.origin_below_sensor:
                    raise DataError(
                        f"{path}: file not found (log {log_id!r}): it gives the {SENSOR} position "
                        "the ego origin is moved below; restore it, or set options: "
                        "{origin_below_sensor: false} to keep AV2's rear-axle origin in x, y")
                self._sensor_xyz[log_id] = np.full(3, np.nan)
            else:
                cols = _columns(_read_feather(path), path, ("sensor_name", *_POSE_COLS))
                names = [str(n) for n in cols["sensor_name"]]
                if SENSOR not in names:
                    raise DataError(f"{path}: no {SENSOR!r} row in column 'sensor_name' "
                                    f"(log {log_id!r}; sensors: {names})")
                i = names.index(SENSOR)
                xyz = np.array([cols[c][i] for c in ("tx_m", "ty_m", "tz_m")], dtype=np.float64)
                if not np.all(np.isfinite(xyz)):
                    raise DataError(f"{path}: {SENSOR!r} row has a non-finite tx_m/ty_m/tz_m "
                                    f"{xyz.tolist()} (log {log_id!r})")
                self._sensor_xyz[log_id] = xyz
        return self._sensor_xyz[log_id]

    def _sweeps(self, log_id: str) -> tuple[np.ndarray, np.ndarray, list[Path]]:
        """``(T,) int64`` sweep timestamps, ``(T, 4, 4)`` AV2 ``city_SE3_egovehicle`` at them,
        and the sweep files (read once, cached)."""
        if log_id not in self._sweep_index:
            self.check_log(log_id)
            folder = self._folders[log_id]
            lidar = folder / "sensors" / "lidar"
            files = {}
            for p in lidar.glob("*.feather"):
                try:
                    files[int(p.stem)] = p
                except ValueError:
                    raise DataError(f"{p}: lidar files must be named <timestamp_ns>.feather"
                                    ) from None
            ts = check_timestamps(np.array(sorted(files), dtype=np.int64), str(lidar))
            path = folder / "city_SE3_egovehicle.feather"
            cols = _columns(_read_feather(path), path, ("timestamp_ns", *_POSE_COLS))
            pose_ts = cols["timestamp_ns"].astype(np.int64)
            row = {int(t): i for i, t in enumerate(pose_ts)}
            missing = [int(t) for t in ts if int(t) not in row]
            if missing:
                raise DataError(f"{path}: no pose for lidar sweep(s) {missing[:5]} "
                                f"(log {log_id!r})")
            take = np.array([row[int(t)] for t in ts], dtype=np.int64)
            sub = {c: v[take] for c, v in cols.items()}
            world_from_av2 = _se3_rows(sub, path, "pose row") if len(take) else np.zeros((0, 4, 4))
            self._sweep_index[log_id] = (ts, world_from_av2, [files[int(t)] for t in ts])
        return self._sweep_index[log_id]

    def _log(self, log_id: str) -> tuple[np.ndarray, np.ndarray, list[Path]]:
        if log_id not in self._index:
            ts, world_from_av2, files = self._sweeps(log_id)
            shift = self._ground(log_id).shift
            where = str(self._folders[log_id] / "city_SE3_egovehicle.feather")
            poses = check_poses(world_from_av2 @ _translation(shift), where)
            self._index[log_id] = (ts, poses, files)
        return self._index[log_id]

    def _ground(self, log_id: str) -> _Ground:
        """The log's shift to the ego frame, sensor height and ground source (cached)."""
        if log_id not in self._grounds:
            ts, world_from_av2, files = self._sweeps(log_id)
            sensor = self._sensor_position(log_id)
            shift = np.zeros(3)
            if self.origin_below_sensor:
                shift[:2] = sensor[:2]
            source = self.ground_source
            if not len(ts):
                source = "none"
            elif source == "map":
                road_z, why = self._road_from_map(log_id, world_from_av2 @ _translation(shift))
                if why is None:
                    shift[2] = road_z
                else:
                    source = "lidar"
                    shift[2] = self._road_from_lidar(log_id, files, shift, sensor[2], why)
                    warnings.warn(
                        f"av2 log {log_id!r}: {why}; the road height below the ego origin is "
                        f"fitted to the lidar sweeps instead (ground_source 'lidar': AV2's "
                        f"rear-axle origin {-shift[2]:.3f} m above the road)", UserWarning,
                        stacklevel=4)
            elif source == "lidar":
                shift[2] = self._road_from_lidar(log_id, files, shift, sensor[2], None)
            self._grounds[log_id] = _Ground(shift, float(sensor[2] - shift[2]), source)
        return self._grounds[log_id]

    def _road_from_map(self, log_id: str, world_from_origin: np.ndarray
                       ) -> tuple[float, str | None]:
        """Per-log road z below the origin from the map raster: ``(road_z, None)``, or
        ``(nan, why)`` when the log has no map or no valid raster cell near the ego."""
        found = find_ground_map(self._folders[log_id])
        if isinstance(found, str):
            return float("nan"), found
        per_sweep = read_ground_map(*found).road_height(world_from_origin)
        ok = np.isfinite(per_sweep)
        if not ok.any():
            return float("nan"), (f"the ground raster {found[0].name!r} has fewer than "
                                  f"{MAP_MIN_CELLS} valid cells within {MAP_RADIUS_M} m of the "
                                  f"ego in every one of the {len(per_sweep)} sweep(s)")
        return float(np.median(per_sweep[ok])), None

    def _road_from_lidar(self, log_id: str, files: list[Path], shift: np.ndarray,
                         sensor_z: float, why: str | None) -> float:
        """Per-log road z below the origin: median road-plane height of a few sweeps.

        Up to :data:`LIDAR_SWEEPS` evenly spaced sweeps are shifted to the origin (x, y only)
        and fitted by :func:`fit_road_plane`; fits with the road at or above the sensor are
        dropped. ``DataError`` when none fits.
        """
        n = len(files)
        picks = np.unique(np.round(np.linspace(0, n - 1, min(LIDAR_SWEEPS, n))).astype(int))
        heights = []
        for i in picks.tolist():
            pts, _ = _read_points(files[i], f"{files[i]} (log {log_id!r}, frame {i})")
            road = fit_road_plane(pts - [shift[0], shift[1], 0.0])
            if road is not None and not road.height >= sensor_z:
                heights.append(road.height)
        if not heights:
            lead = f"{why}, and " if why else ""
            raise DataError(f"av2 log {log_id!r}: {lead}no road plane was found 5-30 m around "
                            f"the ego in sweep(s) {[files[i].name for i in picks]}; "
                            f"{SKIP_HINT}")
        return float(np.median(heights))

    def _annotations(self, log_id: str) -> dict[int, dict[str, np.ndarray]] | None:
        if log_id not in self._ann:
            path = self._folders[log_id] / "annotations.feather"
            if not path.exists():
                self._ann[log_id] = None
            else:
                table = _read_feather(path)
                names = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m",
                         "height_m", *_POSE_COLS)
                cols = _columns(table, path, names)
                if "num_interior_pts" in table.column_names:
                    cols["num_interior_pts"] = table.column("num_interior_pts").to_numpy()
                ts = cols["timestamp_ns"].astype(np.int64)
                groups: dict[int, dict[str, np.ndarray]] = {}
                order = np.argsort(ts, kind="stable")
                uniq, start = np.unique(ts[order], return_index=True)
                ends = np.r_[start[1:], len(order)]
                for t, a, b in zip(uniq, start, ends, strict=True):
                    idx = order[a:b]
                    groups[int(t)] = {c: v[idx] for c, v in cols.items()}
                self._ann[log_id] = groups
        return self._ann[log_id]

    def _frame(self, log_id: str, index: int) -> Frame:
        ts, poses, files = self._log(log_id)
        ground = self._ground(log_id)
        path = files[index]
        where = f"{path} (log {log_id!r}, frame {index})"
        pts, table = _read_points(path, where)
        beam = (table.column("laser_number").to_numpy().astype(np.int16)
                if "laser_number" in table.column_names else None)
        pts -= ground.shift
        gt, meta = self._boxes(log_id, int(ts[index]), ground.shift, where)
        meta["sensor_height"] = ground.sensor_height
        meta["ground_source"] = ground.source
        meta["axle_height"] = float(-ground.shift[2]) + 0.0  # + 0.0: no -0.0
        return Frame(pts.astype(np.float32), beam, int(ts[index]), poses[index], log_id, index,
                     gt, meta)

    def _boxes(self, log_id: str, ts: int, shift: np.ndarray,
               where: str) -> tuple[Boxes | None, dict[str, Any]]:
        ann = self._annotations(log_id)
        if ann is None:
            return None, {}
        a = ann.get(ts)
        if a is None:
            return Boxes.empty(("z", "h", "label", "track_id")), {
                "gt_num_points": np.zeros(0, np.int64)}
        qw, qx, qy, qz = (a[c].astype(np.float64) for c in ("qw", "qx", "qy", "qz"))
        yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        labels = np.array([CLASS_MAP.get(str(c), "other") for c in a["category"]], dtype=object)
        gt = Boxes({"x": a["tx_m"].astype(np.float64) - shift[0],
                    "y": a["ty_m"].astype(np.float64) - shift[1],
                    "l": a["length_m"], "w": a["width_m"], "yaw": yaw,
                    "z": a["tz_m"].astype(np.float64) - shift[2], "h": a["height_m"],
                    "label": labels, "track_id": stable_track_ids(a["track_uuid"])},
                   context=f"{where} annotations")
        meta = {}
        if "num_interior_pts" in a:
            meta["gt_num_points"] = a["num_interior_pts"].astype(np.int64)
        return gt, meta
