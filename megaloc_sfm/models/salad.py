"""SALAD aggregation (Sinkhorn Algorithm for Locally Aggregated Descriptors).

Local features are softly assigned to clusters by optimal transport with a
dustbin, aggregated per cluster, and concatenated with a global token.
Parameter names follow the published MegaLoc checkpoint (``aggregator.agg.*``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def log_sinkhorn(
    scores: torch.Tensor, log_a: torch.Tensor, log_b: torch.Tensor, iters: int
) -> torch.Tensor:
    """Entropic optimal transport in log space.

    Args:
        scores: ``[B, M, N]`` log-potentials.
        log_a: ``[M]`` log row marginals; log_b: ``[N]`` log column marginals.
    Returns:
        ``[B, M, N]`` log transport plan.
    """
    u = torch.zeros_like(scores[:, :, 0])
    v = torch.zeros_like(scores[:, 0, :])
    for _ in range(iters):
        u = log_a - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
        v = log_b - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
    return scores + u.unsqueeze(2) + v.unsqueeze(1)


def matching_probs(scores: torch.Tensor, dustbin: torch.Tensor, iters: int = 3) -> torch.Tensor:
    """Cluster assignment of each feature, the dustbin row dropped.

    Args:
        scores: ``[B, K, N]`` cluster scores of N features for K clusters (N > K).
        dustbin: scalar score of the dustbin cluster.
    Returns:
        ``[B, K, N]`` assignment weights (the transport plan scaled by ``N + K``).
    """
    B, K, N = scores.shape
    aug = torch.cat([scores, dustbin.to(scores.dtype).expand(B, 1, N)], dim=1)
    norm = -math.log(N + K)
    log_a = torch.full((K + 1,), norm, dtype=scores.dtype, device=scores.device)
    log_a[-1] = norm + math.log(N - K)  # the dustbin takes the mass the clusters leave
    log_b = torch.full((N,), norm, dtype=scores.dtype, device=scores.device)
    log_p = log_sinkhorn(aug, log_a, log_b, iters) - norm
    return log_p[:, :-1].exp()


class SALAD(nn.Module):
    """``([B, C, H, W], [B, C]) -> [B, token_dim + clusters * cluster_dim]``, unit norm.

    ``fused=False`` aggregates the reference way, by materialising the
    ``[B, cluster_dim, clusters, N]`` product with ``repeat`` (naive baseline).
    """

    def __init__(
        self,
        channels: int = 768,
        clusters: int = 64,
        cluster_dim: int = 256,
        token_dim: int = 256,
        mlp_dim: int = 512,
        sinkhorn_iters: int = 3,
        fused: bool = True,
        dropout: float = 0.3,
    ) -> None:
        super().__init__()
        self.clusters = clusters
        self.cluster_dim = cluster_dim
        self.sinkhorn_iters = sinkhorn_iters
        self.fused = fused
        self.token_features = nn.Sequential(
            nn.Linear(channels, mlp_dim), nn.ReLU(), nn.Linear(mlp_dim, token_dim)
        )
        # Index 1 is SALAD's dropout (0.3 in the reference training); it has no tensors and
        # does nothing in eval mode, so the checkpoint's names and descriptors are unaffected.
        self.cluster_features = nn.Sequential(
            nn.Conv2d(channels, mlp_dim, 1),
            nn.Dropout(dropout),
            nn.ReLU(),
            nn.Conv2d(mlp_dim, cluster_dim, 1),
        )
        self.score = nn.Sequential(
            nn.Conv2d(channels, mlp_dim, 1),
            nn.Dropout(dropout),
            nn.ReLU(),
            nn.Conv2d(mlp_dim, clusters, 1),
        )
        self.dust_bin = nn.Parameter(torch.tensor(1.0))

    @property
    def min_patches(self) -> int:
        """Fewest local features the optimal transport accepts (more than the clusters)."""
        return self.clusters + 1

    def forward(self, feats: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        """Aggregate a feature map ``[B, C, H, W]`` and its class token ``[B, C]``."""
        n = feats.shape[-2] * feats.shape[-1]
        if n < self.min_patches:
            raise ValueError(
                f"SALAD needs at least {self.min_patches} local features, got {n} "
                f"({feats.shape[-2]}x{feats.shape[-1]} patches)"
            )
        f = self.cluster_features(feats).flatten(2)  # [B, D, N]
        # The transport runs in float32 even under autocast: logsumexp in half precision drifts.
        scores = self.score(feats).flatten(2).float()
        p = matching_probs(scores, self.dust_bin.float(), self.sinkhorn_iters)
        t = self.token_features(token)  # [B, T]
        if self.fused:
            agg = torch.einsum("bdn,bkn->bdk", f, p.to(f.dtype))  # [B, D, K]
        else:
            pr = p.unsqueeze(1).repeat(1, self.cluster_dim, 1, 1)
            fr = f.unsqueeze(2).repeat(1, 1, self.clusters, 1)
            agg = (fr * pr).sum(dim=-1)
        out = torch.cat([F.normalize(t, dim=-1), F.normalize(agg, dim=1).flatten(1)], dim=-1)
        return F.normalize(out, dim=-1)
