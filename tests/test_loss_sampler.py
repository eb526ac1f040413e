"""Loss against a naive per-row implementation of the paper's formula; sampler exclusivity properties."""

import math

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gtauav_build import MutuallyExclusiveBatchSampler, WeightedInfoNCE


def naive_loss(q, r, iou, scale, k):
    """Per row, literally: -a log p(own) - (1-a) (1/N) sum_i log p(i), both directions, averaged."""
    n = len(q)

    def direction(a_emb, b_emb):
        total = 0.0
        for i in range(n):
            logits = [scale * torch.dot(a_emb[i], b_emb[j]) for j in range(n)]
            lse = torch.logsumexp(torch.stack(logits), 0)
            alpha = 1 / (1 + torch.exp(-k * iou[i])) if k != math.inf else torch.tensor(1.0)
            own = -(logits[i] - lse)
            uniform = -sum(logits[j] - lse for j in range(n)) / n
            total = total + alpha * own + (1 - alpha) * uniform
        return total / n

    return (direction(q, r) + direction(r, q)) / 2


def emb(n, d, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g, dtype=torch.float64), dim=1)


@pytest.mark.parametrize("k", [0.0, 5.0, 20.0, math.inf])
def test_loss_and_gradient_equal_naive_formula(k):
    q, r = emb(9, 6, 0).requires_grad_(), emb(9, 6, 1).requires_grad_()
    iou = torch.rand(9, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    scale = torch.tensor(3.0, dtype=torch.float64, requires_grad=True)
    got = WeightedInfoNCE(k)(q, r, iou, scale)
    gq, gr, gs = torch.autograd.grad(got, (q, r, scale))
    ref = naive_loss(q, r, iou, scale, k)
    rq, rr, rs = torch.autograd.grad(ref, (q, r, scale))
    assert float(got.detach()) == pytest.approx(float(ref.detach()), rel=1e-12)
    for a, b in ((gq, rq), (gr, rr), (gs, rs)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_large_k_is_plain_symmetric_infonce():
    q, r = emb(16, 8, 3), emb(16, 8, 4)
    scale = torch.tensor(10.0, dtype=torch.float64)
    logits = scale * q @ r.T
    labels = torch.arange(16)
    infonce = (torch.nn.functional.cross_entropy(logits, labels) + torch.nn.functional.cross_entropy(logits.T, labels)) / 2
    iou = torch.ones(16, dtype=torch.float64)
    assert float(WeightedInfoNCE(math.inf)(q, r, torch.rand(16, dtype=torch.float64), scale)) == pytest.approx(float(infonce))
    assert float(WeightedInfoNCE(60.0)(q, r, iou, scale)) == pytest.approx(float(infonce), rel=1e-9)
    assert abs(float(WeightedInfoNCE(2.0)(q, r, iou, scale)) - float(infonce)) > 1e-3


def test_temperature_learns():
    q, r = emb(32, 8, 5), emb(32, 8, 5) + 0.05 * emb(32, 8, 6)  # aligned pairs: a sharper softmax is better
    log_scale = torch.nn.Parameter(torch.tensor(0.0, dtype=torch.float64))
    opt = torch.optim.SGD([log_scale], lr=0.5)
    loss_fn = WeightedInfoNCE(5.0)
    iou = torch.full((32,), 0.6, dtype=torch.float64)
    for _ in range(20):
        opt.zero_grad()
        loss_fn(q, r, iou, log_scale.exp()).backward()
        opt.step()
    assert float(log_scale.detach()) > 0.5


def check_batches(queries, tiles, batches):
    """Exclusivity of every batch, checked against the pair list itself; returns pairs used."""
    edges = list(zip(queries, tiles))
    nbr_q = {}
    for a, b in edges:
        nbr_q.setdefault(a, set()).add(b)
    used = []
    for batch in batches:
        qs = [queries[i] for i in batch]
        ts = [tiles[i] for i in batch]
        assert len(set(qs)) == len(qs) and len(set(ts)) == len(ts)
        for i, qq in enumerate(qs):
            for j, tt in enumerate(ts):
                if i != j:
                    assert tt not in nbr_q.get(qq, set()), (qq, tt)
        used += batch
    assert len(used) == len(set(used))  # each pair at most once an epoch
    return len(used)


def gta_like_graph(seed, n_q=1500, n_t=900):
    """Each drone image pairs with 2-8 tiles of a local neighbourhood (like GTA-UAV's pair graph)."""
    rng = np.random.default_rng(seed)
    pos_t = rng.uniform(0, 30, (n_t, 2))
    q, t = [], []
    for i in range(n_q):
        c = rng.uniform(0, 30, 2)
        near = np.argsort(np.linalg.norm(pos_t - c, axis=1))[: rng.integers(2, 9)]
        q += [i] * len(near)
        t += near.tolist()
    return q, t


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 1000), batch=st.sampled_from([16, 64]))
def test_sampler_exclusive_and_covers_gta_like_graph(seed, batch):
    queries, tiles = gta_like_graph(seed)
    s = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=batch, seed=seed)
    b0 = s.batches(0)
    n = check_batches(queries, tiles, b0)
    assert all(len(b) == batch for b in b0)
    assert n / len(queries) >= 0.95
    assert s.unplaced_share == pytest.approx(1 - n / len(queries))
    assert s.batches(1) != b0 and s.batches(0) == b0  # differs between epochs, reproducible


