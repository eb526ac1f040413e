"""Retrieval and localization metrics from ranks, in chunks (docs/metrics.md).

Ranking and ties: the gallery is ranked by score, highest first. Ties are
broken *pessimistically*: among equal scores, non-positives rank before
positives (and, within a class, lower gallery index first). A model that
gives every tile the same score therefore scores as badly as it deserves.

Per query with positives P (gallery indices) and pessimistic 0-based ranks r_p:
- Recall@K: 1 if min r_p < K. Recall@1%: K = max(1, round(G / 100)) (the
  official Game4Loc code reads cmc[round(G / 100)], one rank further).
- AP: (1/|P|) sum over positives in rank order of (j + 1) / (r_j + 1), which
  equals scikit-learn's average_precision_score on the ranked list.
- d is planar in the dataset CRS; in a dataset of several maps it is planar
  within a map and geodesic (WGS 84) between maps (evaluate/run.py).
- SDM@K = sum_{i<k} (K - i) exp(-s d_i) / sum_{i<k} (K - i), k = min(K, G),
  d_i the distance (m) from the query location to the i-th ranked tile centre.
- Dis@K: mean of d_i over the top k = min(K, G).
- accuracy@d: 1 if d_0 <= d (the top-1 tile centre within d metres).
Scores are computed chunk by chunk: memory is chunk x gallery, not Q x G.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_KS = (1, 5, 10)
DEFAULT_SDM_KS = (1, 3, 5)
DEFAULT_DIS_KS = (1, 3, 5)
DEFAULT_ACCURACY_M = (5, 10, 25, 50, 100, 250)
TOP_N = 10  # per-query top list kept for reports


def one_percent_k(n_gallery: int) -> int:
    """K of Recall@1%: one percent of the gallery, at least 1."""
    return max(1, int(round(n_gallery * 0.01)))


@dataclass
class PerQuery:
    """Per-query results (Q rows)."""

    first_rank: np.ndarray  # pessimistic 0-based rank of the best positive
    ap: np.ndarray
    top: np.ndarray  # (Q, n) gallery indices in rank order, n = min(max K, G)
    top_scores: np.ndarray
    top_dist: np.ndarray  # (Q, n) metres
    top_positive: np.ndarray  # (Q, n) bool


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield s, min(n, s + size)


def _as_positive_lists(positives, n_gallery: int, allow_none: bool = False) -> list[np.ndarray]:
    out = []
    for i, p in enumerate(positives):
        p = np.unique(np.asarray(p, dtype=np.int64))
        if len(p) == 0 and allow_none:
            out.append(p)
            continue
        if len(p) == 0:
            raise ValueError(f"query {i} has no positive; leave such queries out before scoring")
        if p.min() < 0 or p.max() >= n_gallery:
            raise ValueError(f"query {i}: positive index out of range 0..{n_gallery - 1}")
        out.append(p)
    return out


def _pessimistic_ranks(row_sorted: np.ndarray, scores_pos: np.ndarray, pos_idx: np.ndarray) -> np.ndarray:
    """0-based ranks of the positives of one query (any order in, same order out)."""
    g = len(row_sorted)
    greater = g - np.searchsorted(row_sorted, scores_pos, side="right")
    equal_all = g - np.searchsorted(row_sorted, scores_pos, side="left") - greater
    # positives tied with this one, and those of them ahead of it (lower gallery index)
    same = scores_pos[:, None] == scores_pos[None, :]
    pos_equal = same.sum(1)
    pos_ahead = (same & (pos_idx[None, :] < pos_idx[:, None])).sum(1)
    neg_equal = equal_all - pos_equal
    return greater + neg_equal + pos_ahead


def _top_n(scores: np.ndarray, pos_mask: np.ndarray, n: int) -> np.ndarray:
    """(C, n) indices of the n best per row, pessimistic ties, in rank order."""
    c, g = scores.shape
    if n >= g:
        cand = np.broadcast_to(np.arange(g), (c, g)).copy()
    else:
        thresh = np.partition(scores, g - n, axis=1)[:, g - n][:, None]
        at_least = scores >= thresh
        exact = at_least.sum(1) == n
        cand = np.empty((c, n), np.int64)
        rows, cols = np.nonzero(at_least[exact])
        cand[exact] = cols.reshape(-1, n)
        for i in np.flatnonzero(~exact):  # ties at the n-th score: pick them pessimistically
            a = np.flatnonzero(scores[i] > thresh[i, 0])
            eq = np.flatnonzero(scores[i] == thresh[i, 0])
            eq = eq[np.lexsort((eq, pos_mask[i, eq]))][: n - len(a)]
            cand[i] = np.concatenate([a, eq])
    s = np.take_along_axis(scores, cand, 1)
    p = np.take_along_axis(pos_mask, cand, 1)
    order = np.lexsort((cand, p, -s), axis=1)
    return np.take_along_axis(cand, order, 1)


def _score_blocks(similarity, query_emb, gallery_emb):
    """(n queries, n gallery, block(a, b) -> the float32 scores of queries a..b against the whole gallery)."""
    if similarity is None:
        if query_emb is None or gallery_emb is None:
            raise ValueError("give similarity, or query_emb and gallery_emb")
        q_emb = np.asarray(query_emb, np.float32)
        g_emb = np.asarray(gallery_emb, np.float32)
        return len(q_emb), len(g_emb), lambda a, b: q_emb[a:b] @ g_emb.T
    sim = np.asarray(similarity)
    return sim.shape[0], sim.shape[1], lambda a, b: np.asarray(sim[a:b], dtype=np.float32)


def _first_rank_and_ap(scores: np.ndarray, pos: list, first: np.ndarray, ap: np.ndarray) -> np.ndarray:
    """Fill each query's first positive rank and AP (pessimistic ties; a query without positives ranks its
    first at G with AP 0) into ``first`` and ``ap``; returns the (n, G) positive mask."""
    n_g = scores.shape[1]
    srt = np.sort(scores, axis=1)
    pos_mask = np.zeros(scores.shape, bool)
    for i, p in enumerate(pos):
        pos_mask[i, p] = True
        if not len(p):
            first[i], ap[i] = n_g, 0.0
            continue
        ranks = np.sort(_pessimistic_ranks(srt[i], scores[i, p], p))
        first[i] = ranks[0]
        ap[i] = np.mean(np.arange(1, len(ranks) + 1) / (ranks + 1))
    return pos_mask


def rank_queries(
    similarity=None,
    positives=None,
    query_xy=None,
    gallery_xy=None,
    *,
    query_emb=None,
    gallery_emb=None,
    top_n: int = TOP_N,
    chunk: int | None = None,
    progress=None,
    distance=None,
    allow_no_positive: bool = False,
) -> PerQuery:
    """Per-query ranks and top lists, in chunks of queries.

    Args:
        similarity: (Q, G) scores; or give ``query_emb`` (Q, D) and ``gallery_emb`` (G, D).
        positives: per query, the gallery indices of its positives.
        query_xy, gallery_xy: (Q, 2), (G, 2) locations in metres.
        top_n: how many top tiles to keep per query.
        chunk: queries per chunk (default: about 32 M scores a chunk).
        progress: called with the number of queries done per chunk.
        distance: ``distance(top) -> (Q, n)`` metres, replacing the planar distance (datasets of several maps).
        allow_no_positive: a query may have no positive (localize's every-query mode): its first rank is G and
            its AP 0.

    Returns:
        PerQuery: first positive rank, AP, top indices, scores, distances and positive flags.

    Raises:
        ValueError: mismatched inputs, or a score that is NaN or infinite.
    """
    n_q, n_g, block = _score_blocks(similarity, query_emb, gallery_emb)
    pos = _as_positive_lists(positives, n_g, allow_no_positive)
    if len(pos) != n_q:
        raise ValueError(f"{len(pos)} positive lists for {n_q} queries")
    query_xy = np.asarray(query_xy, np.float64)
    gallery_xy = np.asarray(gallery_xy, np.float64)
    n_top = min(top_n, n_g)
    chunk = chunk or max(1, min(2048, (1 << 25) // max(n_g, 1)))
    first = np.empty(n_q, np.int64)
    ap = np.empty(n_q)
    top = np.empty((n_q, n_top), np.int64)
    top_scores = np.empty((n_q, n_top), np.float32)
    top_pos = np.empty((n_q, n_top), bool)
    for a, b in _chunks(n_q, chunk):
        scores = block(a, b)
        if not np.isfinite(scores).all():
            bad = a + int(np.flatnonzero(~np.isfinite(scores).all(1))[0])
            raise ValueError(f"query {bad}: similarity has NaN or inf")
        pos_mask = _first_rank_and_ap(scores, pos[a:b], first[a:b], ap[a:b])
        top[a:b] = _top_n(scores, pos_mask, n_top)
        top_scores[a:b] = np.take_along_axis(scores, top[a:b], 1)
        top_pos[a:b] = np.take_along_axis(pos_mask, top[a:b], 1)
        if progress is not None:
            progress(b - a)
    if distance is None:
        d = np.hypot(gallery_xy[top, 0] - query_xy[:, None, 0], gallery_xy[top, 1] - query_xy[:, None, 1])
    else:
        d = distance(top)
    return PerQuery(first, ap, top, top_scores, d, top_pos)


def summarize(
    pq: PerQuery,
    n_gallery: int,
    ks=DEFAULT_KS,
    sdm_ks=DEFAULT_SDM_KS,
    dis_ks=DEFAULT_DIS_KS,
    sdm_scale: float = 0.001,
    accuracy_m=DEFAULT_ACCURACY_M,
    mask: np.ndarray | None = None,
) -> dict:
    """Aggregate per-query results into the metric dict (docs/metrics.md).

    Args:
        pq: the PerQuery results.
        n_gallery: the gallery's size (Recall@1% and random baselines).
        ks, sdm_ks, dis_ks: the K of Recall@K, SDM@K and Dis@K.
        sdm_scale: s in SDM's exp(-s d), per metre.
        accuracy_m: the distances of accuracy@d.
        mask: only these queries (a subset, e.g. an altitude band).

    Returns:
        Metric name -> value.
    """
    sel = slice(None) if mask is None else np.asarray(mask, bool)
    first, ap, d = pq.first_rank[sel], pq.ap[sel], pq.top_dist[sel]
    out: dict = {"queries": int(len(first)), "gallery": int(n_gallery)}
    if not len(first):
        return out
    for k in ks:
        out[f"recall@{k}"] = float(np.mean(first < k))
    k1 = one_percent_k(n_gallery)
    out["recall@1%"] = float(np.mean(first < k1))
    out["recall@1%_k"] = k1
    out["ap"] = float(np.mean(ap))
    avail = d.shape[1]
    for k in sdm_ks:
        kk = min(k, avail, n_gallery)
        w = (k - np.arange(kk)).astype(np.float64)
        out[f"sdm@{k}"] = float(np.mean((np.exp(-sdm_scale * d[:, :kk]) * w).sum(1) / w.sum()))
    for k in dis_ks:
        kk = min(k, avail, n_gallery)
        out[f"dis@{k}"] = float(np.mean(d[:, :kk].mean(1)))
    for m in accuracy_m:
        out[f"accuracy@{m:g}m"] = float(np.mean(d[:, 0] <= m))
    return out


def retrieval_metrics(
    similarity=None,
    positives=None,
    query_xy=None,
    gallery_xy=None,
    *,
    query_emb=None,
    gallery_emb=None,
    ks=DEFAULT_KS,
    sdm_ks=DEFAULT_SDM_KS,
    dis_ks=DEFAULT_DIS_KS,
    sdm_scale: float = 0.001,
    accuracy_m=DEFAULT_ACCURACY_M,
    chunk: int | None = None,
) -> dict:
    """All retrieval metrics as a dict (docs/metrics.md).

    Args:
        similarity: (Q, G) scores; or give ``query_emb`` (Q, D) and ``gallery_emb`` (G, D) to score in chunks.
        positives: per query, an array of gallery indices.
        query_xy, gallery_xy: (Q, 2), (G, 2) locations in metres.
        ks, sdm_ks, dis_ks: the K of Recall@K, SDM@K and Dis@K.
        sdm_scale: s in SDM's exp(-s d), per metre.
        accuracy_m: the distances of accuracy@d.
        chunk: queries per chunk.

    Returns:
        Metric name -> value.
    """
    n_g = (np.shape(similarity)[1] if similarity is not None else len(gallery_emb))
    top_n = max([TOP_N, *ks, *sdm_ks, *dis_ks])
    pq = rank_queries(similarity, positives, query_xy, gallery_xy, query_emb=query_emb, gallery_emb=gallery_emb,
                      top_n=top_n, chunk=chunk)
    return summarize(pq, n_g, ks, sdm_ks, dis_ks, sdm_scale, accuracy_m)
