"""report.md and plots for `gtauav eval`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..dataset import Dataset
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.reports import METRICS_JSON, PER_QUERY, PLOTS, REPORT_MD

HEADLINE = ["recall@1", "recall@5", "recall@10", "recall@1%", "ap", "sdm@1", "sdm@3", "sdm@5", "dis@1", "dis@3", "dis@5"]


def describe_init(init: dict | None) -> str:
    """One line for reports: where a model's initial weights came from."""
    kind = (init or {}).get("kind", "unrecorded")
    if kind == "packaged":
        return f"ImageNet weights from {init['distribution']} {init['version']}"
    if kind == "hub":
        return f"timm hub weights of {init['model']}"
    if kind == "file":
        return f"weights from {init['file']} ({init['tensors']} tensors)"
    return "random init" if kind == "random" else "initial weights not recorded"


def fmt(key: str, v) -> str:
    """A metric value as report.md prints it (metres, counts or percentages)."""
    if v is None:
        return "-"
    if key.startswith("dis@"):
        return f"{v:.1f} m"
    if key in ("queries", "gallery", "zoom"):
        return str(v)
    return f"{100 * v:.2f}%"


def _table(rows: list[dict], first: str, keys: list[str]) -> str:
    head = f"| {first} | queries | " + " | ".join(keys) + " |"
    sep = "|" + "---|" * (len(keys) + 2)
    lines = [head, sep]
    for r in rows:
        label = r["label"]
        lines.append(f"| {label} | {r.get('queries', 0)} | " + " | ".join(fmt(k, r.get(k)) for k in keys) + " |")
    return "\n".join(lines)


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_report(out: Path, result: dict, es, per, opts) -> None:
    """report.md and the plots of one evaluation.

    Args:
        out: the report folder.
        result: the evaluation's metrics.json content.
        es: the EvalSet (image paths for the examples).
        per: the PerQuery results.
        opts: the EvalOptions (how many examples).
    """
    import matplotlib

    matplotlib.use("Agg")
    plots = out / PLOTS
    plots.mkdir(parents=True, exist_ok=True)
    _plot_accuracy(result["accuracy_curve"], plots / "accuracy_vs_distance.png")
    if result["by_altitude"]:
        _plot_altitude(result["by_altitude"], plots / "by_altitude.png")
    example_note = _examples(plots / "examples.png", es, per, opts.examples)
    write_text_atomic(out / REPORT_MD, _report_text(result, example_note))


def _plot_accuracy(c: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(c["metres"], np.array(c["accuracy"]) * 100)
    ax.set_xlabel("distance of the top-1 tile centre (m)")
    ax.set_ylabel("queries within distance (%)")
    ax.set_title("metre-level accuracy")
    ax.grid(alpha=0.3)
    _save(fig, path)


def _plot_altitude(bands: list[dict], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    labels = [f"{int(b['altitude_m'][0])}-{int(b['altitude_m'][1])}" for b in bands]
    x = np.arange(len(bands))
    for i, key in enumerate(["recall@1", "recall@5", "ap"]):
        ax.bar(x + (i - 1) * 0.27, [100 * b.get(key, 0) for b in bands], 0.27, label=key)
    ax.set_xticks(x, labels)
    ax.set_xlabel("altitude band (m)")
    ax.set_ylabel("%")
    ax.legend()
    ax.set_title("retrieval by altitude")
    _save(fig, path)


def _report_text(result: dict, example_note: str) -> str:
    """report.md's text."""
    m, bands = result["metrics"], result["by_altitude"]
    rows = [{"label": "all", **m}]
    alt_rows = [{"label": f"{int(b['altitude_m'][0])}-{int(b['altitude_m'][1])} m", **b} for b in bands]
    zoom_rows = [{"label": f"z{z['zoom']}", **z} for z in result["by_top1_zoom"]]
    s = result["settings"]
    acc_keys = [k for k in m if k.startswith("accuracy@")]
    model = ", ".join(f"{k} `{v}`" for k, v in result["model"].items() if not isinstance(v, dict))
    zooms = "" if s["gallery_zooms"] is None else f" zooms {s['gallery_zooms']}"
    return f"""# Evaluation report

- dataset: `{result['dataset']}` (manifest sha1 {result['dataset_manifest_sha1'][:12]})
- model: {model}; started from {describe_init(result['model'].get('init'))}
- split `{s['split']}`, positives `{s['positives']}`, gallery `{s['gallery']}`{zooms},
  distances from the query's {s['query_location']} location; SDM scale {s['sdm_scale_per_m']} per m;
  Recall@1% uses K = {s['recall@1%_k']}; ties ranked pessimistically.
- {m['queries']} queries against {m['gallery']} tiles; left out: {', '.join(f'{v} ({k})' for k, v in result['queries_left_out'].items())}

## Headline

{_table(rows, 'set', HEADLINE)}

## Metre-level accuracy (top-1 tile centre within d)

| {' | '.join(k.split('@')[1] for k in acc_keys)} |
|{'---|' * len(acc_keys)}
| {' | '.join(fmt(k, m[k]) for k in acc_keys)} |

![accuracy](plots/accuracy_vs_distance.png)

## By altitude

{_table(alt_rows, 'altitude', ['recall@1', 'recall@5', 'ap', 'sdm@3', 'dis@1'])}

![by altitude](plots/by_altitude.png)

## By zoom level of the top-1 tile

{_table(zoom_rows, 'top-1 zoom', ['recall@1', 'recall@5', 'ap', 'sdm@3', 'dis@1'])}

## Examples

{example_note}

Definitions: docs/metrics.md. All numbers: {METRICS_JSON}; per query: {PER_QUERY}.
"""


def _examples(path: Path, es, per, n: int) -> str:
    """A few queries with their top-5 tiles, framed green (positive) or red."""
    import cv2
    import matplotlib.pyplot as plt

    ds = Dataset(es.dataset)
    if n <= 0 or not len(es.query_ids):
        return "No examples requested."
    rng = np.random.default_rng(0)
    pick = np.sort(rng.choice(len(es.query_ids), size=min(n, len(es.query_ids)), replace=False))
    have = [i for i in pick if ds.image(es.query_images[i]).exists()]
    if not have:
        return f"No example figure: drone images are not in {ds.drone_images} (scored from embeddings)."
    k = min(5, per.top.shape[1])
    fig, axes = plt.subplots(len(have), k + 1, figsize=(2.2 * (k + 1), 2.2 * len(have)), squeeze=False)
    for r, i in enumerate(have):
        img = cv2.imread(str(ds.image(es.query_images[i])))
        axes[r, 0].imshow(img[..., ::-1] if img is not None else np.zeros((8, 8, 3)))
        axes[r, 0].set_title(f"{es.query_ids[i]}\n{es.query_alt[i]:.0f} m", fontsize=7)
        for j in range(k):
            g = per.top[i, j]
            tile = cv2.imread(str(ds.tile_image(es.tile_paths[g])), cv2.IMREAD_COLOR)
            ax = axes[r, j + 1]
            ax.imshow(tile[..., ::-1] if tile is not None else np.zeros((8, 8, 3)))
            ok = bool(per.top_positive[i, j])
            for sp in ax.spines.values():
                sp.set_edgecolor("limegreen" if ok else "red")
                sp.set_linewidth(4)
            ax.set_title(f"#{j + 1} {es.tile_ids[g]}\n{per.top_dist[i, j]:.0f} m", fontsize=7,
                         color="green" if ok else "red")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    _save(fig, path)
    return "Green frame: a positive tile; red: not. ![examples](plots/examples.png)"
