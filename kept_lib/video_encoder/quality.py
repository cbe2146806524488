"""How useful an embedding is for retrieval: the future of the nearest kb clip vs the query's own future.

Pure numpy. For each query clip q with future trajectory ``F_q`` (6 x 2, metres, t0 frame) and the kb
clips' futures ``F_k``, the error of a kb clip is the average displacement ``ADE(q, k) = mean_t
||F_q[t] - F_k[t]||_2``. We report its mean over queries for: the nearest kb clip by embedding (cosine,
i.e. inner product of unit rows), the mean of a random kb clip (the exact expectation over the kb), and
the oracle (the kb clip with the smallest ADE).

The same measure drives checkpoint selection during training (:func:`knn_future_ade`: validation clips as
queries, the training clips as the database), and :func:`effective_rank` flags a collapsing embedding.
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


def nearest_by_embedding(query_emb: np.ndarray, kb_emb: np.ndarray, k: int = 1) -> np.ndarray:
    """(Nq, m), (Nk, m) unit rows -> (Nq, k) indices of the k most similar kb rows (inner product), most
    similar first; ties go to the lower index."""
    return np.argsort(-(query_emb @ kb_emb.T), axis=1, kind="stable")[:, :k]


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
    nn_idx = nearest_by_embedding(query_emb, kb_emb)  # (Nq, 1)
    return {
        "nearest": float(np.take_along_axis(ade, nn_idx, axis=1).mean()),
        "random": float(ade.mean()),
        "oracle": float(ade.min(axis=1).mean()),
    }


def knn_future_ade(query_emb: np.ndarray, query_fut: np.ndarray, db_emb: np.ndarray, db_fut: np.ndarray,
                   k: int = 1) -> float:
    """Mean future ADE (m) between each query and its ``k`` nearest database rows by embedding.

    The validation retrieval metric of the encoder's checkpoint selection: for every query, the ADE to each
    of its k most similar database clips (inner product of unit rows; ties broken by the lower index),
    averaged over those k and then over the queries. With k = 1 it is ``retrieval_quality(...)["nearest"]``.

    Args:
        query_emb: (Nq, m) L2-normalised query embeddings.
        query_fut: (Nq, 6, 2) query futures.
        db_emb: (Nd, m) L2-normalised database embeddings.
        db_fut: (Nd, 6, 2) database futures.
        k: neighbours per query, 1 <= k <= Nd.

    Returns:
        The mean in metres.

    Raises:
        ValueError: empty inputs, mismatched rows, or k outside [1, Nd].
    """
    nq, nd = len(query_emb), len(db_emb)
    if nq == 0 or nd == 0 or len(query_fut) != nq or len(db_fut) != nd:
        raise ValueError(f"need matching, non-empty rows: query {nq} emb / {len(query_fut)} fut, "
                         f"db {nd} emb / {len(db_fut)} fut")
    if not 1 <= k <= nd:
        raise ValueError(f"k must be in [1, {nd}] (database rows), got {k}")
    nn_idx = nearest_by_embedding(query_emb, db_emb, k)  # (Nq, k)
    ade = pairwise_ade(query_fut, db_fut)  # (Nq, Nd)
    return float(np.take_along_axis(ade, nn_idx, axis=1).mean())


def effective_rank(emb: np.ndarray) -> float:
    """Effective rank (Roy & Vetterli 2007) of the centred rows: exp of the entropy of the normalised singular
    values. (N, m) -> a value in [1, min(N - 1, m)]; 1 = every row on one line (collapse), ~m = isotropic.

    Raises:
        ValueError: fewer than two rows.
    """
    if emb.ndim != 2 or len(emb) < 2:
        raise ValueError(f"effective_rank needs (N >= 2, m) rows, got shape {emb.shape}")
    s = np.linalg.svd(emb - emb.mean(axis=0, keepdims=True), compute_uv=False)
    if s.sum() <= 0:
        return 1.0  # all rows identical
    p = s / s.sum()
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))
