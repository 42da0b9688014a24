"""Loss terms of the feature space: metric learning on the codes, reconstruction, and the optional norm term.

``L = L_lmc + lambda * L_reconst (+ w * L_norm)``. ``L_lmc`` is pytorch-metric-learning's contrastive loss on
the cosine similarity of the codes, over pairs mined by ``PairMarginMiner``. Both margins are set for a
*similarity* (the library's defaults assume a distance), which gives a positive term ``relu(1 - s)`` and a
negative term ``relu(s - M)``; the paper prints ``max(M - b, 0)`` for the latter, which has the wrong sign.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:  # imported by metric_loss: the library pulls in scipy.stats (~0.7 s of every CLI start)
    from pytorch_metric_learning.losses import ContrastiveLoss
    from pytorch_metric_learning.miners import PairMarginMiner


@dataclass
class MetricLoss:
    """Mined contrastive loss on codes. Call with ``codes [N, d]`` and integer ``classes [N]``."""

    miner: PairMarginMiner
    loss: ContrastiveLoss
    pos_margin: float = 1.0
    neg_margin: float = 0.5

    def library(self, codes: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """The loss as pytorch-metric-learning computes it: mined index pairs, then the contrastive loss."""
        pairs = self.miner(codes, classes)
        return self.loss(codes, classes, pairs)

    def __call__(self, codes: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """The same value as :meth:`library` (tests check value and gradient), on dense ``[N, N]`` masks.

        Written out because the library's path (index tensors of every pair, mined, gathered, reduced
        with Python bookkeeping per call) took ~6 ms of a ~20 ms autoencoder step on a 256-sample batch
        of 8-D codes, 30 % of the stage; here ~0.4 ms. Mining keeps exactly the pairs whose term is
        non-zero (positives with ``s < pos_margin``, negatives with ``s > neg_margin``) and the reducer
        (AvgNonZeroReducer) averages each term over those pairs, then sums the two terms.
        """
        z = F.normalize(codes, p=2, dim=1)
        s = z @ z.T
        same = classes[:, None] == classes[None, :]
        same.fill_diagonal_(False)
        diff = classes[:, None] != classes[None, :]
        pos = torch.where(same, F.relu(self.pos_margin - s), 0.0)
        neg = torch.where(diff, F.relu(s - self.neg_margin), 0.0)
        n_pos = (pos > 0).sum().clamp_min(1)
        n_neg = (neg > 0).sum().clamp_min(1)
        return pos.sum() / n_pos + neg.sum() / n_neg


def metric_loss(neg_margin: float = 0.5, pos_margin: float = 1.0) -> MetricLoss:
    """The miner + loss pair of the paper for cosine similarity.

    The miner keeps positive pairs with ``s < pos_margin`` and negative pairs with ``s > neg_margin`` (the
    ones that contribute a non-zero loss); the loss is ``relu(pos_margin - s)`` on positives and
    ``relu(s - neg_margin)`` on negatives, each averaged over its non-zero pairs.
    """
    from pytorch_metric_learning.distances import CosineSimilarity
    from pytorch_metric_learning.losses import ContrastiveLoss
    from pytorch_metric_learning.miners import PairMarginMiner

    return MetricLoss(
        miner=PairMarginMiner(pos_margin=pos_margin, neg_margin=neg_margin, distance=CosineSimilarity()),
        loss=ContrastiveLoss(pos_margin=pos_margin, neg_margin=neg_margin, distance=CosineSimilarity()),
        pos_margin=pos_margin,
        neg_margin=neg_margin,
    )


def reconstruction_loss(feats: torch.Tensor, recon: torch.Tensor) -> torch.Tensor:
    """``d_cos + d_L2``: batch mean of ``(1 - cos(f, f_hat)) + ||f - f_hat||_2``, both ``[N, D]``."""
    d_cos = 1.0 - F.cosine_similarity(feats, recon, dim=-1)
    d_l2 = torch.linalg.vector_norm(feats - recon, dim=-1)
    return (d_cos + d_l2).mean()


def norm_loss(
    codes: torch.Tensor, shared: torch.Tensor, shared_max: float = 0.5, single_min: float = 2.0
) -> torch.Tensor:
    """Explicit norm term: ``relu(|z| - shared_max)`` on shared-label samples, ``relu(single_min - |z|)`` on
    the others (single-instance labels and image features), averaged over the batch.

    ``codes [N, d]``, ``shared [N] bool``. The cosine loss has no gradient on ``|z|``, so without this term
    the paper's norm test relies on a side effect of reconstruction (docs/DESIGN.md §5).
    """
    n = torch.linalg.vector_norm(codes, dim=-1)
    per = torch.where(shared, F.relu(n - shared_max), F.relu(single_min - n))
    return per.mean()
