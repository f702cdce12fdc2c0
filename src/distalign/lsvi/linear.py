"""Ridge-regression algebra shared by the linear learners: incremental inverse Gram matrices and
the closed-form width of the confidence ellipsoid."""

from __future__ import annotations

import numpy as np


def sherman_morrison(Linv: np.ndarray, x: np.ndarray) -> None:
    """In place: (Lambda + x x^T)^-1 from Lambda^-1 in O(d^2), so that adding one sample never
    re-factorises the Gram matrix."""
    u = Linv @ x
    Linv -= np.outer(u, u) / (1.0 + x @ u)


def phi_norms(Phi: np.ndarray, Linv: np.ndarray) -> np.ndarray:
    """||phi||_{Lambda^-1} = sqrt(phi^T Lambda^-1 phi) for every row of Phi (n, d)."""
    return np.sqrt(np.maximum(np.einsum("nd,de,ne->n", Phi, Linv, Phi), 0.0))


def ellipsoid_width(Phi: np.ndarray, Linv: np.ndarray, beta: float) -> np.ndarray:
    """Width w^(1)(F^N, s, a) = max_{f, g in C} |f^(1) - g^(1)| = 2 sqrt(beta) ||phi||_{Lambda^-1}.

    C = {f = (W_1^T phi, ..., W_N^T phi) : sum_n ||W_n - W~_n||^2_Lambda <= beta} is the
    confidence region of Lemma 4.5.4 for a linear class, its norm ||f - f~||^2_Z (Table B.2)
    regularised by lambda I. The first component alone is maximised by putting the whole
    budget on W_1 (the other components do not enter f^(1)), and the maximum of u^T phi over
    ||u||_Lambda <= sqrt(beta) is sqrt(beta) ||phi||_{Lambda^-1} (Cauchy-Schwarz in the Lambda
    inner product); f and g take opposite extremes. This is the width bonus b_h^k of Alg. 3
    line 7 (Remark 4.4.1)."""
    return 2.0 * np.sqrt(beta) * phi_norms(Phi, Linv)


def greedy_random_ties(Q: np.ndarray, u: np.ndarray, atol: float = 1e-10) -> np.ndarray:
    """argmax_a Q[..., a] with ties (|Q - max| <= atol, e.g. several actions clipped at H)
    broken uniformly by the pre-drawn uniforms ``u`` (same shape as Q[..., 0]).

    Drawing u once per (h, s) and episode, whatever the learner, makes two learners with the
    same seed and the same Q-values take the same actions."""
    is_max = Q >= Q.max(-1, keepdims=True) - atol
    n = is_max.sum(-1)
    pick = np.minimum((u * n).astype(np.int64), n - 1)
    order = np.cumsum(is_max, -1) - 1  # rank of each maximiser among the maximisers
    return np.argmax(is_max & (order == pick[..., None]), axis=-1)
