"""`gtauav validate`: files, geometry, labels, content and splits of a dataset.

Each check adds findings at level "error" (the dataset is wrong: exit 1),
"warning" (worth a look) or "info". Content flags (low-texture or mostly
invalid images) also go to DATASET/flags.parquet, which `gtauav pair
--drop-flagged` reads to leave those views and tiles out.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import shapely

from ..dataset import Dataset
from ..errors import DatasetError, InputError, one_line
from ..geo.crs import lonlat_to_dataset
from ..geo.footprint import CORNER_NAMES, corner_polygons, corners_from_columns
from ..matching.refine import read_localized
from ..pairing.iou import polygon_area, quad_box_iou
from ..tables.atomic import write_text_atomic
from ..tables.flags import write_flags
from ..tables.format import TABLES
from ..tables.geoparquet import read_geometry
from ..tables.images import read_image
from ..tables.labels import Thresholds
from ..tables.lock import locked
from ..tables.manifest import require_paired
from ..tables.renders import read_records, view_mismatch
from ..tiles.grid import TileGrid, tile_name_scheme

REQUIRED = {
    "tiles": ["tile_id", "zoom", "offset", "x", "y", "path", "minx", "miny", "maxx", "maxy", "valid_fraction", "geometry"],
    "queries": ["query_id", "image", "split", "loc_x", "loc_y", "footprint"],
    "pairs": ["query_id", "tile_id", "iou", "label"],
}
ALSO_READ = {"tiles": ["map"], "pairs": [],  # where present
             "queries": ["map", "pose_digest", "cam_z"] + [f"corner_{c}_{a}" for c in CORNER_NAMES for a in "xy"]}


@dataclass
class Finding:
    """One finding of `gtauav validate`: its level, the check, a message and the ids concerned."""
    level: str
    check: str
    message: str
    ids: list = field(default_factory=list)


@dataclass
class Report:
    """The findings of one validation."""
    dataset: str
    findings: list = field(default_factory=list)
    flags: list = field(default_factory=list)  # (kind, id, score, reason, file) for flags.parquet
    checked: dict = field(default_factory=dict)  # what was checked: the tiles version, the tables' fingerprints

    def add(self, level, check, message, ids=()):
        """Record a finding.

        Args:
            level: error, warning or info.
            check: the check's name (files, schema, crs, ...).
            message: the finding, one line.
            ids: the query or tile ids concerned (the first 50 kept).
        """
        ids = [str(i) for i in ids]
        self.findings.append(Finding(level, check, message, ids[:50]))

    @property
    def errors(self):
        """The error-level findings."""
        return [f for f in self.findings if f.level == "error"]

    def to_json(self) -> dict:
        """The report as validation.json holds it."""
        counts = {lvl: sum(f.level == lvl for f in self.findings) for lvl in ("error", "warning", "info")}
        return {"dataset": self.dataset, "checked": self.checked, "counts": counts,
                "findings": [asdict(f) for f in self.findings]}

    def lines(self) -> list[str]:
        """The findings as printed lines, errors first."""
        out = []
        for f in self.findings:
            ids = f" ({', '.join(f.ids[:5])}{', ...' if len(f.ids) > 5 else ''})" if f.ids else ""
            out.append(f"{f.level.upper():7s} {f.check}: {f.message}{ids}")
        c = self.to_json()["counts"]
        out.append(f"{c['error']} error(s), {c['warning']} warning(s)")
        return out


def _grey_std(img: np.ndarray) -> float:
    small = cv2.resize(img, (64, 64), interpolation=cv2.INTER_AREA)
    return float(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).std())


def _dhash(img: np.ndarray) -> int:
    g = cv2.cvtColor(cv2.resize(img, (9, 8), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    bits = (g[:, 1:] > g[:, :-1]).ravel()
    return int(np.packbits(bits).view(">u8")[0])


def validate(dataset: Path, decode: bool = True, texture_threshold: float = 6.0, min_valid: float = 0.5,
             localized: Path | None = None) -> Report:
    """`gtauav validate`: check a dataset's files, geometry, labels, image content and splits.

    Args:
        dataset: the dataset.
        decode: decode every image (content checks); False checks files and tables only.
        texture_threshold: the texture score below which an image is flagged.
        min_valid: the valid-pixel share below which a tile is reported mostly nodata.
        localized: a `gtauav localize` report: also name the photos whose matched heading disagrees with their
            pose's yaw.

    Returns:
        The Report (findings and flags); :func:`write_outputs` writes it.
    """
    ds = Dataset.of(dataset)
    dataset = ds.path
    rep = Report(str(dataset))
    man = ds.manifest
    present = [n for n in ("tiles", "queries", "pairs") if ds.table_path(n).exists()]
    rep.checked = {"tiles_version": (man.get("tiles") or {}).get("version"), "tables": ds.fingerprints(present)}
    tables = {}  # by table name: validate reads what is there, broken tables included
    for table, cols in REQUIRED.items():
        path = ds.table_path(table)
        name = path.name
        if not path.exists():
            if table == "tiles" or man.get("pairing"):
                rep.add("error", "files", f"{name} is missing")
            continue
        try:  # only the columns the checks use: a million queries' other columns would cost gigabytes
            have = pq.read_schema(path).names
            missing = [c for c in cols if c not in have]
            if missing:
                rep.add("error", "schema", f"{name} lacks column(s) {', '.join(missing)}")
                continue
            t = pq.read_table(path, columns=[c for c in have if c in cols or c in ALSO_READ[table]])
        except Exception as exc:
            rep.add("error", "schema", f"{name} does not read as Parquet ({one_line(exc)})")
            continue
        tables[table] = t
    if "tiles" not in tables:
        return rep
    tiles = tables["tiles"].to_pydict()
    crs_wkt = man.get("crs_wkt")
    _check_crs(rep, dataset, tables, crs_wkt)
    _check_tiles(rep, dataset, man, tiles, decode, texture_threshold, min_valid)
    if "queries" in tables:
        _check_queries(rep, dataset, man, tables, tiles, decode, texture_threshold)
    if localized is not None:
        _check_headings(rep, dataset, localized)
    return rep


def _check_headings(rep: Report, dataset: Path, localized: Path) -> None:
    """A warning naming the photos whose match faces elsewhere than their yaw says (a flipped heading)."""
    table, metrics = read_localized(localized, dataset)
    if "heading_disagrees" not in table.column_names:
        rep.add("warning", "heading", f"{localized}: written by an older `gtauav localize` without headings; rerun it")
        return
    rows = table.to_pylist()
    compared = [r for r in rows if r["heading_disagrees"] is not None]
    bad = [r for r in compared if r["heading_disagrees"]]
    tol = metrics.get("heading", {}).get("tolerance_deg", 30.0)
    if bad:
        gaps = ", ".join(f"{r['query_id']} {r['heading_gap_deg']:.0f} deg" for r in bad[:5])
        rep.add("warning", "heading", f"{len(bad)} of {len(compared)} localized photos face more than {tol:g} degrees "
                f"from their pose's yaw ({gaps}{', ...' if len(bad) > 5 else ''}): metadata heading wrong (often "
                "flipped by 180); `gtauav poses refine` writes poses with the matched heading", [r["query_id"] for r in bad])
    else:
        rep.add("info", "heading", f"{len(compared)} localized photos: every matched heading within {tol:g} degrees "
                "of the pose's yaw")


def _check_crs(rep, dataset, tables, crs_wkt):
    from pyproj import CRS

    want = CRS.from_wkt(crs_wkt) if crs_wkt else None
    for table, t in tables.items():
        name = TABLES[table].file
        meta = (t.schema.metadata or {}).get(b"geo")
        if meta is None:
            if table != "pairs":
                rep.add("error", "crs", f"{name} has no GeoParquet metadata")
            continue
        geo = json.loads(meta)
        crs = geo["columns"][geo["primary_column"]].get("crs")
        got = CRS.from_json_dict(crs) if crs else None
        same = (got is None and want is None) or (got is not None and want is not None and got.equals(want))
        if not same:
            rep.add("error", "crs", f"{name}: CRS {got.name if got else None} differs from the manifest's "
                    f"{want.name if want else None}")


def _grids(section: dict) -> dict:
    """map name (None for a single-map dataset) -> TileGrid."""
    if section.get("kind") == "multi-map":
        return {m: TileGrid.from_dict(v["grid"]) for m, v in section["maps"].items()}
    return {None: TileGrid.from_dict(section["grid"])} if "grid" in section else {}


def _check_tiles(rep, dataset, man, tiles, decode, threshold, min_valid):
    ids = tiles["tile_id"]
    dup = sorted(i for i, k in Counter(ids).items() if k > 1)
    if dup:
        rep.add("error", "ids", f"{len(dup)} tile id(s) appear more than once", dup)
    section = man.get("tiles", {})
    if section.get("tile_count") is not None and section["tile_count"] != len(ids):
        rep.add("error", "manifest", f"tiles.parquet has {len(ids)} rows, dataset.json says {section['tile_count']}")
    multi = section.get("kind") == "multi-map"
    grids = _grids(section)
    z, o, x, y = (np.asarray(tiles[c]) for c in ("zoom", "offset", "x", "y"))
    tile_map = np.asarray(tiles["map"], dtype=object) if multi else np.full(len(ids), None, dtype=object)
    for name, grid in grids.items():
        mine = tile_map == name
        want = np.zeros((len(ids), 4))
        for zz in np.unique(z[mine]):
            for oo in np.unique(o[mine & (z == zz)]):
                sel = mine & (z == zz) & (o == oo)
                want[sel] = np.stack(grid.tile_bounds_array(int(zz), int(oo), x[sel], y[sel]), -1)
        got = np.stack([np.asarray(tiles[c]) for c in ("minx", "miny", "maxx", "maxy")], -1)
        bad = np.flatnonzero(mine & (np.abs(got - want).max(1) > 1e-6 * max(1.0, grid.extent)))
        if len(bad):
            where = f" of map {name}" if multi else ""
            rep.add("error", "geometry", f"{len(bad)} tile(s) whose bounds disagree with the grid{where}",
                    [ids[i] for i in bad])
    # files by path relative to the dataset: maps of a multi-map dataset reuse the same tile names
    folders = [f"maps/{m}/satellite" for m in grids] if multi else ["satellite"]
    on_disk = {f"{f}/{p.name}" for f in folders if (dataset / f).is_dir() for p in (dataset / f).iterdir()}
    names = list(tiles["path"])
    schemes = {s: [n for n in on_disk if tile_name_scheme(n) == s] for s in ("zoom_offset_x_y", "zoom_x_y")}
    other = sorted(on_disk - set(schemes["zoom_offset_x_y"]) - set(schemes["zoom_x_y"]))
    if schemes["zoom_offset_x_y"] and schemes["zoom_x_y"]:
        rep.add("error", "naming", f"satellite/ mixes two naming schemes: {len(schemes['zoom_offset_x_y'])} "
                "{zoom}_{offset}_{x}_{y} and " f"{len(schemes['zoom_x_y'])} " "{zoom}_{x}_{y}", schemes["zoom_x_y"][:10])
    if other:
        rep.add("warning", "naming", f"{len(other)} file(s) in satellite/ follow no tile naming scheme", other)
    missing = [n for n in names if n not in on_disk]
    if missing:
        rep.add("error", "files", f"{len(missing)} tile file(s) in tiles.parquet are missing", missing)
    orphans = sorted(on_disk - set(names) - set(other))
    if orphans:
        rep.add("warning", "files", f"{len(orphans)} tile file(s) are not in tiles.parquet", orphans)
    flags = rep.flags
    low_valid = [i for i, v in zip(ids, tiles["valid_fraction"]) if v < min_valid]
    if low_valid:
        rep.add("warning", "content", f"{len(low_valid)} tile(s) mostly nodata (valid fraction < {min_valid})", low_valid)
        flags += [("tile", i, float(v), "mostly nodata", p)
                  for i, v, p in zip(ids, tiles["valid_fraction"], tiles["path"]) if v < min_valid]
    if decode:
        size = {name: grid.tile_size for name, grid in grids.items()}
        items = [(tid, dataset, path, size.get(m)) for tid, path, m in zip(ids, tiles["path"], tile_map) if path in on_disk]
        _scan_images(rep, "tile", items, threshold)


def _check_queries(rep, dataset, man, tables, tiles, decode, threshold):
    q = tables["queries"]
    qd = {c: q.column(c).to_pylist() for c in ("query_id", "image", "split", "map", "pose_digest") if c in q.column_names}
    qd.update({c: q.column(c).to_numpy() for c in q.column_names if c.startswith("corner_")})
    qids = qd["query_id"]
    if len(set(qids)) != len(qids):
        seen, dup = set(), []
        for i in qids:
            (dup.append(i) if i in seen else seen.add(i))
        rep.add("error", "ids", f"{len(dup)} query id(s) appear more than once", dup)
    pairing = man.get("pairing", {})
    if pairing:
        try:
            require_paired(dataset, man)
        except DatasetError as exc:  # stale or interrupted: what train, eval and export would refuse
            rep.add("error", "manifest", str(exc).split(": ", 1)[1])
    counts = pairing.get("counts", {})
    if counts.get("queries") is not None and counts["queries"] != len(qids):
        rep.add("error", "manifest", f"queries.parquet has {len(qids)} rows, dataset.json says {counts['queries']}")
    multi = man.get("tiles", {}).get("kind") == "multi-map"
    qmap = np.asarray(qd["map"], dtype=object) if multi else np.full(len(qids), None, dtype=object)
    # the geometry column of a multi-map dataset is lon/lat; the checks below need each map's metres
    fps = read_geometry(q, "footprint")
    if multi:  # the corners are the footprint on flat ground; on a DEM it is the outline, taken back to metres
        fps = _in_map_metres(fps, qmap, man) if "cam_z" in qd else corner_polygons(corners_from_columns(qd))
    imported = "imported_from" in pairing.get("arguments", {})
    if imported:
        rep.add("info", "geometry", "imported dataset without footprints: footprint and IoU checks skipped")
        fps = np.array([None] * len(qids), dtype=object)
    else:
        _check_footprints(rep, man, qids, qmap, fps)
    if tables.get("pairs") is not None:
        _check_pairs(rep, tables["pairs"], q, qids, tiles, fps, pairing, imported)
    _check_images(rep, dataset, qd, decode, threshold)
    if pairing.get("split", {}).get("kind") == "cross-area" and not imported:
        _check_split_overlap(rep, np.asarray(qd["split"]), qids, qmap, fps)


def _in_map_metres(fps, qmap, man) -> np.ndarray:
    """Lon/lat footprints of a dataset of several maps, each in its own map's metres."""
    maps = man["tiles"]["maps"]
    out = np.array(fps, dtype=object)
    for name in set(qmap.tolist()):
        sel = np.flatnonzero(qmap == name)
        crs = maps[name]["crs_wkt"]
        out[sel] = shapely.transform(fps[sel], lambda xy, crs=crs: np.column_stack(
            lonlat_to_dataset(xy[:, 0], xy[:, 1], crs, TABLES["queries"].file)))
    return out