def test_sampler_on_a_real_pair_table(tmp_path):
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
    from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
    from gtauav_build.tiles.source import open_mosaic

    from .conftest import invoke, smooth_rgb, write_geotiff

    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(512, 512), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp_path / "ds"
    with open_mosaic(src) as m:
        build_pyramid(m, ds, TileOptions(zooms=[2, 3, 4], tile_size=64, offsets=[0, 32]))
    write_poses(tmp_path / "p.csv", sample_poses((1000, 3976, 2024, 5000), 400, seed=3, ranges=PoseRanges(alt=(60, 250))))
    assert invoke(*["-q", "pair", str(ds), "--poses", str(tmp_path / "p.csv")]).exit_code == 0
    p = pq.read_table(ds / "pairs.parquet").to_pylist()
    queries, tiles = [r["query_id"] for r in p], [r["tile_id"] for r in p]
    for seed in range(3):
        s = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=16, seed=seed)
        assert check_batches(queries, tiles, s.batches(0)) > 0


def test_sampler_len_and_iteration_build_an_epoch_once(monkeypatch):
    queries, tiles = gta_like_graph(0)
    s = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=16, seed=0)
    calls = []
    build = s._build
    monkeypatch.setattr(s, "_build", lambda epoch: calls.append(epoch) or build(epoch))
    n = len(s)
    assert len(s) == n == len(list(iter(s))) and calls == [0]  # one build for len, len and iteration
    s.set_epoch(1)
    first = list(iter(s))
    assert len(s) == len(first) and calls == [0, 1]
    first[0].append(-1)  # a caller changing its copy does not change the epoch's batches
    assert -1 not in list(iter(s))[0]


def test_geo_batches_stay_exclusive_and_gather_neighbours():
    """#39 item 2: batches of geographic neighbours (Sample4Geo's GPS sampling) keep mutual exclusivity, use
    each pair at most once, are seeded, and are far tighter on the ground than the plain sampler's."""
    rng = np.random.default_rng(4)
    pos_t = rng.uniform(0, 30, (900, 2))
    queries, tiles, where = [], [], []
    for i in range(1500):  # as gta_like_graph, keeping each pair's place
        c = rng.uniform(0, 30, 2)
        near = np.argsort(np.linalg.norm(pos_t - c, axis=1))[: rng.integers(2, 9)]
        queries += [i] * len(near)
        tiles += near.tolist()
        where += [pos_t[j] for j in near]
    where = np.array(where)
    plain = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=32, seed=1)
    geo = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=32, seed=1, positions=where)
    b_plain, b_geo = plain.batches(0), geo.batches(0)
    n = check_batches(queries, tiles, b_geo)
    assert n / len(queries) >= 0.9 and all(len(b) == 32 for b in b_geo)

    def spread(batches):  # the median over batches of the members' mean distance to their centre
        return float(np.median([np.linalg.norm(where[b] - where[b].mean(0), axis=1).mean() for b in batches]))

    assert spread(b_geo) < 0.5 * spread(b_plain), (spread(b_geo), spread(b_plain))
    assert geo.batches(1) != b_geo and geo.batches(0) == b_geo
    assert MutuallyExclusiveBatchSampler(queries, tiles, 32, seed=1, positions=where).batches(0) == b_geo


