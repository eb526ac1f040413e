"""report.md and the error CDF plot of `gtauav localize`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..evaluate.report import _save, describe_init
from ..tables.atomic import write_text_atomic
from ..tables.reports import LOCALIZED, METRICS_JSON, PLOTS, REPORT_MD

STATS = [("median_m", "median"), ("p75_m", "p75"), ("p90_m", "p90"), ("mean_m", "mean (Dis@1)")]


def _m(v) -> str:
    return "-" if v is None else f"{v:.1f} m"


def _row(label: str, s: dict, accuracy: list[str]) -> str:
    if not s.get("queries"):
        return f"| {label} | 0 |" + " - |" * (len(STATS) + len(accuracy))
    cells = [_m(s[k]) for k, _ in STATS] + [f"{100 * s[a]:.1f}%" for a in accuracy]
    return f"| {label} | {s['queries']} | " + " | ".join(cells) + " |"


def _table(rows: list[tuple[str, dict]]) -> str:
    accuracy = [k for k in rows[0][1] if k.startswith("within_")] if rows[0][1].get("queries") else []
    head = "| set | queries | " + " | ".join(n for _, n in STATS) + " | " + \
        " | ".join(f"<= {a[7:]}" for a in accuracy) + " |"
    lines = [head, "|" + "---|" * (2 + len(STATS) + len(accuracy))]
    return "\n".join(lines + [_row(label, s, accuracy) for label, s in rows])


def _cdf_plot(path: Path, err: np.ndarray, retrieval_err: np.ndarray, ok: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for e, label in ((retrieval_err, "retrieval only (top-1 tile centre)"), (err, "refined (fallback included)"),
                     (err[ok], "refined, localized queries only")):
        if len(e):
            x = np.sort(np.maximum(e, 1e-2))
            ax.step(x, np.arange(1, len(x) + 1) / len(x) * 100, where="post", label=f"{label} (n={len(e)})")
    ax.set_xscale("log")
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("queries within error (%)")
    ax.set_title("localization error before and after matching")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    _save(fig, path)


def _headings(h: dict) -> str:
    """The heading check in a sentence or two."""
    if not h["compared"]:
        return "No localized query has both a matched heading and a yaw in its pose to compare."
    text = (f"{h['compared']} localized queries compared with their pose's yaw: median gap "
            f"{h['median_gap_deg']:.1f} degrees; {h['disagree']} more than {h['tolerance_deg']:g} degrees off")
    if h["disagree"]:
        ids = h["disagreeing_queries"]
        text += (f" ({', '.join(ids[:10])}{', ...' if len(ids) > 10 else ''}): their metadata heading is wrong "
                 "(often flipped by 180); `gtauav poses refine` writes poses with the matched one")
    return text + "."


def write_report(out: Path, result: dict, err: np.ndarray, retrieval_err: np.ndarray, ok: np.ndarray) -> None:
    """report.md and the error CDF plot of a localization run.

    Args:
        out: the report folder.
        result: metrics.json's content.
        err: (Q,) refined error per query, metres.
        retrieval_err: (Q,) retrieval-only error per query.
        ok: (Q,) whether each query was localized.
    """
    plots = out / PLOTS
    plots.mkdir(parents=True, exist_ok=True)
    _cdf_plot(plots / "error_cdf.png", err, retrieval_err, ok)
    write_text_atomic(out / REPORT_MD, _report_text(result))


def _altitude_rows(result: dict) -> list[tuple]:
    rows = []
    for b in result["by_altitude"]:
        lo, hi = b["altitude_m"]
        rows.append((f"{lo:.0f}-{hi:.0f} m refined ({100 * b['localized_share']:.0f}% localized)", b["refined"]))
        rows.append((f"{lo:.0f}-{hi:.0f} m retrieval", b["retrieval"]))
    return rows


def _report_text(result: dict) -> str:
    """report.md's text."""
    s = result["settings"]
    model = result["model"]
    t1 = result["top1_positive"]
    d1 = result["dis@1_m"]
    sec = result["seconds"]
    reasons = result["not_localized_reasons"]
    alt_rows = _altitude_rows(result)
    ratio = f"{d1['ratio']:.1f}x lower" if d1["ratio"] else "-"
    return f"""# Localization report

- dataset: `{result['dataset']}`
- retrieval: {', '.join(f'{k} `{v}`' for k, v in model.items() if not isinstance(v, dict))}; started from {describe_init(model.get('init'))}
- each query matched against its top {s['top_k']} tiles with {s['matcher'].upper()} + ratio test {s['ratio']} +
  {s['transform']} fit ({s['reproj_px']} px); a match needs {s['min_inliers']} inliers, a view from above
  and a footprint area within {s['scale_tolerance']:g}x of the pose's; errors from the query's {s['query_location']} location.
- {result['queries']} queries ({s['split']} split), {result['localized']} localized ({100 * result['localized_share']:.1f}%);
  the others fall back to their top-1 tile centre, flagged in {LOCALIZED}.
{''.join(f'- note: {n}' + chr(10) for n in result['notes'])}
## Refined against retrieval-only

Dis@1 (mean error of the position): refined {_m(d1['refined'])}, retrieval only {_m(d1['retrieval'])} ({ratio}).

{_table([('refined, all queries', result['refined']), ('refined, localized only', result['refined_localized_only']),
         ('retrieval only', result['retrieval']),
         (f'refined, top-1 positive ({t1["queries"]} queries)', t1['refined']),
         ('retrieval only, top-1 positive', t1['retrieval'])])}

![error CDF](plots/error_cdf.png)

## Not localized

{chr(10).join(f'- {v} queries: {k}' for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or 'Every query localized.'}

Per-query reasons: the `reason` column of {LOCALIZED}.

## Headings

{_headings(result['heading'])}

## By altitude

{_table(alt_rows) if alt_rows else ''}

## Time

Ranking {sec['rank']:.1f} s; matching {sec['match']:.1f} s = {sec['per_query_wall']:.3f} s per query wall
({result['matching']['workers']} worker(s); median {sec['per_query_median_in_worker']:.3f} s per query in a worker);
tile features computed {result['matching']['tile_feature_misses']} times, reused {result['matching']['tile_feature_hits']} times.

All numbers: {METRICS_JSON}; per query: {LOCALIZED}; conventions: docs/localization.md.
"""
