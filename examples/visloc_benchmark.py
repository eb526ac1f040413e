"""A multi-map benchmark from UAV-VisLoc: one map per flight, a cross-area split by flight, scored.

ROOT is the release: NN/NN.csv (one row per photo), NN/satelliteNN.tif and
NN/drone/*.JPG per flight, and satellite_ coordinates_range.csv. Each flight's
map is tiled in its own UTM zone (DATASET/maps/NN/), the photos' camera comes
from their EXIF, and the queries of the --test-maps are the test split.
Within a map distances are planar; between maps (a retrieval that picks
another flight's tile) they are geodesic. The gallery is the test flights'
tiles, so Recall@K asks whether the right place of the right map comes first.

    python examples/visloc_benchmark.py UAV-VisLoc/ work/ --test-maps 03,08
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import torch
from pyproj import CRS

from gtauav_build.dataset import Dataset
from gtauav_build.errors import GtauavError
from gtauav_build.evaluate.run import EvalOptions, evaluate
from gtauav_build.interop.visloc import VisLocOptions, import_visloc
from gtauav_build.learn.model import build_model


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="the UAV-VisLoc release")
    ap.add_argument("work", type=Path, help="folder for the dataset and the report")
    ap.add_argument("--test-maps", required=True, help="comma-separated flight numbers, e.g. 03,08")
    ap.add_argument("--flights", default=None, help="import only these flights (default: every one)")
    ap.add_argument("--img-size", type=int, default=128)
    a = ap.parse_args(argv)

    split = lambda text: [t.strip() for t in text.split(",") if t.strip()] if text else None  # noqa: E731
    dataset = a.work / "dataset"
    r = import_visloc(a.root, dataset, VisLocOptions(split="cross-area", test_flights=split(a.test_maps),
                                                     flights=split(a.flights)), overwrite=True)
    for text in r.lines():
        print(text)

    ds = Dataset(dataset)
    q = ds.read("queries", ["map", "split"]).to_pylist()
    tiles = Counter(ds.read("tiles", ["map"]).column("map").to_pylist())
    for m in ds.maps():
        n = Counter(row["split"] for row in q if row["map"] == m.name)
        print(f"map {m.name}: {tiles[m.name]} tiles, {n['train']} train and {n['test']} test queries, "
              f"tiled in {CRS.from_wkt(m.crs_wkt).name}")

    torch.manual_seed(0)
    model = build_model("tf_efficientnet_lite0", a.img_size, pretrained=True)  # ImageNet, installed offline
    m = evaluate(dataset, a.work / "zero-shot", EvalOptions(split="test", gallery="test-area"), model=model,
                 overwrite=True)["metrics"]
    print(f"zero-shot: {m['queries']} queries, {m['gallery']} tiles: R@1 {100 * m['recall@1']:.2f}%  "
          f"R@5 {100 * m['recall@5']:.2f}%  AP {100 * m['ap']:.2f}%  Dis@1 {m['dis@1']:.1f} m")


if __name__ == "__main__":
    try:
        main()
    except GtauavError as exc:  # bad input: the one-line message, not a traceback
        sys.exit(f"error: {exc}")