def _check_footprints(rep, man, qids, qmap, fps) -> None:
    """Invalid footprints, and footprints with less of their area on their map than pair's --min-in-map."""
    good = shapely.is_valid(fps) & (shapely.area(fps) > 0)
    invalid = [qids[i] for i in np.flatnonzero(~good)]
    if invalid:
        rep.add("error", "geometry", f"{len(invalid)} invalid footprint(s)", invalid)
    # pair's rule: a footprint may reach past the mosaic's edge by less than 1 - min_in_map of its area
    min_in_map = (man.get("pairing") or {}).get("arguments", {}).get("min_in_map", 1.0)  # older datasets: inside
    partly, too_far = [], []
    for name, grid in _grids(man.get("tiles", {})).items():
        mosaic = shapely.box(*grid.bounds)
        sel = good & (qmap == name)
        out = np.flatnonzero(sel & ~shapely.contains(mosaic.buffer(1e-6), np.where(sel, fps, None)))
        share = shapely.area(shapely.intersection(fps[out], mosaic)) / shapely.area(fps[out])
        for i, s_ in zip(out, share):
            (too_far if s_ < min_in_map - 1e-9 else partly).append(qids[i])
    if too_far:
        rep.add("error", "geometry", f"{len(too_far)} footprint(s) have less than {100 * min_in_map:.0f}% of their "
                "area on the mosaic (pair's --min-in-map)", too_far)
    if partly:
        rep.add("info", "geometry", f"{len(partly)} footprint(s) reach past the mosaic's edge, each with at least "
                f"{100 * min_in_map:.0f}% on it (queries.parquet in_map_share)", partly)


