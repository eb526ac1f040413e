"""`gtauav pair`'s three tables (queries, pairs, rejects), written a block of poses at a time.

Each table streams to a temporary file (tables/format.py DatasetTableStream) and is renamed into place when the
run ends, so ten million poses never hold their tables in memory at once; the files are the bytes one block
would give (tests/test_pairing.py compares them).
"""

from __future__ import annotations

import contextlib
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..geo.camera import resolve_intrinsics
from ..geo.crs import dataset_to_lonlat
from ..geo.footprint import CORNER_NAMES
from ..tables.format import DatasetTableStream
from ..tables.geoparquet import EncodedGeometry, polygon_wkb
from ..tables.labels import LABELS, POSITIVE, SEMIPOSITIVE, Thresholds
from .pairs import PairArrays
from .poses import Poses, query_ids


@dataclass
class Accepted:
    """The accepted poses of a block: their rows in the block and their footprints on the ground."""

    rows: np.ndarray  # indices into the block's rows
    corners: np.ndarray  # (n, 4, 2) footprint corners, map CRS
    areas: np.ndarray
    in_map: np.ndarray  # share of each footprint on its map
    group: np.ndarray  # each query's map, by its number
    ring: np.ndarray  # (n, K, 2) the footprint polygons: the corners on flat ground, the outline on terrain
    heights: tuple | None = None  # (camera z, ground z under it) on terrain

    @property
    def location(self) -> np.ndarray:
        """Footprint centres: the mean of the corners (queries.loc_x, loc_y)."""
        return self.corners.mean(axis=1)


