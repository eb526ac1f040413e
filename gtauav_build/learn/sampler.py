"""Mutually exclusive batch sampling (Game4Loc's Algorithm 1).

Drone images and tiles are nodes of a bipartite graph whose edges are the
pairs (positive and semi-positive). A batch takes pairs (q, t) such that no
drone image and no tile appears twice and no member's drone is paired with
another member's tile: after placing (q, t), q, t and all their neighbours
are closed for that batch. Each epoch shuffles the pairs (seed + epoch) and
fills batches greedily, one after another, from the pairs still unused; every
pair is used at most once an epoch, and what cannot fill a last batch is
reported as unplaced.

With ``positions`` (geo-neighbour batches, Sample4Geo's GPS sampling), each
batch starts from the next unused pair of the epoch's shuffle and is filled, as
above, from the unused pairs nearest to it first: its members are each other's
hardest negatives on the ground (nearby places look alike), while still no two
share a positive.

With hard tiles (mined batches, Sample4Geo's similarity sampling), each batch is made of groups: an anchor,
the next unused pair of the epoch's shuffle, then, for each of the tiles the model finds nearest to the
anchor's drone image without being related to it (nearest first), the earliest unused pair of that tile in
the shuffle, until the group holds ``group`` pairs; the next anchor follows. Every member of a group is a
pair whose tile the anchor's drone image was closest to confusing, and the exclusivity rules hold as above.
The hard tiles come from the model at the epoch's start (learn/mining.py), so an epoch's batches are a
function of (seed, epoch, that table).
"""

from __future__ import annotations

from collections import deque

import numpy as np


