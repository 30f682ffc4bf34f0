"""Rows of the recorder's rerun entities held and sent as columns: rerun's cost is ~0.2-0.4 ms a call whatever its
rows, so a run's series are sent a quarter second at a time (`RerunRecorder`) rather than a row per `log` call."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import rerun as rr


def scalar_columns(rows: list) -> Any:
    """Rows of one scalar series (a number, or one per obstacle slot) as rerun columns."""
    arrays = [np.atleast_1d(np.asarray(r, dtype=float)) for r in rows]
    return rr.Scalars.columns(scalars=np.concatenate(arrays)).partition([a.size for a in arrays])


def points_columns(rows: list) -> Any:
    """Rows of a point set, each (k, 3) [m], as rerun columns."""
    return rr.Points3D.columns(positions=np.concatenate(rows)).partition([len(r) for r in rows])


def ellipsoid_columns(rows: list) -> Any:
    """Rows (centre [m], radius [m]) of a sphere as rerun columns."""
    return rr.Ellipsoids3D.columns(centers=np.array([r[0] for r in rows]),
                                   half_sizes=np.array([[r[1]] * 3 for r in rows])).partition([1] * len(rows))


def strip_columns(rows: list) -> Any:
    """Rows of one line strip, each (K, 3) [m], as rerun columns."""
    return rr.LineStrips3D.columns(strips=rows).partition([1] * len(rows))


def transform_columns(scale: tuple[float, float, float]) -> Callable[[list], Any]:
    """Rows (translation [m], quaternion x, y, z, w) of a mesh's pose, scaled by its URDF `scale`, as rerun columns."""
    def columns(rows: list) -> Any:
        n = len(rows)
        return rr.Transform3D.columns(translation=np.array([r[0] for r in rows]), quaternion=np.array([r[1] for r in rows]),
                                      scale=None if scale == (1.0, 1.0, 1.0) else np.tile(scale, (n, 1)))
    return columns


class Series:
    """The rows of one entity waiting to be sent as one chunk (`send_columns`), and how they become columns."""

    __slots__ = ("columns", "times", "rows")

    def __init__(self, columns: Callable[[list], Any]) -> None:
        self.columns = columns
        self.times: list[float] = []
        self.rows: list = []