def _check_pairs(rep, pairs, q, qids, tiles, fps, pairing, imported) -> None:
    """Pair ids that match nothing, IoUs and labels against the footprints, queries without a positive."""
    # ids as row numbers, computed in Arrow: Python dicts of a few million pairs would cost gigabytes
    qa = pc.index_in(pairs.column("query_id"), value_set=q.column("query_id"))
    ta = pc.index_in(pairs.column("tile_id"), value_set=pa.array(tiles["tile_id"]))
    known_q = ~np.asarray(qa.is_null())
    unknown_rows = np.flatnonzero(~known_q | np.asarray(ta.is_null()))
    qi, ti = (np.asarray(a.fill_null(-1), np.int64) for a in (qa, ta))  # -1: no such id
    p = {"query_id": pairs.column("query_id"), "tile_id": pairs.column("tile_id"),
         "iou": pairs.column("iou").to_numpy(), "label": pairs.column("label").to_numpy(zero_copy_only=False)}
    if len(unknown_rows):
        unknown = sorted({str(p[c][int(i)]) for i in unknown_rows[:1000] for c in ("query_id", "tile_id")}
                         - set(tiles["tile_id"]) - set(qids))
        rep.add("error", "ids", f"{len(unknown_rows)} pair(s) in pairs.parquet name an id that matches no tile "
                "or query", unknown)
    elif not imported:
        _check_labels(rep, p, qi, ti, fps, tiles, pairing)
    positive = np.zeros(len(qids), bool)
    positive[qi[(p["label"] == "positive") & known_q]] = True
    none = [qids[i] for i in np.flatnonzero(~positive)]
    if none:
        rep.add("warning", "labels", f"{len(none)} of {len(qids)} queries have no positive tile", none)


