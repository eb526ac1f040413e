"""Train/test splits: same-area (seeded random) and cross-area (spatially disjoint).

Cross-area: the test area is a polygon, by default the half of the mosaic
beyond the midline of its longer axis (east half when wider than
tall, south half otherwise), or polygons from a GeoJSON file. A query belongs
to the side of its location (mean of its footprint corners), a tile to the
side of its centre. Train queries keep only pairs with train-side tiles, so no
train pair references a tile centred in the test area; test queries keep all
their pairs (the gallery is all tiles). A tile that straddles the line thus
serves the side of its centre. A query whose footprint straddles (or touches)
the boundary is refused, so no test footprint overlaps a train footprint; a
query is test when its whole footprint lies in the test area.

A multi-map dataset (one map per flight) splits cross-area by map: the test
maps' queries are test, the others train. Maps do not overlap and a
footprint pairs only with its own map's tiles, so nothing straddles.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import shapely
from shapely.ops import transform

from ..errors import InputError, UsageError


def same_area(n: int, test_fraction: float, seed: int) -> np.ndarray:
    """The same-area split's test queries.

    Args:
        n: the number of queries.
        test_fraction: the share in test (1: every query, e.g. to score one's own flight zero-shot).
        seed: the seed of the draw.

    Returns:
        Boolean (n,) mask with round(test_fraction * n) members.
    """
    if not 0.0 < test_fraction <= 1.0:
        raise UsageError(f"--test-fraction {test_fraction}: must lie in (0, 1] (1 puts every pose in the test split)")
    rng = np.random.default_rng(seed)
    test = np.zeros(n, bool)
    test[rng.permutation(n)[: int(round(test_fraction * n))]] = True
    return test


def default_test_maps(names: list[str], test_fraction: float, seed: int) -> list[str]:
    """The test maps of a cross-area split by map, when none are named.

    Args:
        names: the dataset's maps.
        test_fraction: the share of maps in test.
        seed: the seed of the draw.

    Returns:
        round(test_fraction * n) names, at least one and at most n - 1, in name order.
    """
    if len(names) < 2:
        raise UsageError(f"a cross-area split by map needs at least two maps; the dataset has {len(names)}")
    if not 0.0 < test_fraction < 1.0:
        raise UsageError(f"--test-fraction {test_fraction}: must lie strictly between 0 and 1")
    k = min(max(1, int(round(test_fraction * len(names)))), len(names) - 1)
    rng = np.random.default_rng(seed)
    chosen = rng.permutation(len(names))[:k]
    return sorted(names[i] for i in chosen)


def default_test_region(coverage: tuple[float, float, float, float]):
    """The default cross-area test region: the half beyond the midline of the longer axis, and its description."""
    minx, miny, maxx, maxy = coverage
    if maxx - minx >= maxy - miny:
        mid = (minx + maxx) / 2
        return shapely.box(mid, miny, maxx, maxy), f"east half (x >= {mid:.2f})"
    mid = (miny + maxy) / 2
    return shapely.box(minx, miny, maxx, mid), f"south half (y < {mid:.2f})"


def read_test_region(path: Path, crs_wkt: str | None):
    """Polygons from GeoJSON. RFC 7946 coordinates are WGS84 lon/lat; a legacy
    "crs" member names another CRS; a dataset without CRS takes them as its own frame."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read as GeoJSON ({exc})") from exc
    feats = data.get("features", [data]) if isinstance(data, dict) else []
    geoms = []
    for i, f in enumerate(feats):
        g = f.get("geometry", f) if isinstance(f, dict) else None
        try:
            geom = shapely.geometry.shape(g)
        except Exception as exc:
            raise InputError(f"{path}: feature {i}: not a GeoJSON geometry ({exc})") from exc
        if geom.geom_type not in ("Polygon", "MultiPolygon"):
            raise InputError(f"{path}: feature {i} is a {geom.geom_type}; the test region must be polygons")
        geoms.append(geom)
    if not geoms:
        raise InputError(f"{path}: no polygon found")
    region = shapely.union_all(geoms)
    if crs_wkt:
        from pyproj import CRS, Transformer
        named = data.get("crs", {}).get("properties", {}).get("name") if isinstance(data, dict) else None
        src = CRS.from_user_input(named) if named else CRS.from_epsg(4326)
        dst = CRS.from_wkt(crs_wkt)
        if not src.equals(dst):
            tr = Transformer.from_crs(src, dst, always_xy=True)
            region = transform(tr.transform, region)
    if region.is_empty or region.area <= 0:
        raise InputError(f"{path}: the test region has no area")
    return region


def footprint_sides(region, corners: np.ndarray) -> np.ndarray:
    """+1 footprint inside the test region, -1 outside it, 0 straddling (or touching) its boundary."""
    polys = shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))
    inside = shapely.contains(region, polys)
    touches = shapely.intersects(region, polys)
    return np.where(inside, 1, np.where(touches, 0, -1))


def in_region(region, xy: np.ndarray) -> np.ndarray:
    """Which points ``xy`` (n, 2) lie strictly inside ``region`` (shapely's contains)."""
    return shapely.contains_xy(region, xy[:, 0], xy[:, 1])
