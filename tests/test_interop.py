"""Importers on fixtures written in the real formats, with hand-checked values; export roundtrip."""

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from .conftest import invoke

# structure copied from the example entry in the GTA-UAV README
ENTRY = {
    "drone_img_dir": "drone/images",
    "drone_img_name": "500_0001_0000024847.png",
    "drone_loc_x_y": [3633.472345321685, 7140.565493165591],
    "sate_img_dir": "satellite",
    "pair_pos_sate_img_list": ["5_10_20.png"],
    "pair_pos_sate_weight_list": [0.5786491782179856],
    "pair_pos_sate_loc_x_y_list": [[3628.8, 7084.8]],
    "pair_pos_semipos_sate_img_list": ["4_5_10.png", "5_10_20.png", "6_20_41.png", "6_21_40.png", "6_21_41.png"],
    "pair_pos_semipos_sate_weight_list": [0.25622919559581886, 0.5786491782179856, 0.2188736257558427,
                                          0.19654190179816708, 0.19387413912296475],
    "pair_pos_semipos_sate_loc_x_y_list": [[3801.6, 7257.6], [3628.8, 7084.8], [3542.4, 7171.2],
                                           [3715.2000000000003, 6998.400000000001], [3715.2000000000003, 7171.2]],
    "drone_metadata": {"height": 501.8125, "drone_roll": 4.607879638671875, "drone_pitch": 2.0246360301971436,
                       "drone_yaw": 40.999996185302734, "cam_roll": -85.39212036132812,
                       "cam_pitch": 2.0246360301971436, "cam_yaw": 40.999996185302734},
}


def gta_root(tmp_path, broken_image=False, extra_tile=None):
    root = tmp_path / "GTA-UAV"
    (root / "drone" / "images").mkdir(parents=True)
    (root / "satellite").mkdir()
    img = np.full((48, 64, 3), 120, np.uint8)
    test_entry = dict(ENTRY, drone_img_name="300_0002_0000000007.png", drone_loc_x_y=[3700.0, 7000.0],
                      pair_pos_sate_img_list=["6_21_40.png"], pair_pos_sate_weight_list=[0.45],
                      pair_pos_sate_loc_x_y_list=[[3715.2000000000003, 6998.400000000001]],
                      pair_pos_semipos_sate_img_list=["6_21_40.png", "5_10_20.png"],
                      pair_pos_semipos_sate_weight_list=[0.45, 0.2],
                      pair_pos_semipos_sate_loc_x_y_list=[[3715.2000000000003, 6998.400000000001], [3628.8, 7084.8]])
    for e in (ENTRY, test_entry):
        if not broken_image:
            cv2.imwrite(str(root / "drone" / "images" / e["drone_img_name"]), img)
    for name in ENTRY["pair_pos_semipos_sate_img_list"] + ([extra_tile] if extra_tile else []):
        cv2.imwrite(str(root / "satellite" / name), np.full((256, 256, 3), 80, np.uint8))
    for kind in ("same-area", "cross-area"):
        (root / f"{kind}-drone2sate-train.json").write_text(json.dumps([ENTRY]))
        (root / f"{kind}-drone2sate-test.json").write_text(json.dumps([test_entry]))
    return root, test_entry


def test_import_game4loc_hand_checked(tmp_path):
    root, _ = gta_root(tmp_path)
    ds = tmp_path / "ds"
    r = invoke("import", "game4loc", root, ds)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(ds / "pairs.parquet")  # stdout: the result only; the summary is logged
    tiles = {t["tile_id"]: t for t in pq.read_table(ds / "tiles.parquet").to_pylist()}
    # zoom 5: tile_px = 24576 / 32 = 768 map px = 345.6 units; centre = 768 * 10.5 * 0.45 = 3628.8, y south
    t = tiles["5_10_20"]
    assert (t["zoom"], t["offset"], t["x"], t["y"]) == (5, 0, 10, 20)
    assert t["center_x"] == pytest.approx(3628.8) and t["center_y"] == pytest.approx(-7084.8)
    assert t["maxx"] - t["minx"] == pytest.approx(345.6)
    assert tiles["4_5_10"]["center_x"] == pytest.approx(3801.6) and tiles["4_5_10"]["center_y"] == pytest.approx(-7257.6)
    q = {r["query_id"]: r for r in pq.read_table(ds / "queries.parquet").to_pylist()}
    a = q["500_0001_0000024847"]
    assert (a["loc_x"], a["loc_y"], a["alt"], a["split"]) == (3633.472345321685, -7140.565493165591, 501.8125, "train")
    assert q["300_0002_0000000007"]["split"] == "test"
    pairs = pq.read_table(ds / "pairs.parquet").to_pylist()
    mine = [p for p in pairs if p["query_id"] == "500_0001_0000024847"]
    assert [p["tile_id"] for p in mine] == ["4_5_10", "5_10_20", "6_20_41", "6_21_40", "6_21_41"]
    assert [p["label"] for p in mine] == ["semipositive", "positive", "semipositive", "semipositive", "semipositive"]
    assert mine[1]["iou"] == 0.5786491782179856
    assert mine[1]["distance"] == pytest.approx(math.hypot(3633.472345321685 - 3628.8, 7140.565493165591 - 7084.8))
    # validate knows there are no footprints and finds no error
    r = invoke("validate", ds)
    assert r.exit_code == 0, r.output


