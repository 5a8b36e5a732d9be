"""``synthetic``: a ray-cast LiDAR world, the built-in default data set.

A simulated Hesai Pandar64 (the 64-beam table bundled in ``oyster/resources``, 0.2° azimuth steps,
10 Hz, ~1.8 m above the ground, 200 m range) drives through procedural street scenes
(:mod:`oyster.data.sources.scene`). Every ray returns its nearest hit among the ground plane and all
boxes (:mod:`oyster.data.sources.raycast`), then gets Gaussian range noise and may be dropped
(a base rate plus a range- and reflectivity-dependent fall-off).

Determinism: log ``i``'s scene is drawn from ``(seed, i)`` and frame ``j``'s noise from
``(seed, i, j)``, so ``frame(log, j)`` never depends on which frames were read before.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from oyster.atomic import atomic_write
from oyster.data.sources.base import Source
from oyster.data.sources.raycast import GROUND, NO_HIT, RayGrid, cast
from oyster.data.sources.scene import (
    KIND_LABEL,
    KINDS,
    VEHICLE_SHAPES,
    Scene,
    actor_parts,
    make_scene,
    to_ego,
)
from oyster.data.sources.sensor import pandar64
from oyster.errors import ConfigError
from oyster.registry import SOURCES
from oyster.structures import Boxes, Frame

# Timestamps: an arbitrary fixed epoch, logs one day apart, frames at the frame rate.
_EPOCH_NS = 1_600_000_000_000_000_000
_LOG_GAP_NS = 86_400 * 10**9
# Bump when the simulator's output changes, so stale caches are not reused. 2: rounded cars, one
# reflectivity per actor (``vehicle_shape="cuboid"`` gives version 1's frames).
_FORMAT_VERSION = 2


@SOURCES.register("synthetic")
class SyntheticSource(Source):
    """The synthetic LiDAR world.

    Args:
        root: optional cache folder (same as ``cache_dir``).
        num_logs: number of logs, named ``"{prefix}-000"``, ``"{prefix}-001"``, ….
        frames_per_log: frames per log (10 Hz).
        seed: world seed.
        vehicle_density: moving vehicles per 100 m of lane.
        pedestrian_density: pedestrians per 100 m of sidewalk.
        cyclist_density: cyclists per 100 m per road side.
        parked_fraction: occupancy of parking slots, in [0, 1].
        background: multiplier on trees, bushes, signs and street furniture.
        sensor_height: sensor height above the ground, metres.
        max_range: metres.
        range_noise: standard deviation of the Gaussian range noise, metres.
        drop_prob: probability that any return is lost.
        azimuth_step_deg: azimuth resolution, degrees.
        frame_rate: Hz.
        gt_min_points: keep ground-truth boxes with at least this many points (0 keeps all
            actors within ``max_range``).
        vehicle_shape: ``"rounded"``: cars with rounded plan-view corners, a tucked sill and a
            tapering cabin, the outline measured on real Argoverse 2 vehicles, and one
            reflectivity per actor (its paint); ``"cuboid"``: format version 1's world (a body
            box under a cabin box, one reflectivity per part box), which made the tables of
            ``docs/results.md`` dated before 2026-12-24's change.
        cache_dir: if set, each generated frame is stored there (``.npz``, atomic writes) and read
            back on later calls, keyed by every option above.
        prefix: log id prefix.
        memory_cache: keep this many recent frames in memory (sweep stacking reads each frame
            several times); callers get copies, so mutating a frame never alters the cache.
    """

    name = "synthetic"

    def __init__(
        self,
        root: str | None = None,
        num_logs: int = 8,
        frames_per_log: int = 50,
        seed: int = 0,
        vehicle_density: float = 2.0,
        pedestrian_density: float = 3.0,
        cyclist_density: float = 0.6,
        parked_fraction: float = 0.6,
        background: float = 1.0,
        sensor_height: float = 1.8,
        max_range: float = 200.0,
        range_noise: float = 0.02,
        drop_prob: float = 0.03,
        azimuth_step_deg: float = 0.2,
        frame_rate: float = 10.0,
        gt_min_points: int = 1,
        cache_dir: str | None = None,
        prefix: str = "synth",
        memory_cache: int = 16,
        vehicle_shape: str = "rounded",
    ) -> None:
        if num_logs < 1 or frames_per_log < 1:
            raise ConfigError(f"synthetic source: num_logs and frames_per_log must be >= 1, got "
                              f"{num_logs} and {frames_per_log}")
        if not 0.0 <= drop_prob < 1.0 or not 0.0 <= parked_fraction <= 1.0:
            raise ConfigError("synthetic source: drop_prob must be in [0, 1) and parked_fraction "
                              f"in [0, 1], got {drop_prob} and {parked_fraction}")
        cols = 360.0 / azimuth_step_deg
        if azimuth_step_deg <= 0 or abs(cols - round(cols)) > 1e-6:
            raise ConfigError(f"synthetic source: azimuth_step_deg must divide 360, got "
                              f"{azimuth_step_deg}")
        if frame_rate <= 0 or max_range <= 0 or sensor_height <= 0:
            raise ConfigError(
                "synthetic source: frame_rate, max_range and sensor_height must be > 0")
        if vehicle_shape not in VEHICLE_SHAPES:
            raise ConfigError(f"synthetic source: vehicle_shape must be one of "
                              f"{sorted(VEHICLE_SHAPES)}, got {vehicle_shape!r}")
        self.options: dict[str, Any] = dict(
            num_logs=int(num_logs), frames_per_log=int(frames_per_log), seed=int(seed),
            vehicle_density=float(vehicle_density), pedestrian_density=float(pedestrian_density),
            cyclist_density=float(cyclist_density), parked_fraction=float(parked_fraction),
            background=float(background), sensor_height=float(sensor_height),
            max_range=float(max_range), range_noise=float(range_noise),
            drop_prob=float(drop_prob), azimuth_step_deg=float(azimuth_step_deg),
            frame_rate=float(frame_rate), gt_min_points=int(gt_min_points), prefix=str(prefix),
            vehicle_shape=str(vehicle_shape),
        )
        self._ids = [f"{prefix}-{i:03d}" for i in range(num_logs)]
        table = pandar64()
        self.grid = RayGrid(table.elevation, table.azimuth_offset, int(round(cols)))
        self._dirs = self.grid.directions()
        self._scenes: dict[str, Scene] = {}
        cache = cache_dir or root
        self.cache_dir = Path(cache) / self._cache_key() if cache else None
        self._memory: OrderedDict[tuple[str, int], Frame] = OrderedDict()
        self._memory_size = max(int(memory_cache), 0)

    # -- Source interface ----------------------------------------------------------------------
    def log_ids(self) -> list[str]:
        return list(self._ids)

    def num_frames(self, log_id: str) -> int:
        self.check_log(log_id)
        return self.options["frames_per_log"]

    def timestamps(self, log_id: str) -> np.ndarray:
        self.check_log(log_id)
        i = self._ids.index(log_id)
        step = int(round(1e9 / self.options["frame_rate"]))
        return _EPOCH_NS + i * _LOG_GAP_NS + step * np.arange(self.num_frames(log_id),
                                                              dtype=np.int64)

    def poses(self, log_id: str) -> np.ndarray:
        return self.scene(log_id).ego_pose(self._times(log_id))

    def scene(self, log_id: str) -> Scene:
        """The log's world (drawn once from ``(seed, log index)``, then kept)."""
        self.check_log(log_id)
        if log_id not in self._scenes:
            i = self._ids.index(log_id)
            o = self.options
            rng = np.random.default_rng([o["seed"], i, 0])
            self._scenes[log_id] = make_scene(
                rng, duration=o["frames_per_log"] / o["frame_rate"], log_index=i,
                sensor_height=o["sensor_height"], vehicle_density=o["vehicle_density"],
                pedestrian_density=o["pedestrian_density"], cyclist_density=o["cyclist_density"],
                parked_fraction=o["parked_fraction"], background=o["background"],
            )
        return self._scenes[log_id]

    def _frame(self, log_id: str, index: int) -> Frame:
        key = (log_id, index)
        if key in self._memory:
            self._memory.move_to_end(key)
            return _copy(self._memory[key])
        frame = self._load_or_simulate(log_id, index)
        if self._memory_size:
            self._memory[key] = frame
            while len(self._memory) > self._memory_size:
                self._memory.popitem(last=False)
            return _copy(frame)
        return frame

    def _load_or_simulate(self, log_id: str, index: int) -> Frame:
        path = None
        if self.cache_dir is not None:
            path = self.cache_dir / log_id / f"{index:06d}.npz"
            if path.exists():
                try:
                    return self._from_cache(path, log_id, index)
                except (OSError, ValueError, KeyError):
                    pass  # a damaged cache entry is simply regenerated
        frame = self.simulate(log_id, index)
        if path is not None:
            self._to_cache(path, frame)
        return frame

    # -- simulation ----------------------------------------------------------------------------
    def simulate(self, log_id: str, index: int) -> Frame:
        """Ray-cast frame ``index`` of ``log_id`` (no cache)."""
        o = self.options
        scene = self.scene(log_id)
        i = self._ids.index(log_id)
        t = index / o["frame_rate"]
        pose = scene.ego_pose(np.array([t]))[0]
        actors = to_ego(scene.actor_boxes(t), pose)
        parts, owner = actor_parts(actors, scene.kind, vehicle_shape=o["vehicle_shape"])
        static = to_ego(scene.static, pose)
        boxes = np.concatenate([parts, static])
        # Only what the sensor can reach; keeps the ray-box candidate list short.
        near = np.hypot(boxes[:, 0], boxes[:, 1]) < o["max_range"] + 30.0
        box_idx = np.flatnonzero(near)

        c, s = pose[0, 0], pose[1, 0]
        gx, gy = scene.grade
        slope = (gx * c + gy * s, -gx * s + gy * c)
        rng_m, hit = cast(self.grid, self._dirs, scene.sensor_height, slope, boxes[near],
                          o["max_range"])
        hit = np.where(hit >= 0, box_idx[np.maximum(hit, 0)], hit)

        rng = np.random.default_rng([o["seed"], i, index + 1])
        valid = np.isfinite(rng_m)
        # Surface reflectivity: ground 0.5, actors (their paint: one value for all their parts)
        # and background boxes drawn once per log and kept fixed.
        refl_rng = np.random.default_rng([o["seed"], i, 0, 1])
        if o["vehicle_shape"] == "cuboid":  # version 1: one draw per part box
            refl_box = refl_rng.uniform(0.25, 1.0, len(boxes))
        else:
            refl_surface = refl_rng.uniform(0.25, 1.0, len(actors) + len(static))
            refl_box = np.concatenate([refl_surface[owner], refl_surface[len(actors):]])
        refl = np.where(hit >= 0, refl_box[np.maximum(hit, 0)], 0.5)
        # Returns fade out near the range a surface of this reflectivity can be seen at
        # (~ 1/r^2 lidar equation: reach grows with sqrt(reflectivity)).
        reach = o["max_range"] * np.sqrt(refl)
        p_drop = o["drop_prob"] + (1.0 - o["drop_prob"]) / (
            1.0 + np.exp(-(rng_m - reach) / (0.08 * reach)))
        keep = valid & (rng.random(rng_m.shape) >= p_drop)
        r = rng_m[keep] + rng.normal(0.0, o["range_noise"], int(keep.sum())).astype(np.float32)
        r = np.maximum(r, 0.1)
        beam = np.broadcast_to(np.arange(self.grid.elevation.shape[0])[:, None], keep.shape)[keep]
        pts = self._dirs[keep] * r[:, None]
        pts[:, 2] += scene.sensor_height
        hit_kept = hit[keep]

        # Ground truth: actor boxes (ego frame) with their point counts.
        actor_of_hit = np.full(len(boxes), -1, np.int64)
        actor_of_hit[: len(parts)] = owner
        counts = np.bincount(actor_of_hit[hit_kept[hit_kept >= 0]][
            actor_of_hit[hit_kept[hit_kept >= 0]] >= 0], minlength=len(actors))
        in_range = np.hypot(actors[:, 0], actors[:, 1]) <= o["max_range"]
        sel = np.flatnonzero(in_range & (counts >= o["gt_min_points"]))
        labels = np.array([KIND_LABEL[KINDS[k]] for k in scene.kind[sel]], dtype=object)
        gt = Boxes(
            {"x": actors[sel, 0], "y": actors[sel, 1], "l": actors[sel, 3], "w": actors[sel, 4],
             "yaw": actors[sel, 6], "z": actors[sel, 2], "h": actors[sel, 5], "label": labels,
             "track_id": scene.track_base + sel},
            context=f"synthetic log {log_id!r}, frame {index}",
        )
        meta = {
            "gt_num_points": counts[sel].astype(np.int64),
            "sensor_height": scene.sensor_height,
            "hit_kind": np.where(hit_kept == GROUND, 0, np.where(
                actor_of_hit[np.maximum(hit_kept, 0)] >= 0, 1, 2)).astype(np.int8),
        }
        assert not np.any(hit_kept == NO_HIT)
        return Frame(pts.astype(np.float32), beam.astype(np.int16),
                     int(self.timestamps(log_id)[index]), pose, log_id, index, gt, meta)

    # -- cache ---------------------------------------------------------------------------------
    def _times(self, log_id: str) -> np.ndarray:
        return np.arange(self.num_frames(log_id)) / self.options["frame_rate"]

    def _cache_key(self) -> str:
        blob = json.dumps({**self.options, "version": _FORMAT_VERSION}, sort_keys=True)
        return "synthetic-" + hashlib.sha1(blob.encode()).hexdigest()[:12]

    def _to_cache(self, path: Path, frame: Frame) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        gt = frame.gt
        arrays = dict(
            points=frame.points, beam=frame.beam, pose=frame.pose,
            timestamp_ns=np.int64(frame.timestamp_ns),
            gt_bev=gt.bev, gt_z=gt.z, gt_h=gt.h, gt_label=np.asarray(gt.label, dtype=str),
            gt_track_id=gt.track_id, gt_num_points=frame.meta["gt_num_points"],
            hit_kind=frame.meta["hit_kind"], sensor_height=np.float64(frame.meta["sensor_height"]),
        )
        atomic_write(path, lambda f: np.savez(f, **arrays))

    def _from_cache(self, path: Path, log_id: str, index: int) -> Frame:
        with np.load(path, allow_pickle=False) as z:
            gt = Boxes.from_bev(z["gt_bev"], z=z["gt_z"], h=z["gt_h"],
                                label=z["gt_label"].astype(object), track_id=z["gt_track_id"])
            meta = {"gt_num_points": z["gt_num_points"], "hit_kind": z["hit_kind"],
                    "sensor_height": float(z["sensor_height"])}
            return Frame(z["points"], z["beam"], int(z["timestamp_ns"]), z["pose"], log_id,
                         index, gt, meta)


def _copy(f: Frame) -> Frame:
    """A copy of ``f`` whose arrays can be mutated without touching the original."""
    gt = None if f.gt is None else Boxes({k: v.copy() for k, v in f.gt.to_dict().items()})
    meta = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in f.meta.items()}
    return Frame(f.points.copy(), f.beam.copy(), f.timestamp_ns, f.pose.copy(), f.log_id,
                 f.index, gt, meta)