def _check_split_overlap(rep, split, qids, qmap, fps) -> None:
    """Test footprints that overlap train ones of the same map, in a cross-area split."""
    test, train = np.flatnonzero(split == "test"), np.flatnonzero(split == "train")
    tree = shapely.STRtree(fps[train])
    a, b = tree.query(fps[test], predicate="intersects")
    same = qmap[test][a] == qmap[train][b]  # metres of different maps are different frames
    a, b = a[same], b[same]
    overl = [g for g in (shapely.intersection(fps[test][a], fps[train][b])) if g.area > 1e-6]
    if len(overl):
        rep.add("error", "splits", f"{len(overl)} test/train footprint pair(s) overlap in a cross-area split",
                sorted({qids[test[i]] for i in a})[:50])


def _check_labels(rep, p, qi, ti, fps, tiles, pairing, chunk: int = 1 << 18):
    """Each pair's IoU recomputed from the footprints and tile bounds (in chunks: bounded memory), and
    each label against the recorded thresholds."""
    # footprints as vertex arrays: quadrilaterals on flat ground, 32-gons on a DEM (the ring's closing vertex
    # dropped); a query without one (None) gets NaN, so its pairs are named
    counts = shapely.get_num_coordinates(fps)
    k = max(int(counts.max(initial=5)) - 1, 4)
    corners = np.full((len(fps), k, 2), np.nan)
    for n in set(counts.tolist()) - {0}:
        sel = counts == n
        ring = shapely.get_coordinates(fps[sel]).reshape(-1, n, 2)[:, :-1]
        corners[sel] = np.concatenate([ring, np.repeat(ring[:, -1:], k - (n - 1), axis=1)], axis=1)  # repeat: no area
    areas = np.abs(polygon_area(corners))
    boxes = np.stack([np.asarray(tiles[c]) for c in ("minx", "miny", "maxx", "maxy")], -1)
    stored = np.asarray(p["iou"])
    bad = []
    for a in range(0, len(qi), chunk):
        q, t = qi[a:a + chunk], ti[a:a + chunk]
        iou = quad_box_iou(corners[q], areas[q], boxes[t])
        bad.extend((a + np.flatnonzero(~(np.abs(iou - stored[a:a + chunk]) <= 1e-6))).tolist())
    if len(bad):
        rep.add("error", "labels", f"{len(bad)} pair(s) whose IoU recomputed from the tables differs from the stored value",
                [f"{p['query_id'][i]}/{p['tile_id'][i]}" for i in bad[:50]])
    args = pairing.get("arguments", {})
    pos, semi = args.get("pos"), args.get("semi")
    if pos is not None and semi is not None:
        want = Thresholds(pos, semi).label(stored)
        wrong = np.flatnonzero(want != np.asarray(p["label"]))
        if len(wrong):
            rep.add("error", "labels", f"{len(wrong)} pair label(s) disagree with the recorded thresholds "
                    f"(pos {pos}, semi {semi})", [f"{p['query_id'][i]}/{p['tile_id'][i]}" for i in wrong[:50]])


