"""More queries of the demo's world, for benchmarks that must tell two models apart.

The quick demo's test split is about 105 scored queries: one query is a point of R@1, and two runs that
differ only in their seed part by several points there. :func:`holdout_views` renders ``views`` more drone
views of the same world, with their own poses, suns and style (drawn with HOLDOUT_SEED), pairs them all
into the test split over the same tiles, and leaves them in DEMO/holdout-<views>/dataset, where eval,
`bench ablation --holdout` and benchmarks/bench_precision.py score them.
"""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

from ..dataset import Dataset
from ..errors import DatasetError
from ..tables.reports import SUMMARY_JSON

HOLDOUT_SEED = 1000  # the held-out views' poses, suns, style and split (the world keeps the demo's seed)


def holdout_views(dataset: Path, views: int) -> Path:
    """The held-out dataset of ``views`` views over the world of the demo whose dataset is ``dataset``
    (DEMO/dataset), built once into DEMO/holdout-<views>/dataset and returned.

    The world's seed is read from the dataset's pairing; its generation, satellite season and camera from the
    demo's summary.json, or, for a demo stopped before it wrote one, the quick demo's with the world told by
    its DSM file (only the second world has one).

    Raises:
        DatasetError: ``dataset`` is not a demo's dataset (no world beside it).
    """
    from .demo import QUICK, DemoConfig, build_views

    dataset = Path(dataset)
    demo = dataset.parent
    out = demo / f"holdout-{views}"
    if _paired(out / "dataset"):
        return out / "dataset"
    seed = int(Dataset(dataset).section("pairing")["arguments"]["seed"])
    if (demo / SUMMARY_JSON).exists():
        saved = json.loads((demo / SUMMARY_JSON).read_text())["config"]
        names = {f.name for f in fields(DemoConfig)}
        cfg = DemoConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in names})
    else:
        world = 2 if (demo / f"world-seed{seed}-{QUICK.size}px-dsm.tif").exists() else 1
        cfg = replace(QUICK, world=world)
    if not (demo / f"world-seed{seed}-{cfg.size}px.tif").exists():
        raise DatasetError(f"{dataset}: no demo world beside it ({demo}/world-seed{seed}-{cfg.size}px.tif); held-out "
                           "views are rendered from the world a `gtauav demo` left")
    build_views(demo, out / "dataset", out / "poses.csv", replace(cfg, poses=views), seed, HOLDOUT_SEED,
                overwrite=False, test_fraction=1.0)
    return out / "dataset"


def _paired(dataset: Path) -> bool:
    """Whether ``dataset`` was built to its last stage (pairing); False for none or one cut short."""
    try:
        return bool(Dataset(dataset).section("pairing"))
    except DatasetError:  # no manifest yet
        return False