def test_export_of_an_import_reproduces_the_meta_files(tmp_path):
    root, test_entry = gta_root(tmp_path)
    ds = tmp_path / "ds"
    assert invoke("-q", "import", "game4loc", root, ds, "--split", "cross-area").exit_code == 0
    out = tmp_path / "meta"
    assert invoke("-q", "export", "game4loc", ds, "--out", out).exit_code == 0
    for split, want in (("train", [ENTRY]), ("test", [test_entry])):
        got = json.loads((out / f"cross-area-drone2sate-{split}.json").read_text())
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.keys() == w.keys()
            for k, v in w.items():
                if k.endswith("loc_x_y_list"):
                    np.testing.assert_allclose(g[k], v, rtol=1e-12)
                elif k == "drone_loc_x_y" or k.endswith("weight_list"):
                    assert g[k] == pytest.approx(v, rel=1e-15)
                else:
                    assert g[k] == v, k


def _imported_with_embeddings(tmp_path):
    """The GTA-UAV layout imported, and embeddings that rank 5_10_20 first for the train query and
    6_21_40 (its positive) first for the test query."""
    root, _ = gta_root(tmp_path)
    ds = tmp_path / "ds"
    assert invoke("-q", "import", "game4loc", root, ds).exit_code == 0
    emb = tmp_path / "emb"
    emb.mkdir()
    tiles = pq.read_table(ds / "tiles.parquet").column("tile_id").to_pylist()
    g = np.eye(len(tiles), dtype=np.float32)
    np.save(emb / "gallery.npy", g)
    np.save(emb / "queries.npy", np.stack([g[tiles.index("5_10_20")], g[tiles.index("6_21_40")]]))
    return ds, emb


def test_eval_runs_on_an_imported_dataset(tmp_path):
    ds, emb = _imported_with_embeddings(tmp_path)
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", tmp_path / "rep")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "rep" / "metrics.json").read_text())["metrics"]["recall@1"] == 1.0
    # imported queries have no footprint: show query draws their pairs' tiles alone
    qid = pq.read_table(ds / "queries.parquet").column("query_id")[0].as_py()
    r = invoke("-q", "show", "query", ds, qid, "--out", tmp_path / "q.png")
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(tmp_path / "q.png")).shape[0] == 480


def test_import_refuses_missing_images_and_bad_tile_names(tmp_path):
    root, _ = gta_root(tmp_path, broken_image=True)
    r = invoke("import", "game4loc", root, tmp_path / "ds")
    assert r.exit_code == 1 and "same-area-drone2sate-train.json, entry 1" in r.output and "does not exist" in r.output
    root2, _ = gta_root(tmp_path / "b", extra_tile="5_x_3.png")
    r = invoke("import", "game4loc", root2, tmp_path / "ds2")
    assert r.exit_code == 1 and "5_x_3.png" in r.output and "{zoom}_{x}_{y}" in r.output
    root3, _ = gta_root(tmp_path / "c", extra_tile="5_10_20.jpg")  # beside 5_10_20.png: one id, two files
    r = invoke("import", "game4loc", root3, tmp_path / "ds3")
    assert r.exit_code == 1 and "5_10_20.png and 5_10_20.jpg are one tile id" in r.output


