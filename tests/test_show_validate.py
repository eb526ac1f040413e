"""gtauav show pictures checked by content; each validate check fires on one fault and stays quiet when clean."""

import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely

from gtauav_build.quality.validate import validate
from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.viz.show import TEST, TOP_EDGE, TRAIN, show_map, show_query

from .conftest import invoke


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A small rendered dataset, paired twice: same-area (ds_same) and cross-area (ds_cross)."""
    tmp = tmp_path_factory.mktemp("built")
    world = write_mosaic(tmp / "world.tif", size=1024, gsd=0.5, seed=4)
    poses = tmp / "poses.csv"
    write_poses(poses, sample_poses((500000, 4499488, 500512, 4500000), 60, seed=2,
                                        ranges=PoseRanges(alt=(45, 90), width=96, height=72)))
    out = {}
    for kind in ("same-area", "cross-area"):
        ds = tmp / kind
        assert invoke("-q", "tile", world, ds, "--zooms", "2-3", "--tile-size", "128").exit_code == 0
        assert invoke("-q", "render", ds, "--mosaic", world, "--poses", poses).exit_code == 0
        assert invoke("-q", "pair", ds, "--poses", poses, "--split", kind).exit_code == 0
        out[kind] = ds
    return out


def copy(built, tmp_path, kind="same-area"):
    dst = tmp_path / "ds"
    shutil.copytree(built[kind], dst)
    return dst


def rewrite(path, **changes):
    """Replace columns of a Parquet table, keeping its schema metadata."""
    t = pq.read_table(path)
    for name, values in changes.items():
        i = t.column_names.index(name)
        t = t.set_column(i, name, pa.array(values, type=t.schema.field(name).type))
    pq.write_table(t, path)


def checks(ds, level=None):
    rep = validate(ds)
    return {(f.level, f.check) for f in rep.findings if level is None or f.level == level}, rep


def test_clean_datasets_have_no_errors(built):
    for ds in built.values():
        found, rep = checks(ds)
        assert not rep.errors, rep.lines()
        assert ("warning", "files") not in found and ("warning", "naming") not in found


FAULTS = {
    "missing tile": (lambda ds: next((ds / "satellite").iterdir()).unlink(), ("error", "files")),
    "undecodable tile": (lambda ds: next((ds / "satellite").iterdir()).write_bytes(b"\x89PNG broken"), ("error", "files")),
    "orphan tile": (lambda ds: shutil.copy(next((ds / "satellite").iterdir()), ds / "satellite" / "9_0_0_0.png"),
                    ("warning", "files")),
    "two naming schemes": (lambda ds: shutil.copy(next((ds / "satellite").iterdir()), ds / "satellite" / "3_1_2.png"),
                           ("error", "naming")),
    "missing drone image": (lambda ds: next((ds / "drone" / "images").iterdir()).unlink(), ("error", "files")),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_file_faults(built, tmp_path, fault):
    ds = copy(built, tmp_path)
    action, expected = FAULTS[fault]
    action(ds)
    found, _ = checks(ds)
    assert expected in found


def test_duplicate_tile_id_and_bad_bounds(built, tmp_path):
    ds = copy(built, tmp_path)
    t = pq.read_table(ds / "tiles.parquet").to_pydict()
    ids = t["tile_id"]
    ids[1] = ids[0]
    rewrite(ds / "tiles.parquet", tile_id=ids)
    assert ("error", "ids") in checks(ds)[0]
    ds2 = tmp_path / "ds2"
    shutil.copytree(built["same-area"], ds2)
    minx = pq.read_table(ds2 / "tiles.parquet").column("minx").to_pylist()
    minx[3] += 5.0
    rewrite(ds2 / "tiles.parquet", minx=minx)
    assert ("error", "geometry") in checks(ds2)[0]


def test_crs_mismatch(built, tmp_path):
    ds = copy(built, tmp_path)
    t = pq.read_table(ds / "queries.parquet")
    geo = json.loads(t.schema.metadata[b"geo"])
    from pyproj import CRS

    geo["columns"]["footprint"]["crs"] = CRS.from_epsg(4326).to_json_dict()
    pq.write_table(t.replace_schema_metadata({**t.schema.metadata, b"geo": json.dumps(geo).encode()}), ds / "queries.parquet")
    assert ("error", "crs") in checks(ds)[0]


def test_tampered_iou_and_label(built, tmp_path):
    ds = copy(built, tmp_path)
    iou = pq.read_table(ds / "pairs.parquet").column("iou").to_pylist()
    iou[0] += 0.01
    rewrite(ds / "pairs.parquet", iou=iou)
    found, rep = checks(ds)
    assert any(f.check == "labels" and "recomputed" in f.message for f in rep.errors)
    ds2 = tmp_path / "ds2"
    shutil.copytree(built["same-area"], ds2)
    labels = pq.read_table(ds2 / "pairs.parquet").column("label").to_pylist()
    labels[0] = "semipositive" if labels[0] == "positive" else "positive"
    rewrite(ds2 / "pairs.parquet", label=labels)
    assert any(f.check == "labels" and "thresholds" in f.message for f in checks(ds2)[1].errors)


def test_footprint_outside_mosaic(built, tmp_path):
    ds = copy(built, tmp_path)
    t = pq.read_table(ds / "queries.parquet")
    fps = shapely.from_wkb(t.column("footprint").to_pylist())
    fps[0] = shapely.affinity.translate(fps[0], xoff=-5000)
    rewrite(ds / "queries.parquet", footprint=shapely.to_wkb(fps).tolist())
    assert any(f.check == "geometry" and "of their area on the mosaic" in f.message for f in checks(ds)[1].errors)


def test_flat_and_duplicate_views_are_flagged_and_dropped(built, tmp_path):
    ds = copy(built, tmp_path)
    imgs = sorted((ds / "drone" / "images").iterdir())
    cv2.imwrite(str(imgs[0]), np.full((72, 96, 3), 90, np.uint8))
    shutil.copy(imgs[2], imgs[1])
    found, rep = checks(ds)
    msgs = [f.message for f in rep.findings if f.check == "content"]
    assert any("near-uniform drone view" in m for m in msgs) and any("duplicate drone images" in m for m in msgs)
    r = invoke("validate", ds)
    assert r.exit_code == 0 and "warning" in r.output.lower()
    flags = pq.read_table(ds / "flags.parquet").to_pylist()
    assert {"kind": "query", "id": imgs[0].stem} == {k: flags[[f["id"] for f in flags].index(imgs[0].stem)][k] for k in ("kind", "id")}
    poses = ds.parent / "p.csv"
    shutil.copy(built["same-area"].parent / "poses.csv", poses)
    assert invoke("-q", "pair", ds, "--poses", poses, "--drop-flagged", "--overwrite").exit_code == 0
    rej = pq.read_table(ds / "rejects.parquet").to_pylist()
    flagged = {f["id"] for f in flags if f["kind"] == "query"}
    assert imgs[0].stem in flagged
    assert {r["image"][:-4] for r in rej} == flagged and all("flagged" in r["reason"] for r in rej)
    # the flags record what they checked: once a flagged image changes they are stale, and refused (#24 item 9)
    checked = json.loads((ds / "validation.json").read_text())["checked"]
    assert checked["tiles_version"] == json.loads((ds / "dataset.json").read_text())["tiles"]["version"]
    cv2.imwrite(str(imgs[0]), cv2.imread(str(imgs[3])))
    r = invoke("pair", ds, "--poses", poses, "--drop-flagged", "--overwrite")
    assert r.exit_code == 1 and f"stale, drone/images/{imgs[0].name}" in r.output and "Traceback" not in r.output


def test_cross_area_overlap_is_an_error(built, tmp_path):
    ds = copy(built, tmp_path, "cross-area")
    t = pq.read_table(ds / "queries.parquet")
    split = t.column("split").to_pylist()
    fps = shapely.from_wkb(t.column("footprint").to_pylist())
    train = [i for i, s in enumerate(split) if s == "train"]
    # a train query overlapping another train query becomes test: the split now leaks
    i = next(i for i in train if any(j != i and fps[i].intersection(fps[j]).area > 1 for j in train))
    split[i] = "test"
    rewrite(ds / "queries.parquet", split=split)
    r = invoke("validate", ds)
    assert r.exit_code == 1 and "overlap in a cross-area split" in r.output
    assert json.loads((ds / "validation.json").read_text())["counts"]["error"] >= 1


def test_manifest_count_mismatch(built, tmp_path):
    ds = copy(built, tmp_path)
    man = json.loads((ds / "dataset.json").read_text())
    man["tiles"]["tile_count"] += 1
    (ds / "dataset.json").write_text(json.dumps(man))
    assert ("error", "manifest") in checks(ds)[0]


def test_show_map_draws_footprints_where_the_geometry_is(built, tmp_path):
    ds = built["cross-area"]
    out = tmp_path / "map.png"
    info = show_map(ds, out)
    img = cv2.imread(str(out))
    man = json.loads((ds / "dataset.json").read_text())["tiles"]["grid"]
    assert img.shape[0] == img.shape[1] == round(man["width_m"] / info["gsd"])
    q = pq.read_table(ds / "queries.parquet")
    fps = shapely.from_wkb(q.column("footprint").to_pylist())
    splits = q.column("split").to_pylist()
    hits = total = 0
    for fp, split in zip(fps, splits):
        c = np.asarray(fp.exterior.coords)
        mid = (c[0] + c[1]) / 2  # middle of the top edge
        col, row = (mid[0] - man["origin_x"]) / info["gsd"], (man["origin_y"] - mid[1]) / info["gsd"]
        patch = img[int(row) - 1 : int(row) + 2, int(col) - 1 : int(col) + 2].reshape(-1, 3)
        want = np.array(TEST if split == "test" else TRAIN)
        total += 1
        hits += bool((np.abs(patch.astype(int) - want).sum(1) == 0).any())
    assert hits / total > 0.8  # a few outlines are crossed by later ones
    r = invoke("show", "map", ds, "--out", tmp_path / "m2.png")
    assert r.exit_code == 0 and (tmp_path / "m2.png").exists()
    for wrong in ("m.txt", "m.parquet"):  # #54 item 15: a cv2.error traceback before
        r = invoke("show", "map", ds, "--out", tmp_path / wrong)
        assert r.exit_code == 2 and "ending in .png" in r.output and not (tmp_path / wrong).exists()


def test_show_query_and_stats(built, tmp_path):
    ds = built["same-area"]
    qid = pq.read_table(ds / "pairs.parquet").column("query_id")[0].as_py()
    info = show_query(ds, qid, tmp_path / "q.png")
    img = cv2.imread(str(tmp_path / "q.png"))
    assert img.shape[0] == 480 and img.shape[1] > info["left_width"] + 8
    # the image's top edge (corners tl -> tr of queries.parquet) is marked in TOP_EDGE, the opposite one is not
    q = next(r for r in pq.read_table(ds / "queries.parquet").to_pylist() if r["query_id"] == qid)
    x0, y0, gsd = *info["crop_origin"], info["crop_gsd"]

    def colour_at(a, b):
        x, y = (q[f"corner_{a}_x"] + q[f"corner_{b}_x"]) / 2, (q[f"corner_{a}_y"] + q[f"corner_{b}_y"]) / 2
        col, row = info["left_width"] + 8 + (x - x0) / gsd, (y0 - y) / gsd
        patch = img[int(row) - 2 : int(row) + 3, int(col) - 2 : int(col) + 3].reshape(-1, 3).astype(int)
        return {tuple(p) for p in patch}

    assert TOP_EDGE in colour_at("tl", "tr") and TOP_EDGE not in colour_at("br", "bl")
    assert (img[:3, : info["left_width"]] == TOP_EDGE).all()
    r = invoke("show", "query", ds, "nope", "--out", tmp_path / "x.png")
    assert r.exit_code == 2 and "no query 'nope'" in r.output
    assert invoke("show", "stats", ds, "--out", tmp_path / "st").exit_code == 0
    stats = json.loads((tmp_path / "st" / "stats.json").read_text())
    n_q = pq.read_table(ds / "queries.parquet").num_rows
    assert sum(stats["altitude (m)"]["counts"]) == n_q
    assert sum(stats["IoU of pairs"]["counts"]) == pq.read_table(ds / "pairs.parquet").num_rows
    assert (tmp_path / "st" / "stats.png").stat().st_size > 10000
