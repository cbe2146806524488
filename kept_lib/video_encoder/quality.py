"""How useful an embedding is for retrieval: the future of the nearest kb clip vs the query's own future.

Pure numpy. For each query clip q with future trajectory ``F_q`` (6 x 2, metres, t0 frame) and the kb
clips' futures ``F_k``, the error of a kb clip is the average displacement ``ADE(q, k) = mean_t
||F_q[t] - F_k[t]||_2``. We report its mean over queries for: the nearest kb clip by embedding (cosine,
i.e. inner product of unit rows), the mean of a random kb clip (the exact expectation over the kb), and
the oracle (the kb clip with the smallest ADE).
"""

from __future__ import annotations

import numpy as np


def futures(fut_x, fut_y) -> np.ndarray:
    """Lists of per-clip x and y futures -> (N, 6, 2) float64."""
    return np.stack([np.stack([np.asarray(x, float), np.asarray(y, float)], axis=-1) for x, y in zip(fut_x, fut_y)])


def pairwise_ade(query_fut: np.ndarray, kb_fut: np.ndarray) -> np.ndarray:
    """(Nq, 6, 2), (Nk, 6, 2) -> (Nq, Nk) mean over steps of the L2 distance between the two futures."""
    diff = query_fut[:, None] - kb_fut[None]  # (Nq, Nk, 6, 2)
    return np.sqrt((diff**2).sum(-1)).mean(-1)


def nearest_by_embedding(query_emb: np.ndarray, kb_emb: np.ndarray) -> np.ndarray:
    """(Nq, m), (Nk, m) unit rows -> (Nq,) index of the most similar kb row (inner product)."""
    return np.argmax(query_emb @ kb_emb.T, axis=1)


def retrieval_quality(query_emb: np.ndarray, query_fut: np.ndarray, kb_emb: np.ndarray, kb_fut: np.ndarray
                      ) -> dict[str, float]:
    """Mean future ADE (m) of the embedding's nearest kb clip, a random kb clip and the oracle kb clip.

    Args:
        query_emb: (Nq, m) L2-normalised query embeddings.
        query_fut: (Nq, 6, 2) query futures.
        kb_emb: (Nk, m) L2-normalised kb embeddings.
        kb_fut: (Nk, 6, 2) kb futures.

    Returns:
        {"nearest": ..., "random": ..., "oracle": ...} in metres.
    """
    ade = pairwise_ade(query_fut, kb_fut)  # (Nq, Nk)
    nn_idx = nearest_by_embedding(query_emb, kb_emb)
    return {
        "nearest": float(ade[np.arange(len(ade)), nn_idx].mean()),
        "random": float(ade.mean()),
        "oracle": float(ade.min(axis=1).mean()),
    }