def _check_images(rep, dataset, qd, decode, threshold):
    folder = Dataset(dataset).drone_images
    if not folder.is_dir():
        rep.add("info", "files", "no drone/images/ yet (render them or copy them in)")
        return
    on_disk = {p.name for p in folder.iterdir()}
    names = qd["image"]
    missing = [n for n in names if n not in on_disk]
    if missing:
        rep.add("error", "files", f"{len(missing)} drone image(s) in queries.parquet are missing", missing)
    _check_render_records(rep, dataset, folder, qd)
    refused = set()
    rejects = Dataset(dataset).table_path("rejects")
    if rejects.exists():
        refused = set(pq.read_table(rejects).column("image").to_pylist())
    orphans = sorted(on_disk - set(names) - refused)
    if orphans:
        rep.add("warning", "files", f"{len(orphans)} drone image(s) are not in queries.parquet", orphans)
    of_refused = sorted((on_disk - set(names)) & refused)
    if of_refused:
        rep.add("info", "files", f"{len(of_refused)} drone image(s) belong to refused pose rows (rejects.parquet)",
                of_refused)
    if not decode:
        return
    ds_rel = folder.relative_to(dataset)
    items = [(qid, dataset, str(ds_rel / name), None) for qid, name in zip(qd["query_id"], names) if name in on_disk]
    hashes = _scan_images(rep, "query", items, threshold)
    dups = [ids for ids in hashes.values() if len(ids) > 1]
    if dups:
        rep.add("warning", "content", f"{len(dups)} group(s) of duplicate drone images (equal 64-bit dHash)",
                ["=".join(d) for d in dups])