def test_an_interrupted_import_overwrite_is_not_taken_for_a_dataset(tmp_path, monkeypatch):
    root, _ = gta_root(tmp_path)
    ds = tmp_path / "ds"
    assert invoke("-q", "import", "game4loc", root, ds).exit_code == 0
    import gtauav_build.interop.game4loc_import as imp

    real = imp.write_dataset_table

    def die_at_pairs(dataset, name, *a, **k):
        if name == "pairs":
            raise KeyboardInterrupt  # killed between the new queries and the new pairs
        return real(dataset, name, *a, **k)

    monkeypatch.setattr(imp, "write_dataset_table", die_at_pairs)
    r = invoke("-q", "import", "game4loc", root, ds, "--split", "cross-area", "--overwrite")
    assert r.exit_code != 0
    monkeypatch.undo()
    for args in (["train", ds, "--out", tmp_path / "run"], ["export", "game4loc", ds, "--overwrite"]):
        r = invoke(*args)
        assert r.exit_code == 1 and ("unfinished" in r.output or "interrupted" in r.output), r.output
    assert invoke("-q", "import", "game4loc", root, ds, "--split", "cross-area", "--overwrite").exit_code == 0
    man = json.loads((ds / "dataset.json").read_text())
    assert man["pairing"]["status"] == "complete" and man["pairing"]["tiles_version"] == man["tiles"]["version"]


def test_a_refused_import_overwrite_changes_nothing(tmp_path, make_mosaic):
    """#24 item 7: an import refused for the dataset's real satellite/ folder leaves the tiled dataset usable."""
    root, _ = gta_root(tmp_path)
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", make_mosaic(128, 128), ds, "--zooms", "1", "--tile-size", "64").exit_code == 0
    before = (ds / "dataset.json").read_bytes()
    r = invoke("import", "game4loc", root, ds, "--overwrite")
    assert r.exit_code == 1 and "satellite exists; it is a real folder, never deleted" in r.output
    assert (ds / "dataset.json").read_bytes() == before and not (ds / "drone").exists()


@pytest.mark.parametrize("content, needle", [
    ("null", "holds a NoneType, not the list"),
    ("42", "holds a int, not the list"),
    ("\xff\xfe", "not valid JSON"),
    ('[{"drone_img_name": "500_0001_0000024847.png", "drone_loc_x_y": ["a", 1]}]', "malformed field"),
    ('[{"drone_img_name": "500_0001_0000024847.png", "drone_loc_x_y": [1, 2], "pair_pos_sate_img_list": [], '
     '"pair_pos_semipos_sate_img_list": ["5_10_20.png"], "pair_pos_semipos_sate_weight_list": ["x"]}]',
     "malformed field"),
    ('[{"drone_img_name": "500_0001_0000024847.png", "drone_loc_x_y": [1, "NaN"], "pair_pos_sate_img_list": [], '
     '"pair_pos_semipos_sate_img_list": [], "pair_pos_semipos_sate_weight_list": []}]', "not a finite number"),
    ('[{"drone_img_name": "../../../secret/outside.png", "drone_loc_x_y": [1, 2], "pair_pos_sate_img_list": [], '
     '"pair_pos_semipos_sate_img_list": [], "pair_pos_semipos_sate_weight_list": []}]', "climbs out of the dataset"),
    ('[{"drone_img_name": "500_0001_0000024847.png", "drone_loc_x_y": [1, 2], "pair_pos_sate_img_list": "5_10_20.png", '
     '"pair_pos_semipos_sate_img_list": ["5_10_20.png"], "pair_pos_semipos_sate_weight_list": [0.5]}]',
     "pair_pos_sate_img_list is str '5_10_20.png', not a list"),  # #24 item 16: never read letter by letter
])
def test_malformed_meta_files_are_one_line(tmp_path, content, needle):
    root, _ = gta_root(tmp_path)
    (root / "same-area-drone2sate-train.json").write_bytes(content.encode("latin-1"))
    r = invoke("import", "game4loc", root, tmp_path / "ds")
    assert r.exit_code == 1 and needle in r.output and "same-area-drone2sate-train.json" in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "ds" / "dataset.json").exists()


def test_localize_on_an_imported_dataset_gives_reasons(tmp_path):
    """GTA-UAV queries record no image size, attitude or footprint: footprint localization reads the size from
    the image, camera localization says what is missing; the flat test images have no texture to match."""
    ds, emb = _imported_with_embeddings(tmp_path)
    for where, needle in (("footprint", "too little texture"), ("camera", "attitude and intrinsics")):
        out = tmp_path / where
        r = invoke("-q", "localize", ds, "--embeddings", emb, "--out", out, "--query-location", where, "--top-k", 5)
        assert r.exit_code == 0, r.output
        rows = pq.read_table(out / "localized.parquet").to_pylist()
        assert len(rows) == 1 and rows[0]["fallback"] and needle in rows[0]["reason"]
