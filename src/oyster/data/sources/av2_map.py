"""The ground-height raster of an Argoverse 2 log: where the road is, in city coordinates.

An AV2 log's ``map/`` folder holds ``*ground_height_surface*.npy``, an ``(H, W)`` float16 raster of
the road's city z (metres, NaN off the drivable area), and ``*img_Sim2_city.json``,
``{"R": [r00, r01, r10, r11], "t": [tx, ty], "s": s}``: the city x-y point ``p`` lies in raster
cell ``(col, row) = round(s (R p + t))``, read ``raster[row, col]`` (column = x, row = y). The
``av2`` source (:mod:`oyster.data.sources.av2`) reads it to put its ego origin on the road.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oyster.errors import DataError

#: Radius (metres, city x-y) of the disc of map raster cells around the ego origin whose median
#: height is a sweep's road height.
MAP_RADIUS_M = 3.0
#: Fewest valid (non-NaN) raster cells in that disc for a sweep to have a map road height.
MAP_MIN_CELLS = 10
#: How an error about the map tells the user to do without it.
SKIP_HINT = "or set options: {ground_source: none} to keep AV2's rear-axle z"


@dataclass(frozen=True)
class GroundMap:
    """A log's ground-height raster and its ``img_Sim2_city`` transform.

    A city x-y point ``p`` (metres) lies in cell ``(col, row) = round(scale * (rotation @ p +
    translation))``; the road's city z there is ``height[row, col]``.

    Attributes:
        height: ``(H, W) float32`` city z of the road, metres; NaN off the drivable area.
        rotation: ``(2, 2) float64`` rotation of the Sim(2) transform.
        translation: ``(2,) float64`` metres.
        scale: cells per metre (3.33 for AV2's 0.3 m cells).
    """

    height: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def road_height(self, world_from_ego: np.ndarray, radius: float = MAP_RADIUS_M,
                    min_cells: int = MAP_MIN_CELLS) -> np.ndarray:
        """Road height below each ego origin, in that ego frame: ``(T,) float64`` metres.

        For pose ``t``, the cells whose centres lie within ``radius`` metres (city x-y) of the
        ego origin are the city points ``(x, y, height)``; they are mapped into the ego frame by
        ``inv(world_from_ego[t])`` and the median of their z is returned (NaN cells skipped).
        NaN where fewer than ``min_cells`` cells are valid.

        Args:
            world_from_ego: ``(T, 4, 4)`` city-from-ego poses.
            radius: disc radius, metres.
            min_cells: fewest valid cells for a value.
        """
        poses = np.asarray(world_from_ego, dtype=np.float64).reshape(-1, 4, 4)
        out = np.full(len(poses), np.nan)
        if not len(poses):
            return out
        centre = poses[:, :2, 3]                                           # (T, 2) city x-y
        base = np.round(self.scale * (centre @ self.rotation.T + self.translation))
        k = int(math.ceil(radius * self.scale)) + 1
        dc, dr = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1))
        cells = base.astype(np.int64)[:, None, :] + np.stack([dc.ravel(), dr.ravel()], axis=1)
        # cell centres in the city: p = R^-1 (cell / s - t), R a rotation: R^-1 = R^T
        xy = (cells / self.scale - self.translation) @ self.rotation          # (T, K, 2)
        rows, cols = self.height.shape
        inside = ((cells >= 0).all(axis=2) & (cells[..., 0] < cols) & (cells[..., 1] < rows)
                  & (np.linalg.norm(xy - centre[:, None], axis=2) <= radius))
        z = np.full(inside.shape, np.nan)
        z[inside] = self.height[cells[..., 1][inside], cells[..., 0][inside]]
        city = np.concatenate([xy, z[..., None]], axis=2) - poses[:, None, :3, 3]
        ego_z = np.einsum("tkj,tj->tk", city, poses[:, :3, 2])  # row 2 of R^T (p - t)
        ok = np.isfinite(ego_z).sum(axis=1) >= min_cells
        if ok.any():
            out[ok] = np.nanmedian(ego_z[ok], axis=1)
        return out


def find_ground_map(folder: Path) -> tuple[Path, Path] | str:
    """The raster and Sim(2) files of a log folder, or why there are none (a sentence)."""
    mdir = folder / "map"
    rasters = sorted(mdir.glob("*ground_height_surface*.npy")) if mdir.is_dir() else []
    sims = sorted(mdir.glob("*img_Sim2_city.json")) if mdir.is_dir() else []
    if not mdir.is_dir():
        return f"no map folder {str(mdir)!r}"
    for found, what in ((rasters, "*ground_height_surface*.npy"), (sims, "*img_Sim2_city.json")):
        if not found:
            return f"no {what} in {str(mdir)!r}"
        if len(found) > 1:
            raise DataError(f"{mdir}: several {what} files {[p.name for p in found]}; "
                            f"keep one, {SKIP_HINT}")
    return rasters[0], sims[0]


def read_ground_map(raster_path: Path, sim2_path: Path) -> GroundMap:
    """Load a ground-height raster (``.npy``) and its ``img_Sim2_city`` JSON; ``DataError`` naming
    the file and field when either is unreadable or malformed."""
    try:
        height = np.load(raster_path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - truncated/corrupt files raise many kinds
        raise DataError(f"{raster_path}: cannot read the ground-height raster "
                        f"({type(exc).__name__}: {exc}); {SKIP_HINT}") from exc
    if height.ndim != 2 or not np.issubdtype(height.dtype, np.floating):
        raise DataError(f"{raster_path}: the ground-height raster must be a 2-D float array, got "
                        f"shape {height.shape} dtype {height.dtype}; {SKIP_HINT}")
    try:
        sim = json.loads(sim2_path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{sim2_path}: cannot read JSON ({exc}); {SKIP_HINT}") from exc
    if not isinstance(sim, dict):
        raise DataError(f"{sim2_path}: expected an object with fields R, t, s; {SKIP_HINT}")

    def field(name: str, size: int) -> np.ndarray:
        try:
            val = np.asarray(sim[name], dtype=np.float64).reshape(-1)
        except (KeyError, TypeError, ValueError):
            val = np.zeros(0)
        if val.size != size or not np.all(np.isfinite(val)):
            raise DataError(f"{sim2_path}: field {name!r} must be {size} finite number(s), got "
                            f"{sim.get(name)!r}; {SKIP_HINT}")
        return val

    rot, trans, scale = field("R", 4).reshape(2, 2), field("t", 2), float(field("s", 1)[0])
    if not np.allclose(rot @ rot.T, np.eye(2), atol=1e-4) or np.linalg.det(rot) < 0:
        raise DataError(f"{sim2_path}: field 'R' must be a 2x2 rotation (row-major), got "
                        f"{sim['R']!r}; {SKIP_HINT}")
    if scale <= 0:
        raise DataError(f"{sim2_path}: field 's' must be > 0 (cells per metre), got {scale}; "
                        f"{SKIP_HINT}")
    return GroundMap(height.astype(np.float32), rot, trans, scale)


__all__ = ["MAP_MIN_CELLS", "MAP_RADIUS_M", "SKIP_HINT", "GroundMap", "find_ground_map",
           "read_ground_map"]
