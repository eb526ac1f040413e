"""Metrics against naive references written here (sort each row, loop, scikit-learn AP)."""

import math

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from gtauav_build import retrieval_metrics


def naive_order(scores, positives):
    """Full ranking with the documented tie rule: score desc, non-positives first, then index."""
    g = len(scores)
    is_pos = np.isin(np.arange(g), positives)
    return sorted(range(g), key=lambda j: (-scores[j], is_pos[j], j))


def naive_metrics(sim, positives, qxy, gxy, ks=(1, 5, 10), sdm_ks=(1, 3, 5), dis_ks=(1, 3, 5), s=0.001,
                  acc=(5, 10, 25, 50, 100, 250)):
    q, g = sim.shape
    rec = {k: 0.0 for k in ks}
    k1 = max(1, int(round(g * 0.01)))
    rec1 = 0.0
    aps, sdm, dis, accs = [], {k: [] for k in sdm_ks}, {k: [] for k in dis_ks}, {m: 0.0 for m in acc}
    for i in range(q):
        order = naive_order(sim[i], positives[i])
        labels = np.isin(order, positives[i]).astype(int)
        first = int(np.argmax(labels))
        for k in ks:
            rec[k] += first < k
        rec1 += first < k1
        # scikit-learn AP on the ranked list: strictly decreasing scores by rank
        aps.append(average_precision_score(labels, -np.arange(g)))
        d = [math.dist(qxy[i], gxy[j]) for j in order]
        for k in sdm_ks:
            num = sum((k - t) * math.exp(-s * d[t]) for t in range(min(k, g)))
            den = sum((k - t) for t in range(min(k, g)))
            sdm[k].append(num / den)
        for k in dis_ks:
            dis[k].append(sum(d[: min(k, g)]) / min(k, g))
        for m in acc:
            accs[m] += d[0] <= m
    out = {f"recall@{k}": rec[k] / q for k in ks}
    out["recall@1%"] = rec1 / q
    out["ap"] = float(np.mean(aps))
    out.update({f"sdm@{k}": float(np.mean(v)) for k, v in sdm.items()})
    out.update({f"dis@{k}": float(np.mean(v)) for k, v in dis.items()})
    out.update({f"accuracy@{m:g}m": accs[m] / q for m in acc})
    return out


def check(sim, positives, qxy, gxy, **kw):
    got = retrieval_metrics(sim, positives, qxy, gxy, **kw)
    ref = naive_metrics(sim, positives, qxy, gxy)
    for k, v in ref.items():
        assert got[k] == pytest.approx(v, abs=1e-9), k
    return got


def random_case(seed, q=40, g=150, ties=False):
    rng = np.random.default_rng(seed)
    sim = rng.standard_normal((q, g)).astype(np.float32)
    if ties:
        sim = np.round(sim * 2) / 2  # few distinct values: many ties
    positives = [rng.choice(g, size=rng.integers(1, min(6, g) + 1), replace=False) for _ in range(q)]
    qxy = rng.uniform(0, 2000, (q, 2))
    gxy = rng.uniform(0, 2000, (g, 2))
    return sim, positives, qxy, gxy


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_cases(seed):
    check(*random_case(seed))


@pytest.mark.parametrize("seed", [3, 4])
def test_heavy_ties(seed):
    check(*random_case(seed, ties=True))


def test_embeddings_in_chunks_equal_similarity():
    rng = np.random.default_rng(5)
    qe = rng.standard_normal((33, 16)).astype(np.float32)
    ge = rng.standard_normal((90, 16)).astype(np.float32)
    _, positives, qxy, gxy = random_case(5, q=33, g=90)
    a = retrieval_metrics(qe @ ge.T, positives, qxy, gxy)
    b = retrieval_metrics(None, positives, qxy, gxy, query_emb=qe, gallery_emb=ge, chunk=7)
    assert a == b


def test_constant_scores_rank_positives_last():
    sim = np.zeros((3, 50), np.float32)
    positives = [np.array([0]), np.array([10, 20]), np.arange(50)]
    got = check(sim, positives, np.zeros((3, 2)), np.zeros((50, 2)))
    assert got["recall@10"] == pytest.approx(1 / 3)  # only the all-positive query


def test_k_larger_than_gallery_and_gallery_of_one():
    sim, positives, qxy, gxy = random_case(6, q=10, g=4)
    got = check(sim, positives, qxy, gxy)
    assert got["recall@5"] == got["recall@10"] == 1.0
    one = check(np.ones((2, 1), np.float32), [np.array([0]), np.array([0])], np.zeros((2, 2)), np.ones((1, 2)))
    assert one["recall@1"] == 1.0 and one["ap"] == 1.0
    assert one["dis@5"] == pytest.approx(math.sqrt(2))


def test_hand_worked_example():
    """The example of docs/metrics.md."""
    sim = np.array([[0.9, 0.8, 0.7, 0.6, 0.5]], np.float32)
    positives = [np.array([1, 3])]
    qxy = np.array([[0.0, 0.0]])
    gxy = np.array([[300.0, 400.0], [0.0, 100.0], [600.0, 800.0], [0.0, 0.0], [1000.0, 0.0]])
    got = retrieval_metrics(sim, positives, qxy, gxy)
    assert got["recall@1"] == 0.0 and got["recall@5"] == 1.0
    assert got["ap"] == pytest.approx((1 / 2 + 2 / 4) / 2)  # 0.5
    assert got["dis@1"] == pytest.approx(500.0)
    assert got["dis@3"] == pytest.approx((500 + 100 + 1000) / 3)
    assert got["sdm@3"] == pytest.approx((3 * math.exp(-0.5) + 2 * math.exp(-0.1) + 1 * math.exp(-1.0)) / 6)
    assert got["accuracy@250m"] == 0.0


def test_bad_input():
    with pytest.raises(ValueError, match="no positive"):
        retrieval_metrics(np.zeros((1, 3)), [np.array([], int)], np.zeros((1, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        retrieval_metrics(np.full((1, 3), np.nan), [np.array([0])], np.zeros((1, 2)), np.zeros((3, 2)))