class MutuallyExclusiveBatchSampler:
    """Batches of indices into the pair list.

    queries, tiles: per pair, integer (or hashable) ids of its drone image and tile.
    edges: optional (query, tile) id pairs that count as related (default: the pairs themselves).
    positions: optional (pairs, 2) ground positions (metres): batches of geographic neighbours.
    """

    def __init__(self, queries, tiles, batch_size: int, seed: int = 0, edges=None, drop_last: bool = True,
                 positions=None):
        q = np.asarray(queries)
        t = np.asarray(tiles)
        if len(q) != len(t):
            raise ValueError("queries and tiles must have one entry per pair")
        if batch_size < 2:
            raise ValueError("batch_size must be at least 2 for contrastive batches")
        self.q_codes, q_uni = self._codes(q)
        self.t_codes, t_uni = self._codes(t)
        self.batch_size = batch_size
        self.seed = seed
        self.drop_last = drop_last
        self.epoch = 0
        eq, et = (q, t) if edges is None else (np.asarray([e[0] for e in edges]), np.asarray([e[1] for e in edges]))
        qi = np.searchsorted(q_uni, eq)
        ti = np.searchsorted(t_uni, et)
        ok = (qi < len(q_uni)) & (ti < len(t_uni))
        ok[ok] &= (q_uni[qi[ok]] == eq[ok]) & (t_uni[ti[ok]] == et[ok])
        self.q_nbrs = [[] for _ in range(len(q_uni))]  # tiles related to each query
        self.t_nbrs = [[] for _ in range(len(t_uni))]
        for a, b in zip(qi[ok], ti[ok]):
            self.q_nbrs[a].append(b)
            self.t_nbrs[b].append(a)
        self.positions = None if positions is None else np.asarray(positions, np.float64).reshape(len(q), 2)
        self.hard: dict[int, np.ndarray] = {}  # the latest epoch -> (queries, m) hard tile codes, -1 where none
        self.group = max(2, batch_size // 4)  # pairs per mined group: an anchor and its hardest negatives
        self.unplaced_share = 0.0
        self._cached: tuple | None = None  # (epoch, batches, unplaced share)

    @staticmethod
    def _codes(a):
        uni, inv = np.unique(a, return_inverse=True)
        return inv, uni

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose batches iteration yields (torch's batch_sampler protocol)."""
        self.epoch = epoch

    def set_hard_tiles(self, epoch: int, hard: np.ndarray) -> None:
        """Mine ``epoch``'s batches with ``hard``: per query code (the sorted query ids' order), tile codes
        nearest first, -1 where a row runs out. Only the latest epoch's table is kept (a run's memory does
        not grow with its epochs)."""
        hard = np.asarray(hard)
        if hard.ndim != 2 or len(hard) != len(self.q_nbrs):
            raise ValueError(f"hard tiles: need one row per query ({len(self.q_nbrs)}), got shape {hard.shape}")
        self.hard = {epoch: hard}
        if self._cached is not None and self._cached[0] == epoch:
            self._cached = None

    def batches(self, epoch: int | None = None) -> list[list[int]]:
        """The batches of ``epoch`` (default: ``self.epoch``), built once per epoch and kept: they are a
        function of (seed, epoch) and the epoch's hard tiles, so ``len()`` and iteration never rebuild them."""
        epoch = self.epoch if epoch is None else epoch
        if self._cached is None or self._cached[0] != epoch:
            built = self._build_mined(epoch) if epoch in self.hard else self._build(epoch)  # sets unplaced_share
            self._cached = (epoch, built, self.unplaced_share)
        self.unplaced_share = self._cached[2]
        return [list(b) for b in self._cached[1]]

    def _build(self, epoch: int) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, epoch])
        remaining = list(rng.permutation(len(self.q_codes)))
        shuffled = np.empty(len(remaining), np.int64)
        shuffled[remaining] = np.arange(len(remaining))  # each pair's place in the epoch's shuffle
        out: list[list[int]] = []
        used = np.zeros(len(remaining), bool)  # _Batch marks its members; the unused stay in ``remaining``
        while len(remaining) >= self.batch_size or (remaining and not self.drop_last):
            if self.positions is not None:  # the nearest unused pairs to the batch's first, nearest first
                d = np.linalg.norm(self.positions[remaining] - self.positions[remaining[0]], axis=1)
                remaining = [remaining[i] for i in np.argsort(d, kind="stable")]
            batch, rest = _Batch(self, used), []
            for i, p in enumerate(remaining):
                if batch.add(p):
                    if len(batch) == self.batch_size:
                        rest.extend(remaining[i + 1 :])
                        break
                else:
                    rest.append(p)
            if len(batch) < self.batch_size and self.drop_last:
                break
            if not batch.members:
                break
            out.append(batch.members)
            remaining = rest if self.positions is None else sorted(rest, key=shuffled.__getitem__)
        self.unplaced_share = len(remaining) / max(1, len(self.q_codes))
        return out

    def _build_mined(self, epoch: int) -> list[list[int]]:
        """Batches of groups: an anchor from the shuffle, then the earliest unused pair of each of its hard
        tiles (nearest first) until the group is full; the exclusivity rules as in :meth:`_build`."""
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.q_codes))
        of_tile: list[deque] = [deque() for _ in range(len(self.t_nbrs))]  # each tile's pairs, shuffle order
        for p in order:
            of_tile[self.t_codes[p]].append(int(p))
        hard, used, out, start = self.hard[epoch], np.zeros(len(order), bool), [], 0
        while True:
            while start < len(order) and used[order[start]]:
                start += 1
            batch = _Batch(self, used)
            for p in order[start:]:  # anchors in shuffle order
                if len(batch) == self.batch_size:
                    break
                if used[p] or not batch.add(p):
                    continue
                room = min(self.group - 1, self.batch_size - len(batch))  # the anchor's hard negatives
                for tile in hard[self.q_codes[p]]:
                    if room == 0 or tile < 0:
                        break
                    queue = of_tile[tile]
                    while queue and used[queue[0]]:
                        queue.popleft()
                    if any(batch.add(c) for c in queue if not used[c]):  # the earliest one the batch can take
                        room -= 1
            full = len(batch) == self.batch_size
            if full or (batch.members and not self.drop_last):
                out.append(batch.members)
            else:
                used[batch.members] = False  # a last partial batch is not kept: its pairs stay unplaced
            if not full:
                break
        self.unplaced_share = float((~used).sum()) / max(1, len(order))
        return out

    def __iter__(self):
        return iter(self.batches())

    def __len__(self) -> int:
        return len(self.batches())  # cached per epoch


class _Batch:
    """One batch being filled under the exclusivity rules: no drone image or tile twice, and no member's
    drone image related to another member's tile."""

    def __init__(self, sampler: MutuallyExclusiveBatchSampler, used: np.ndarray):
        self.s = sampler
        self.used = used
        self.members: list[int] = []
        self.closed_q: set = set()
        self.closed_t: set = set()

    def __len__(self) -> int:
        return len(self.members)

    def add(self, p: int) -> bool:
        """Place pair ``p`` (marking it used) when the rules allow; whether it was placed."""
        qc, tc = self.s.q_codes[p], self.s.t_codes[p]
        if qc in self.closed_q or tc in self.closed_t:
            return False
        self.members.append(int(p))
        self.used[p] = True
        self.closed_q.add(qc)
        self.closed_q.update(self.s.t_nbrs[tc])
        self.closed_t.add(tc)
        self.closed_t.update(self.s.q_nbrs[qc])
        return True