def _check_render_records(rep, dataset, folder, qd) -> None:
    """Views whose render record (drone/renders.parquet) names another pose than their query's, or that an
    interrupted render left pending."""
    records = read_records(dataset)
    if not records or "pose_digest" not in qd:
        return
    why = {name: view_mismatch(records.get(name), folder / name, digest)
           for name, digest in zip(qd["image"], qd["pose_digest"])}
    other = [name for name, w in why.items() if w == "other pose"]
    pending = [name for name, w in why.items() if w == "pending"]
    if other:
        rep.add("error", "files", f"{len(other)} drone image(s) were rendered from another pose than their query's; "
                "rerun `gtauav render` with the pose file, then `gtauav pair`", other)
    if pending:
        rep.add("error", "files", f"{len(pending)} drone image(s) were left unfinished by an interrupted `gtauav "
                "render`; rerun it", pending)


def _scan_images(rep: Report, kind: str, items, threshold: float) -> dict[int, list]:
    """Decode each (id, dataset, path in the dataset, expected side or None): report images that do not
    decode (each checked from its header first: a FIFO, a declared size too big) or have the wrong size, and
    near-uniform ones, flagging the latter; return {dHash: [ids]} for the duplicate check."""
    what = {"tile": "tile file(s)", "query": "drone image(s)"}[kind]
    looks = {"tile": "tile(s)", "query": "drone view(s)"}[kind]
    broken, why, wrong_size, flat, hashes = [], [], [], [], {}
    for item_id, root, rel, side in items:
        try:  # drone views decode reduced (a JPEG at 1/8 still has 256 px): the checks below use 64 x 64
            img = read_image(root / rel, min_side=None if side else 256)
        except InputError as exc:
            broken.append(item_id)
            why.append(str(exc))
            continue
        if side and img.shape[:2] != (side, side):
            wrong_size.append(f"{item_id} ({img.shape[1]} x {img.shape[0]})")
            continue
        score = _grey_std(img)
        if score < threshold:
            flat.append(item_id)
            rep.flags.append((kind, item_id, score, "low texture", rel))
        hashes.setdefault(_dhash(img), []).append(item_id)
    if broken:
        rep.add("error", "files", f"{len(broken)} {what} do not decode, e.g. {one_line(why[0])}", broken)
    if wrong_size:
        rep.add("error", "files", f"{len(wrong_size)} {what} are not the grid's tile size (square, "
                "grid.tile_size in dataset.json); tile again", wrong_size)
    if flat:
        rep.add("warning", "content", f"{len(flat)} near-uniform {looks} (grey std < {threshold})", flat)
    return hashes


@locked("dataset")
def validate_and_record(dataset: Path, report_path: Path | None = None, **options) -> tuple[Report, Path]:
    """`gtauav validate`: :func:`validate` and :func:`write_outputs` under the dataset's writer lock, so
    no writer changes the dataset between the checks and the flags that record them."""
    rep = validate(dataset, **options)
    return rep, write_outputs(dataset, rep, report_path)


def write_outputs(dataset: Path, rep: Report, report_path: Path | None = None) -> Path:
    """validation.json and flags.parquet of a validation.

    Args:
        dataset: the dataset.
        rep: the Report.
        report_path: where validation.json goes (default: in the dataset).

    Returns:
        validation.json's path.
    """
    dataset = Path(dataset)
    write_flags(dataset, rep.flags, rep.checked.get("tiles_version"))
    out = Path(report_path) if report_path else dataset / "validation.json"
    write_text_atomic(out, json.dumps(rep.to_json(), indent=1) + "\n")
    return out