def test_mined_batches_are_groups_of_an_anchor_and_its_hard_tiles():
    """#39 item 2: with no pair closing another (one tile per drone image), a mined batch is, group after
    group, an anchor from the epoch's shuffle then the pairs of its hard tiles in order (worked out here from
    the rule, not from the sampler), until the batch is full; a used pair is skipped."""
    n, batch = 40, 8  # groups of 2 = batch // 4
    queries, tiles = list(range(n)), [100 + i for i in range(n)]  # drone image i <-> tile 100 + i only
    hard = np.array([[(i + 1) % n, (i + 2) % n, -1] for i in range(n)])  # codes: the next two drone images' tiles
    s = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=batch, seed=3)
    s.set_hard_tiles(0, hard)
    order = np.random.default_rng([3, 0]).permutation(n)
    want, used, current = [], set(), []
    for a in order:  # the rule by hand: anchor, then its first hard tile's pair not used yet
        if a in used:
            continue
        current.append(int(a))
        used.add(a)
        nxt = next((j for j in hard[a] if j >= 0 and j not in used), None)
        if nxt is not None and len(current) < batch:
            current.append(int(nxt))
            used.add(nxt)
        if len(current) == batch:
            want.append(current)
            current = []
    assert s.batches(0) == want and s.group == 2
    assert s.unplaced_share == pytest.approx(len(current) / n)
    assert s.batches(1) != want  # no table for epoch 1: plain mutually exclusive batches


def test_mined_batches_keep_exclusivity_on_a_gta_like_graph():
    queries, tiles = gta_like_graph(5)
    s = MutuallyExclusiveBatchSampler(queries, tiles, batch_size=32, seed=0)
    rng = np.random.default_rng(0)
    hard = np.stack([rng.permutation(len(s.t_nbrs))[:40] for _ in range(len(s.q_nbrs))])
    s.set_hard_tiles(0, hard)
    b = s.batches(0)
    n = check_batches(queries, tiles, b)  # no image twice, no member paired with another's tile, no pair twice
    assert all(len(x) == 32 for x in b) and n / len(queries) >= 0.8
    # members after each anchor are pairs of that anchor's hard tiles
    tile_code = s.t_codes
    from_hard = sum(tile_code[p] in set(hard[s.q_codes[x[0]]]) for x in b for p in x[1:s.group])
    assert from_hard >= 0.8 * len(b) * (s.group - 1)
    with pytest.raises(ValueError, match="one row per query"):
        s.set_hard_tiles(1, hard[:-1])


def test_hard_tiles_are_the_nearest_unrelated_tiles_by_brute_force():
    from gtauav_build.learn.mining import hard_tiles

    rng = np.random.default_rng(2)
    q = rng.normal(size=(30, 8)).astype(np.float32)
    t = rng.normal(size=(12, 8)).astype(np.float32)
    related = [sorted(rng.choice(12, rng.integers(0, 4), replace=False).tolist()) for _ in range(30)]
    related[0] = list(range(11))  # one tile left: the rest of the row is -1
    got = hard_tiles(q, t, related, keep=5)
    for i in range(30):
        sims = [(-float(np.dot(q[i], t[j])), j) for j in range(12) if j not in related[i]]
        want = [j for _, j in sorted(sims)][:5]
        assert got[i].tolist() == want + [-1] * (5 - len(want))
