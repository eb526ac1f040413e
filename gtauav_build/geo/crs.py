"""CRS helpers (pyproj)."""

from __future__ import annotations

import numpy as np

from ..errors import CRSError


def on_earth(lat: float, lon: float) -> bool:
    """Whether (lat, lon) in degrees is a point on the Earth (NaN is not)."""
    return abs(lat) <= 90 and abs(lon) <= 180


def lonlat_to_dataset(lon, lat, crs_wkt: str | None, source: str = "poses"):
    """WGS84 lon/lat to metres of the dataset's CRS (always_xy).

    Args:
        lon, lat: degrees.
        crs_wkt: the dataset's CRS; None (a local metric frame) cannot take lon/lat.
        source: the file the positions came from, for the error.

    Returns:
        (x, y) in metres.

    Raises:
        CRSError: the dataset has no CRS.
    """
    if not crs_wkt:
        raise CRSError(
            f"{source}: positions are given as lat/lon but the dataset is in a local metric frame "
            "(no CRS); give x, y in the dataset's frame instead"
        )
    from pyproj import CRS, Transformer

    tr = Transformer.from_crs(CRS.from_epsg(4326), CRS.from_wkt(crs_wkt), always_xy=True)
    x, y = tr.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
    return np.asarray(x), np.asarray(y)


def dataset_to_lonlat(x, y, crs_wkt: str | None):
    """Dataset coordinates to WGS84 degrees.

    Args:
        x, y: metres in ``crs_wkt``.
        crs_wkt: the dataset's CRS, or None for a local metric frame.

    Returns:
        (lon, lat) in degrees; (None, None) for a dataset without a CRS.
    """
    if not crs_wkt:
        return None, None
    from pyproj import CRS, Transformer

    tr = Transformer.from_crs(CRS.from_wkt(crs_wkt), CRS.from_epsg(4326), always_xy=True)
    lon, lat = tr.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
    return np.asarray(lon), np.asarray(lat)


def lonlat_by_map(xy, maps, crs_of: dict) -> np.ndarray:
    """Lon/lat of points that each lie in their own map's CRS.

    Args:
        xy: (N, 2) metres, point i in the CRS of map ``maps[i]``.
        maps: (N,) map names.
        crs_of: map name -> CRS WKT (None for a local metric frame).

    Returns:
        (N, 2) lon/lat in degrees; NaN for points of a map without a CRS.
    """
    xy = np.asarray(xy, np.float64)
    maps = np.asarray(maps, dtype=object)
    out = np.full(xy.shape, np.nan)
    for name in set(maps.tolist()):
        sel = maps == name
        lon, lat = dataset_to_lonlat(xy[sel, 0], xy[sel, 1], crs_of[name])
        if lon is not None:
            out[sel] = np.stack([lon, lat], -1)
    return out


def ground_distance(a_xy, a_map, b_xy, b_map, crs_of: dict) -> np.ndarray:
    """Metres between paired points a[i] and b[i], each in its own map's CRS.

    Args:
        a_xy, b_xy: (N, 2) metres.
        a_map, b_map: (N,) map names of the points.
        crs_of: map name -> CRS WKT.

    Returns:
        (N,) distances: planar within one map (as pairs.distance), geodesic on the WGS 84 ellipsoid between maps.
    """
    a_xy, b_xy = np.asarray(a_xy, np.float64), np.asarray(b_xy, np.float64)
    a_map, b_map = np.asarray(a_map, dtype=object), np.asarray(b_map, dtype=object)
    d = np.hypot(a_xy[:, 0] - b_xy[:, 0], a_xy[:, 1] - b_xy[:, 1])
    other = a_map != b_map
    if other.any():
        from pyproj import Geod

        a = lonlat_by_map(a_xy[other], a_map[other], crs_of)
        b = lonlat_by_map(b_xy[other], b_map[other], crs_of)
        d[other] = Geod(ellps="WGS84").inv(a[:, 0], a[:, 1], b[:, 0], b[:, 1])[2]
    return d
