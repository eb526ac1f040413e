"""Weighted-InfoNCE (Game4Loc, AAAI'25), symmetric, as one vectorised expression.

For N pairs with IoU w_i: alpha_i = sigmoid(k * w_i). Row i's target puts
alpha_i on its own pair and spreads (1 - alpha_i) uniformly over the N
references (so the own pair gets alpha_i + (1 - alpha_i)/N):

    L_i = -alpha_i log p_ii - (1 - alpha_i) (1/N) sum_j log p_ij,
    p_ij = softmax_j(s * q_i . r_j),  s = logit_scale (1 / temperature)

computed drone->satellite (rows) and satellite->drone (columns), averaged.
k -> inf gives plain symmetric InfoNCE.

Label smoothing eps mixes every target row with the uniform one,
(1 - eps) t_i + eps / N, as torch's cross_entropy(label_smoothing=eps) does: the
official Game4Loc code trains its InfoNCE baseline with eps = 0.1 (Sample4Geo's
loss), so the paper's InfoNCE row is `--loss infonce --label-smoothing 0.1`.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import UsageError


def soft_targets(iou: torch.Tensor, k: float, smoothing: float = 0.0) -> torch.Tensor:
    """Weighted-InfoNCE's (n, n) targets.

    Args:
        iou: (n,) IoU of each batch member's pair.
        k: the sigmoid's slope: alpha = sigmoid(k * IoU) goes to the pair.
        smoothing: label smoothing, a share mixed with the uniform row.

    Returns:
        (n, n) rows summing to 1: alpha on the diagonal, (1 - alpha) / n spread over the row.
    """
    n = iou.shape[0]
    alpha = torch.sigmoid(k * iou) if k != float("inf") else torch.ones_like(iou)
    targets = torch.diag(alpha) + ((1 - alpha) / n)[:, None].expand(n, n)
    return targets if not smoothing else (1 - smoothing) * targets + smoothing / n


class WeightedInfoNCE(nn.Module):
    """``WeightedInfoNCE(k=5.0)(query_emb, ref_emb, iou, logit_scale) -> scalar``.

    query_emb, ref_emb: (N, D) embeddings of the N pairs in batch order (L2-normalised
    by the caller); iou: (N,); logit_scale: scalar tensor (1/temperature), owned by the model.
    """

    def __init__(self, k: float = 5.0, smoothing: float = 0.0):
        super().__init__()
        self.k, self.smoothing = float(k), float(smoothing)

    def logits(self, query_emb, ref_emb, logit_scale):
        """Scaled cosine similarities of every query with every reference.

        Args:
            query_emb, ref_emb: (n, D) L2-normalised embeddings.
            logit_scale: the scale (1 / temperature).

        Returns:
            (n, n) logits.
        """
        return logit_scale * query_emb @ ref_emb.T

    def forward(self, query_emb, ref_emb, iou, logit_scale):
        """Weighted-InfoNCE over both directions (drone to satellite and back), averaged.

        Args:
            query_emb, ref_emb: (n, D) L2-normalised embeddings, row i of each a pair.
            iou: (n,) the pairs' IoU (their targets' weights).
            logit_scale: the scale (1 / temperature).

        Returns:
            The scalar loss.
        """
        logits = self.logits(query_emb, ref_emb, logit_scale)
        targets = soft_targets(iou.to(logits.dtype), self.k, self.smoothing)
        rows = -(targets * torch.log_softmax(logits, dim=1)).sum(1).mean()
        cols = -(targets * torch.log_softmax(logits.T, dim=1)).sum(1).mean()
        return (rows + cols) / 2


class InfoNCE(WeightedInfoNCE):
    """Plain symmetric InfoNCE (every pair a full positive)."""

    def __init__(self, smoothing: float = 0.0):
        super().__init__(k=float("inf"), smoothing=smoothing)


class TripletLoss(nn.Module):
    """Soft-margin triplet loss with the hardest in-batch negative, both directions."""

    def __init__(self, margin: float = 0.3):
        super().__init__()
        self.margin = margin

    def forward(self, query_emb, ref_emb, iou, logit_scale=None):
        """Triplet margin loss with the hardest in-batch negative, both directions.

        Args:
            query_emb, ref_emb: (n, D) L2-normalised embeddings, row i of each a pair.
            iou: unused (the signature of every loss).
            logit_scale: unused.

        Returns:
            The scalar loss.
        """
        sim = query_emb @ ref_emb.T
        pos = sim.diag()
        mask = torch.eye(len(sim), dtype=torch.bool, device=sim.device)
        neg_r = sim.masked_fill(mask, -4.0).max(1).values
        neg_c = sim.masked_fill(mask, -4.0).max(0).values
        return (torch.relu(self.margin + neg_r - pos).mean() + torch.relu(self.margin + neg_c - pos).mean()) / 2


def make_loss(name: str, k: float, smoothing: float = 0.0):
    """The loss by its --loss name.

    Args:
        name: weighted-infonce, infonce or triplet.
        k: weighted-infonce's sigmoid slope.
        smoothing: label smoothing of the two InfoNCE losses.

    Returns:
        The loss module.

    Raises:
        UsageError: an unknown name.
    """
    if name == "weighted-infonce":
        return WeightedInfoNCE(k, smoothing)
    if name == "infonce":
        return InfoNCE(smoothing)
    if name == "triplet":
        if smoothing:
            raise UsageError("--label-smoothing: the triplet loss has no targets to smooth; leave it at 0")
        return TripletLoss()
    raise UsageError(f"--loss {name!r}: choose weighted-infonce, infonce or triplet")
