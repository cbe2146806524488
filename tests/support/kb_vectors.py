"""Synthetic embeddings for tests and benchmarks: clustered unit vectors of low intrinsic dimension.

Learned embeddings are not uniform on the 128-d sphere (on which nearest neighbours are nearly
equidistant and every index degrades to brute force); they concentrate near a low-dimensional,
clustered set. We mimic that: a mixture of Gaussians in an ``intrinsic_dim``-d subspace, a random
rotation into ``dim`` dimensions, a little isotropic noise, then L2 normalisation.
"""

from __future__ import annotations

import numpy as np


def clustered_unit_vectors(
    n: int,
    *,
    dim: int = 128,
    intrinsic_dim: int = 12,
    n_components: int = 32,
    spread: float = 0.35,
    noise: float = 0.02,
    seed: int = 0,
    n_queries: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` database rows and ``n_queries`` query rows from one distribution.

    Args:
        n: database rows.
        dim: ambient dimension.
        intrinsic_dim: dimension of the subspace holding the mixture.
        n_components: Gaussian components (their means ~ N(0, I) in the subspace).
        spread: per-component standard deviation, relative to the unit-variance means.
        noise: isotropic standard deviation added in all ``dim`` dimensions, before normalising.
        seed: everything is drawn from ``np.random.default_rng(seed)``.
        n_queries: held-out query rows drawn from the same mixture.

    Returns:
        (n, dim) and (n_queries, dim) float32 C-contiguous unit rows.
    """
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((dim, intrinsic_dim)))[0].T.astype(np.float32)  # (d_int, dim) orthonormal
    means = rng.standard_normal((n_components, intrinsic_dim)).astype(np.float32)

    def draw(m: int) -> np.ndarray:
        out = np.empty((m, dim), dtype=np.float32)
        for s in range(0, m, 1 << 16):  # chunked: 1M rows never need more than a few hundred MB at once
            b = min(1 << 16, m - s)
            comp = rng.integers(0, n_components, size=b)
            z = means[comp] + spread * rng.standard_normal((b, intrinsic_dim), dtype=np.float32)
            v = z @ basis + noise * rng.standard_normal((b, dim), dtype=np.float32)
            out[s : s + b] = v / np.linalg.norm(v, axis=1, keepdims=True)
        return out

    return draw(n), draw(n_queries)
