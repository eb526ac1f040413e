"""CRS helpers (pyproj)."""

from __future__ import annotations

import numpy as np

from ..errors import CRSError


def lonlat_to_dataset(lon, lat, crs_wkt: str | None, source: str = "poses"):
    """WGS84 lon/lat -> dataset CRS metres (always_xy)."""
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
    if not crs_wkt:
        return None, None
    from pyproj import CRS, Transformer

    tr = Transformer.from_crs(CRS.from_wkt(crs_wkt), CRS.from_epsg(4326), always_xy=True)
    lon, lat = tr.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
    return np.asarray(lon), np.asarray(lat)