class TileColumns:
    """zoom, offset, id and centre of every row of the tile table (all maps)."""

    def __init__(self, table):
        self.zoom = table.column("zoom").to_numpy().astype(np.int64)
        self.offset = table.column("offset").to_numpy().astype(np.int64)
        self.tile_id = table.column("tile_id").combine_chunks()
        b = {c: table.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")}
        self.centers = np.stack([(b["minx"] + b["maxx"]) / 2, (b["miny"] + b["maxy"]) / 2], -1)


@dataclass
class Target:
    """Where and how the tables are written: the dataset, its geometry CRS, each map's CRS (and its name in a
    dataset of several), the tiles, the label rule and the altitude reference of rows without one."""

    dataset: Path
    geometry_crs: str | None
    map_crs: list
    map_names: list | None  # None: one map, no map column
    tiles: TileColumns
    thresholds: Thresholds
    alt_ref: str


def footprint_geometry(ring: np.ndarray, group: np.ndarray, target: Target) -> EncodedGeometry:
    """Footprint polygons in the dataset's geometry CRS, as WKB: a map's own CRS, or lon/lat for a dataset of
    several maps, whose maps' metres are converted to it (docs/formats.md).

    Args:
        ring: (n, K, 2) the polygons' vertices, metres of each one's map.
        group: (n,) each one's map number.
        target: the dataset's CRSs.

    Returns:
        The EncodedGeometry (WKB, types, bounding box).
    """
    out = ring.copy()
    for k, crs_wkt in enumerate(target.map_crs):
        sel = group == k
        if sel.any() and crs_wkt != target.geometry_crs:
            out[sel, :, 0], out[sel, :, 1] = dataset_to_lonlat(ring[sel, :, 0], ring[sel, :, 1], crs_wkt)
    return polygon_wkb(out)


class PairTables:
    """The three tables of one pairing run, a block of poses at a time, and what the summary counts.

    Args:
        target: the dataset and its tiles.
        geometry: the queries' footprints over the whole run (geoparquet.merge_geometry; GeoParquet's metadata).
    """

    def __init__(self, target: Target, geometry: EncodedGeometry):
        self.target = target
        self._stack = contextlib.ExitStack()
        self._streams = {name: DatasetTableStream(target.dataset, name, geometry if name == "queries" else None,
                                                  target.geometry_crs) for name in ("queries", "pairs", "rejects")}
        self.counts = Counter()
        self.by_label_zoom: Counter = Counter()
        self.refused: Counter = Counter()
        self.refused_examples: dict[str, list[str]] = {}

    def __enter__(self) -> "PairTables":
        for stream in self._streams.values():
            self._stack.enter_context(stream)
        return self

    def __exit__(self, kind, error, trace) -> bool:
        return self._stack.__exit__(kind, error, trace)

    def close(self) -> None:
        """Finish the temporary files (they are renamed into place when the block ends)."""
        for stream in self._streams.values():
            stream.close()

    def add_pairs(self, poses: Poses, accepted: Accepted, test: np.ndarray, pairs: PairArrays) -> tuple:
        """Write one block's pairs and refused rows (its queries follow with :meth:`add_queries`, once the caller
        has let the pairs go: the two sets of columns are never held together).

        Args:
            poses: the block's rows, refused ones with their reasons.
            accepted: its accepted poses and their footprints.
            test: (len(accepted.rows),) which of them are test queries.
            pairs: their pairs, in query order (query: the index into accepted).

        Returns:
            What add_queries needs of the pairs: query ids, positives and semi-positives per query.
        """
        n = len(accepted.rows)
        query_id = np.array(query_ids(poses.image[accepted.rows]), dtype=object)
        codes = self.target.thresholds.codes(pairs.iou)
        n_pos = np.bincount(pairs.query[codes == LABELS.index(POSITIVE)], minlength=n)
        n_semi = np.bincount(pairs.query[codes == LABELS.index(SEMIPOSITIVE)], minlength=n)
        self._streams["pairs"].write(self._pair_columns(query_id, accepted, test, pairs, codes))
        refused = np.flatnonzero(~poses.ok)
        self._streams["rejects"].write({
            "row": poses.first_row + refused + 1, "image": poses.image[refused], "reason": poses.reason[refused],
            "source": np.full(len(refused), str(poses.source)),
        })
        self._count(poses, codes, pairs, test, n_pos)
        return query_id, n_pos, n_semi

    def add_queries(self, poses: Poses, accepted: Accepted, test: np.ndarray, written: tuple) -> None:
        """Write one block's queries, after its pairs.

        Args:
            poses: the block's rows.
            accepted: its accepted poses and their footprints.
            test: (len(accepted.rows),) which of them are test queries.
            written: what :meth:`add_pairs` returned for the block.
        """
        query_id, n_pos, n_semi = written
        side = np.where(test, "test", "train")
        poly = footprint_geometry(accepted.ring, accepted.group, self.target).wkb
        self._streams["queries"].write(self._query_columns(poses, accepted, query_id, side, n_pos, n_semi), poly)

    def _pair_columns(self, query_id, accepted: Accepted, test, pairs: PairArrays, codes) -> dict:
        """pairs.parquet's columns for a block's pairs."""
        tiles, location = self.target.tiles, accepted.location
        centers = tiles.centers[pairs.tile]
        return {
            "query_id": _take_strings(query_id, pairs.query),
            "tile_id": tiles.tile_id.take(pa.array(pairs.tile)),
            "zoom": tiles.zoom[pairs.tile],
            "offset": tiles.offset[pairs.tile],
            "iou": pairs.iou,
            "label": _take_strings(LABELS, codes),
            "distance": np.hypot(location[pairs.query, 0] - centers[:, 0], location[pairs.query, 1] - centers[:, 1]),
            "split": _take_strings(("train", "test"), test.astype(np.int8)[pairs.query]),
        }

    def _count(self, poses: Poses, codes, pairs: PairArrays, test, n_pos) -> None:
        """The manifest's counts and the summary's, over the blocks so far."""
        c, refused = self.counts, int((~poses.ok).sum())
        c["queries_in"] += len(poses)
        c["queries"] += len(test)
        c["refused"] += refused
        c["pairs"] += int(len(pairs.query))
        c["positive_pairs"] += int((codes == LABELS.index(POSITIVE)).sum())
        c["semipositive_pairs"] += int((codes == LABELS.index(SEMIPOSITIVE)).sum())
        for s, members in (("train", ~test), ("test", test)):
            c[f"queries_{s}"] += int(members.sum())
            c[f"without_positive_{s}"] += int((members & (n_pos == 0)).sum())
        zoom = self.target.tiles.zoom[pairs.tile]
        kinds, sizes = np.unique(np.stack([codes.astype(np.int64), zoom]), axis=1, return_counts=True)
        self.by_label_zoom.update({(LABELS[k], int(z)): int(m) for (k, z), m in zip(kinds.T.tolist(), sizes.tolist())})
        for i in np.flatnonzero(~poses.ok):
            kind = reason_kind(poses.reason[i])
            self.refused[kind] += 1
            examples = self.refused_examples.setdefault(kind, [])
            if len(examples) < 3:
                examples.append(f"row {poses.first_row + i + 1} ({poses.image[i] or 'no image name'}): "
                                f"{poses.reason[i]}")

    def manifest_counts(self) -> dict:
        """The counts as dataset.json's pairing.counts records them."""
        c = self.counts
        return {
            "queries_in": c["queries_in"], "queries": c["queries"], "refused": c["refused"], "pairs": c["pairs"],
            "positive_pairs": c["positive_pairs"], "semipositive_pairs": c["semipositive_pairs"],
            "queries_per_split": {s: c[f"queries_{s}"] for s in ("train", "test")},
            "without_positive": {s: c[f"without_positive_{s}"] for s in ("train", "test")},
        }

    def _query_columns(self, poses: Poses, accepted: Accepted, query_id, side, n_pos, n_semi) -> dict:
        """queries.parquet's columns (tables/format.py QUERIES) for a block's accepted poses."""
        keep = accepted.rows
        fx, fy, cx, cy = resolve_intrinsics(poses.fx[keep], poses.fy[keep], poses.cx[keep], poses.cy[keep],
                                            poses.hfov[keep], poses.vfov[keep], poses.width[keep], poses.height[keep])
        cols = {"query_id": query_id, "image": poses.image[keep], "row": poses.first_row + keep + 1,
                "pose_digest": poses.digest[keep]}
        if self.target.map_names is not None:
            cols["map"] = np.asarray(self.target.map_names, dtype=object)[accepted.group]
        for name in ("x", "y"):
            cols[f"cam_{name}"] = getattr(poses, name)[keep]
        for name in ("alt", "roll", "pitch", "yaw", "hfov", "vfov"):
            cols[name] = getattr(poses, name)[keep]
        cols.update(fx=fx, fy=fy, cx=cx, cy=cy, width=poses.width[keep].astype(np.int64),
                    height=poses.height[keep].astype(np.int64), loc_x=accepted.location[:, 0],
                    loc_y=accepted.location[:, 1], footprint_area=accepted.areas, in_map_share=accepted.in_map,
                    split=side, n_positive=n_pos, n_semipositive=n_semi)
        if poses.lat is not None:
            cols["lat"], cols["lon"] = poses.lat[keep], poses.lon[keep]
        if accepted.heights is not None:
            cols["alt_ref"] = poses.alt_refs(self.target.alt_ref)[keep]
            cols["cam_z"], cols["ground_z"] = accepted.heights
        for k, name in enumerate(CORNER_NAMES):
            cols[f"corner_{name}_x"] = accepted.corners[:, k, 0]
            cols[f"corner_{name}_y"] = accepted.corners[:, k, 1]
        return cols


def _take_strings(values, index: np.ndarray) -> pa.Array:
    """values[index] as an Arrow string array: the strings copied into one buffer, no Python object a row."""
    return pa.array([str(v) for v in values], pa.string()).take(pa.array(index))


def reason_kind(reason: str) -> str:
    """Group reasons for the summary: drop the row-specific numbers."""
    return re.sub(r"-?\d+(\.\d+)?", "#", reason)
