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


def retrieval_errors(query_emb: np.ndarray, query_fut: np.ndarray, kb_emb: np.ndarray, kb_fut: np.ndarray
                     ) -> dict[str, np.ndarray]:
    """Per query, the future ADE (m) of the embedding's nearest kb clip, of a random kb clip (expectation
    over the kb) and of the oracle kb clip.

    Args:
        query_emb: (Nq, m) L2-normalised query embeddings.
        query_fut: (Nq, 6, 2) query futures.
        kb_emb: (Nk, m) L2-normalised kb embeddings.
        kb_fut: (Nk, 6, 2) kb futures.

    Returns:
        {"nearest": (Nq,), "random": (Nq,), "oracle": (Nq,)} in metres, plus "nearest_index": (Nq,) the kb
        row retrieved for each query.
    """
    ade = pairwise_ade(query_fut, kb_fut)  # (Nq, Nk)
    nn_idx = nearest_by_embedding(query_emb, kb_emb)  # (Nq, 1)
    return {
        "nearest": np.take_along_axis(ade, nn_idx, axis=1)[:, 0],
        "random": ade.mean(axis=1),
        "oracle": ade.min(axis=1),
        "nearest_index": nn_idx[:, 0],
    }


def retrieval_quality(query_emb: np.ndarray, query_fut: np.ndarray, kb_emb: np.ndarray, kb_fut: np.ndarray
                      ) -> dict[str, float]:
    """Mean over queries of :func:`retrieval_errors`: {"nearest", "random", "oracle"} in metres."""
    errors = retrieval_errors(query_emb, query_fut, kb_emb, kb_fut)
    return {name: float(errors[name].mean()) for name in ("nearest", "random", "oracle")}


def paired_gain(errors: np.ndarray, baseline: np.ndarray, confidence: float = 0.95) -> dict[str, float]:
    """Relative gain of a method over a baseline measured on the same runs (e.g. one trained encoder per
    seed against that seed's own initialisation), with a Student-t interval over the runs.

    Args:
        errors: (S,) the method's mean error per run (lower is better).
        baseline: (S,) the baseline's mean error on the same runs.
        confidence: two-sided level of the interval.

    Returns:
        n (S), mean_pct (mean over runs of 100 (errors / baseline - 1); negative = better than the baseline),
        ci_low_pct / ci_high_pct (the t interval of that mean), p_value (two-sided one-sample t-test of the
        per-run changes against 0, the test that interval inverts; the interval and p are NaN for a single
        run or identical changes), worst_pct (the largest, i.e. least favourable, per-run value) and wins
        (runs with errors < baseline).

    Raises:
        ValueError: empty or mismatched inputs, or a non-positive baseline.
    """
    from scipy import stats

    errors, baseline = np.asarray(errors, float), np.asarray(baseline, float)
    if errors.ndim != 1 or errors.shape != baseline.shape or len(errors) == 0:
        raise ValueError(f"need two equal-length 1-D arrays, got shapes {errors.shape} and {baseline.shape}")
    if np.any(baseline <= 0):
        raise ValueError("baseline errors must be positive")
    rel = 100.0 * (errors / baseline - 1.0)  # (S,)
    n, mean = len(rel), float(rel.mean())
    half = p_value = float("nan")
    if n > 1 and rel.std() > 0:
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * rel.std(ddof=1) / np.sqrt(n))
        p_value = float(stats.ttest_1samp(rel, 0.0).pvalue)
    return {"n": n, "mean_pct": mean, "ci_low_pct": mean - half, "ci_high_pct": mean + half, "p_value": p_value,
            "worst_pct": float(rel.max()), "wins": int((errors < baseline).sum())}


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
