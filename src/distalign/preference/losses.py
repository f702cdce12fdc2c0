"""Preference losses of Chapter 5 (BC, SFT, CPL(lambda), DPO, PPL(lambda), PPL-d) as pure torch.

Everything here takes per-step log-likelihoods (and per-step KL divergences) that the caller
computed from its policy, so the same functions serve a tabular softmax policy
(``logp = log_softmax(theta)[s, a]``) and a neural Gaussian policy
(``logp = Normal(mu(s), std).log_prob(a).sum(-1)``). Gradients flow through every tensor
argument; nothing is detached or turned into a Python number.

Shapes (as in rlax): B = pairs in the batch, T = segment length, A = discrete actions,
D = action dimension. Segment tensors are (B, T) and a pair's two segments have equal length.

Conventions, one everywhere:

* **Pairs and labels.** A pair is (first, second) with a soft label y = P(first > second).
  Logits are computed with the first segment in the "pos" slot and the second in the "neg"
  slot, and :func:`preference_loss` is the binary cross-entropy of sigma(logit) against y.
  With ``lam != 1`` (CPL's asymmetric regulariser, App. C.3) the model is *not* symmetric
  under swapping the two segments: logit(a, b) != -logit(b, a). Datasets with hard labels
  present the preferred segment first (then y = 1 and the loss is exactly Eq. 5.1). For
  soft labels pass the reverse logit logit(b, a) as well: :func:`preference_loss` then
  uses CPL's own biased cross-entropy, y softplus(-logit(a, b)) + (1 - y) softplus(-logit(b,
  a)), which keeps lam on whichever segment is the less-preferred one of each term (CPL's
  ``biased_bce_with_logits``). For y = 1 the two losses are the same number.
* **Where lam sits in PPL (contrast).** App. C.3 multiplies the whole less-preferred score
  by lam, KL term included (``contrast="literal"``); ``contrast="symmetric"`` puts lam on
  the likelihood term only and keeps the contrastive KL -KL+ + KL- unscaled. The two
  coincide at lam = 1. docs/algorithms/preference-contrast.md writes both out.
* **Temperature alpha sits inside the logit.** Eq. 5.1 prints -alpha E[log sigma(...)], i.e.
  alpha as a mere loss scale. The regret model it comes from (Eq. 5.2-5.3:
  -Reg = alpha (log pi* - D_KL)), the PPL objective of §5.2.1 and CPL's own paper put alpha
  inside the sigmoid, where it changes the solution (Table C.3's alpha = 0.1 only matters
  there). So ``*_logits(alpha=...)`` multiply the logit, and ``preference_loss(scale=...)``
  multiplies the loss for anyone who wants the outside reading (alpha=1, scale=alpha).
* **Look-ahead (§5.2.3, App. C.3).** The sequential KL is replaced by the L-step average
  (1/L) sum_{l=1}^L x_{t+l}, with the segment reused as the rollout. Past the segment end
  nothing is observed; ``boundary="zero"`` counts the missing terms as 0 and still divides
  by L (the literal formula), ``boundary="mean"`` divides by the number of terms present.
  See :func:`lookahead_weights`. L = 0 means no look-ahead term: PPL is CPL.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from distalign.errors import require

BOUNDARIES = ("zero", "mean")
CONTRASTS = ("literal", "symmetric")
_PROB_ATOL = 1e-4  # tolerance on sum_a p(a) = 1 (float32 sums of a few hundred actions)


# --------------------------------------------------------------------------- validation


def _tensor(x: object, name: str) -> torch.Tensor:
    require(isinstance(x, torch.Tensor), f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x  # type: ignore[return-value]


def _segments(name: str, *tensors: torch.Tensor) -> tuple[int, int]:
    """Check that all tensors are (B, T) with one common shape and return (B, T)."""
    names = [n.strip() for n in name.split(",")]
    for n, x in zip(names, tensors, strict=True):
        _tensor(x, n)
        require(x.ndim == 2, f"{n} must have shape (B, T), got {tuple(x.shape)}")
    shape = tensors[0].shape
    for n, x in zip(names[1:], tensors[1:], strict=True):
        require(
            x.shape == shape,
            f"{n} has shape {tuple(x.shape)} but {names[0]} has {tuple(shape)}",
        )
    require(shape[1] >= 1, f"segments need at least one step, got T = {shape[1]}")
    return int(shape[0]), int(shape[1])


def _positive(x: float, name: str) -> None:
    require(isinstance(x, int | float) and not isinstance(x, bool), f"{name} must be a number")
    require(math.isfinite(x) and x > 0, f"{name} must be finite and > 0, got {x}")


def _nonnegative(x: float, name: str) -> None:
    require(isinstance(x, int | float) and not isinstance(x, bool), f"{name} must be a number")
    require(math.isfinite(x) and x >= 0, f"{name} must be finite and >= 0, got {x}")


def _contrast(contrast: str) -> None:
    require(contrast in CONTRASTS, f"contrast must be one of {CONTRASTS}, got {contrast!r}")


def _kl_weight(lam: float, contrast: str) -> float:
    """The weight of the less-preferred KL term: lam read literally (App. C.3), 1 otherwise."""
    _contrast(contrast)
    return lam if contrast == "literal" else 1.0


def _horizon(L: int) -> None:
    require(
        isinstance(L, int) and not isinstance(L, bool),
        f"the look-ahead L must be an int, got {type(L).__name__}",
    )
    require(L >= 0, f"the look-ahead L must be >= 0, got {L}")


# --------------------------------------------------------------------------- divergences


def categorical_kl(label_probs: torch.Tensor, model_logp: torch.Tensor) -> torch.Tensor:
    """Exact KL(pi_label(.|s) || pi_psi(.|s)) = sum_a p(a) (log p(a) - log q(a)).

    The per-step D_KL(pi^+(.|s_{t+l}) || pi_psi(.|s_{t+l})) of App. C.3 PPL(lambda) for a
    discrete action space. 0 log 0 = 0 and actions with p(a) = 0 contribute nothing even when
    q(a) = 0, so deterministic labels are allowed: a one-hot p at a gives -log q(a) (the
    pseudo-label delta_{a_t} of Alg. 4 lines 4-5). Both branches are kept finite so that the
    gradient w.r.t. ``model_logp`` (and ``label_probs``) has no NaN.

    Args:
        label_probs: (..., A) probabilities of the labelling (behaviour) policy.
        model_logp: (..., A) normalised log-probabilities of the learned policy pi_psi.

    Returns:
        (...) the divergence per state.
    """
    _tensor(label_probs, "label_probs")
    _tensor(model_logp, "model_logp")
    require(
        label_probs.shape == model_logp.shape and label_probs.ndim >= 1,
        f"label_probs {tuple(label_probs.shape)} and model_logp {tuple(model_logp.shape)} "
        "must have the same shape (..., A)",
    )
    with torch.no_grad():
        p = label_probs.detach()
        require(bool(((p >= 0) & (p <= 1)).all()), "label_probs must lie in [0, 1]")
        require(
            bool(((p.sum(-1) - 1).abs() <= _PROB_ATOL).all()),
            "label_probs must sum to 1 over the last (action) axis",
        )
        lse = torch.logsumexp(model_logp.detach(), dim=-1)
        require(
            bool((lse.abs() <= 1e-3).all()),
            "model_logp must be normalised log-probabilities (log_softmax), not raw logits",
        )
    support = label_probs > 0
    p_safe = torch.where(support, label_probs, torch.ones_like(label_probs))
    q_safe = torch.where(support, model_logp, torch.zeros_like(model_logp))
    terms = torch.where(support, p_safe * (torch.log(p_safe) - q_safe), torch.zeros_like(p_safe))
    return terms.sum(-1)


def gaussian_kl(
    mean_p: torch.Tensor,
    log_std_p: torch.Tensor | float,
    mean_q: torch.Tensor,
    log_std_q: torch.Tensor | float,
) -> torch.Tensor:
    """Exact KL(N(mean_p, diag std_p^2) || N(mean_q, diag std_q^2)), summed over the action axis.

    The per-step D_KL(pi^+(.|s) || pi_psi(.|s)) of App. C.3 for the diagonal Gaussian policies
    of Tables C.1-C.2. Per dimension it is
    log std_q - log std_p + (std_p^2 + (mean_p - mean_q)^2) / (2 std_q^2) - 1/2,
    i.e. the cross-entropy minus the label's entropy (the entropy terms are included, so the
    KL is 0 for identical Gaussians and the value is a true divergence, not only a gradient
    surrogate). With the fixed, shared log std of Table C.1 it is |mean_p - mean_q|^2 / 2 std^2.

    Args:
        mean_p, mean_q: (..., D) means of the label and the learned policy.
        log_std_p, log_std_q: log standard deviations broadcastable to (..., D) (a float or a
            (D,) tensor for a state-independent std).

    Returns:
        (...) the divergence per state.
    """
    _tensor(mean_p, "mean_p")
    _tensor(mean_q, "mean_q")
    ref = mean_q
    log_std_p = torch.as_tensor(log_std_p, dtype=ref.dtype, device=ref.device)
    log_std_q = torch.as_tensor(log_std_q, dtype=ref.dtype, device=ref.device)
    try:
        shape = torch.broadcast_shapes(mean_p.shape, log_std_p.shape, mean_q.shape, log_std_q.shape)
    except RuntimeError:
        shape = None
    require(
        shape is not None,
        f"gaussian_kl: shapes mean_p {tuple(mean_p.shape)}, log_std_p {tuple(log_std_p.shape)}, "
        f"mean_q {tuple(mean_q.shape)}, log_std_q {tuple(log_std_q.shape)} do not broadcast",
    )
    require(len(shape) >= 1, "gaussian_kl needs an action axis (..., D)")  # type: ignore[arg-type]
    var_ratio = torch.exp(2 * (log_std_p - log_std_q))
    mahal = (mean_p - mean_q) ** 2 * torch.exp(-2 * log_std_q)
    per_dim = log_std_q - log_std_p + 0.5 * (var_ratio + mahal) - 0.5
    return per_dim.expand(shape).sum(-1)


def sampled_kl(label_logp_taken: torch.Tensor, model_logp_taken: torch.Tensor) -> torch.Tensor:
    """One-sample estimate log pi_label(a_t|s_t) - log pi_psi(a_t|s_t) at the taken action.

    This is the approximation printed in §5.2.3 ("Contrastive KL Regularization"): with the
    segment reused as a rollout of its behaviour policy, a_t ~ pi_label(.|s_t), so the log
    ratio is an unbiased (but not non-negative) estimate of KL(pi_label || pi_psi) at s_t. It
    needs only log-likelihoods of the taken actions, hence works for any policy class; for a
    deterministic label (log pi_label = 0) it equals the exact KL -log pi_psi(a_t|s_t).

    Args:
        label_logp_taken: (B, T) log pi_label(a_t|s_t).
        model_logp_taken: (B, T) log pi_psi(a_t|s_t).

    Returns:
        (B, T) the per-step estimate, to pass as ``kl_pos`` / ``kl_neg`` of :func:`ppl_logits`.
    """
    _segments("label_logp_taken, model_logp_taken", label_logp_taken, model_logp_taken)
    return label_logp_taken - model_logp_taken


# --------------------------------------------------------------------------- look-ahead


def lookahead_weights(
    T: int,
    L: int,
    boundary: str = "zero",
    *,
    per_step: bool = False,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    discount: float | None = None,
) -> torch.Tensor:
    """Weights of the L-step look-ahead average (1/L) sum_{l=1}^L x_{t+l} (§5.2.3, App. C.3).

    With ``discount = gamma`` the weights are gamma^l instead of 1/L: the truncated discounted
    sum sum_{l=1}^L gamma^l x_{t+l} that Thm 5.2.4's sequential KL actually is (not in the
    text, which normalises by 1/L; an option to test that normalisation). Only with
    ``boundary="zero"``.

    The sequential KL of Thm 5.2.4 is an infinite discounted sum along a rollout from
    (s_t, a_t); §5.2.3 truncates it to L undiscounted steps, divides by L and reuses the
    segment as the rollout. Steps t + l > T - 1 lie beyond the segment and are unobserved:

    * ``"zero"`` (default): missing terms count 0 and the average still divides by L, the
      literal 1/L of the text. W[t, j] = 1/L for t < j <= min(t + L, T - 1).
    * ``"mean"``: divide by the number of terms present, n_t = min(L, T - 1 - t);
      W[t, j] = 1/n_t for t < j <= t + n_t, and the last step (n_t = 0) gets no term.

    Because the logit sums over t, only the column sums w_j = sum_t W[t, j] matter:
    sum_t (1/L) sum_l x_{t+l} = sum_j w_j x_j. For ``"zero"``, w_j = min(j, L) / L: the first
    step is never looked ahead to (w_0 = 0), steps j >= L get full weight 1, and L > T - 1 is
    allowed (then w_j = j / L). For ``"mean"`` late steps are up-weighted instead (e.g. T = 4,
    L = 2 gives w = (0, 1/2, 1, 3/2)). L = 0 gives all zeros (no look-ahead term).

    Args:
        T: segment length (>= 1; >= 2 when L >= 1, otherwise there is nothing to look ahead to).
        L: look-ahead horizon (>= 0).
        boundary: ``"zero"`` or ``"mean"``.
        per_step: return the (T, T) matrix W[t, j] instead of its (T,) column sums.

    Returns:
        (T,) column sums w_j, or (T, T) W with W[t, j] the weight of x_j in step t's average.
    """
    require(
        isinstance(T, int) and not isinstance(T, bool) and T >= 1,
        f"the segment length T must be an int >= 1, got {T!r}",
    )
    _horizon(L)
    require(boundary in BOUNDARIES, f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    require(
        L == 0 or T >= 2,
        f"a look-ahead L = {L} needs segments of at least 2 steps, got T = {T}",
    )
    dtype = dtype or torch.get_default_dtype()
    if L == 0:
        return torch.zeros((T, T) if per_step else (T,), dtype=dtype, device=device)
    j = torch.arange(T, device=device)
    if discount is not None:
        require(0.0 < discount <= 1.0, f"discount must be in (0, 1], got {discount}")
        require(boundary == "zero", "a discounted look-ahead is only defined with boundary zero")
        lag = j[None, :] - j[:, None]
        W = torch.where((lag >= 1) & (lag <= L), torch.tensor(float(discount), dtype=dtype,
                                                              device=device) ** lag.to(dtype),
                        torch.zeros((), dtype=dtype, device=device))
        return W if per_step else W.sum(0)
    if not per_step and boundary == "zero":
        return torch.clamp(j, max=L).to(dtype) / L  # closed form, exact
    t = j[:, None]
    lag = j[None, :] - t
    n = torch.full_like(t, L) if boundary == "zero" else torch.clamp(T - 1 - t, max=L)
    mask = (lag >= 1) & (lag <= n)
    W = mask.to(dtype) / torch.clamp(n, min=1).to(dtype)
    return W if per_step else W.sum(0)


def contrastive_kl(
    kl_pos: torch.Tensor,
    kl_neg: torch.Tensor,
    lam: float = 1.0,
    L: int = 1,
    boundary: str = "zero",
    discount: float | None = None,
    contrast: str = "literal",
) -> torch.Tensor:
    """Contrastive KL regularisation R summed over the segment (§5.2.3, App. C.3 PPL(lambda)).

    sum_t (1/L) sum_{l=1}^L ( -kl_pos[t+l] + c * kl_neg[t+l] ) = sum_j w_j (-kl_pos_j +
    c kl_neg_j) with w from :func:`lookahead_weights`, so there is no loop over t; c = lam
    for ``contrast="literal"`` (App. C.3's PPL(lambda)) and c = 1 for ``"symmetric"``. It
    pulls pi_psi towards the preferred segment's behaviour policy and away from the other
    one's; with c = lam < 1 the pull wins by (1 - lam) KL(pi+ || pi_psi).
    Not multiplied by alpha (:func:`ppl_logits` does that).

    Args:
        kl_pos, kl_neg: (B, T) per-step KL(pi_label(.|s_t) || pi_psi(.|s_t)) (exact, from
            :func:`categorical_kl` / :func:`gaussian_kl`, or :func:`sampled_kl`).

    Returns:
        (B,) the regulariser per pair (0 when L = 0).
    """
    _B, T = _segments("kl_pos, kl_neg", kl_pos, kl_neg)
    _nonnegative(lam, "lam")
    c = _kl_weight(lam, contrast)
    w = lookahead_weights(T, L, boundary, dtype=kl_pos.dtype, device=kl_pos.device,
                          discount=discount)
    return ((c * kl_neg - kl_pos) * w).sum(-1)


# --------------------------------------------------------------------------- logits


def cpl_logits(
    logp_pos: torch.Tensor, logp_neg: torch.Tensor, lam: float = 1.0, alpha: float = 1.0
) -> torch.Tensor:
    """CPL(lambda) logit alpha * (sum_t log pi(a_t^+|s_t^+) - lam sum_t log pi(a_t^-|s_t^-)).

    Eq. 5.1 / App. C.3 CPL(lambda): the optimal advantage alpha log pi*(a|s) as score, with the
    asymmetric regulariser lam scaling only the less-preferred segment (lam < 1 lowers the
    gradient weight on its actions; lam = 1 is plain CPL). alpha is inside the logit (module
    docstring).

    Args:
        logp_pos, logp_neg: (B, T) log pi_psi of the taken actions of the first and second
            segment.

    Returns:
        (B,) logits of P(first > second).
    """
    _segments("logp_pos, logp_neg", logp_pos, logp_neg)
    _nonnegative(lam, "lam")
    _positive(alpha, "alpha")
    return alpha * (logp_pos.sum(-1) - lam * logp_neg.sum(-1))


def dpo_logits(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    ref_logp_pos: torch.Tensor,
    ref_logp_neg: torch.Tensor,
    beta: float = 1.0,
) -> torch.Tensor:
    """Sequential DPO logit beta * (sum_t log pi/pi_ref (pos) - sum_t log pi/pi_ref (neg)).

    Table 5.1 DPO (score log pi_psi / pi_ref) summed over steps, i.e. Eq. 5.4 with the shaping
    potential beta(s) = 0 (the standard choice the text names). ``beta`` here is DPO's inverse
    temperature, not the potential beta(s) of Eq. 5.4.

    Args:
        logp_pos, logp_neg: (B, T) log pi_psi of the taken actions.
        ref_logp_pos, ref_logp_neg: (B, T) log pi_ref of the same actions.

    Returns:
        (B,) logits of P(first > second).
    """
    _segments(
        "logp_pos, logp_neg, ref_logp_pos, ref_logp_neg",
        logp_pos,
        logp_neg,
        ref_logp_pos,
        ref_logp_neg,
    )
    _positive(beta, "beta")
    return beta * ((logp_pos - ref_logp_pos).sum(-1) - (logp_neg - ref_logp_neg).sum(-1))


def ppl_logits(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    kl_pos: torch.Tensor,
    kl_neg: torch.Tensor,
    lam: float = 1.0,
    L: int = 1,
    alpha: float = 1.0,
    boundary: str = "zero",
    discount: float | None = None,
    contrast: str = "literal",
) -> torch.Tensor:
    """PPL(lambda) logit (App. C.3; the negative-regret model of Eq. 5.3 and §5.2.3).

    alpha * [ sum_t (logp_pos_t - lam logp_neg_t)
              + sum_t (1/L) sum_{l=1}^L (-kl_pos_{t+l} + c kl_neg_{t+l}) ],

    c = lam (``contrast="literal"``) or 1 (``"symmetric"``),

    where kl_*[b, t] = KL(pi_label(.|s_t) || pi_psi(.|s_t)) for the segment's policy label.
    Eq. 5.3 writes -Reg = alpha (log pi* - D_KL-bar): the likelihood term is CPL's and the
    sequential KL (Thm 5.2.4) is approximated by the L-step look-ahead of
    :func:`lookahead_weights` (gamma = 1, as in Table C.3). With the literal contrast lam
    scales the whole less-preferred score (likelihood and KL alike), as App. C.3 prints it;
    the symmetric contrast scales only the likelihood, CPL's regulariser, and leaves the
    regret's KL part as Eq. 5.3 has it. L = 0 returns
    :func:`cpl_logits` exactly (the kl tensors are shape-checked but not used).

    Args:
        logp_pos, logp_neg: (B, T) log pi_psi of the taken actions.
        kl_pos, kl_neg: (B, T) per-step KL of each segment's label policy from pi_psi.
        L: look-ahead horizon; ``boundary`` as in :func:`lookahead_weights`.

    Returns:
        (B,) logits of P(first > second).
    """
    _segments("logp_pos, logp_neg, kl_pos, kl_neg", logp_pos, logp_neg, kl_pos, kl_neg)
    _horizon(L)
    _contrast(contrast)
    require(boundary in BOUNDARIES, f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    cpl = cpl_logits(logp_pos, logp_neg, lam=lam, alpha=alpha)
    if L == 0:
        return cpl
    return cpl + alpha * contrastive_kl(kl_pos, kl_neg, lam=lam, L=L, boundary=boundary,
                                        discount=discount, contrast=contrast)


def regret_logits(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    seqkl_pos: torch.Tensor,
    seqkl_neg: torch.Tensor,
    lam: float = 1.0,
    alpha: float = 1.0,
    contrast: str = "literal",
) -> torch.Tensor:
    """The exact regret-based logit of §5.2.2 / Eq. 5.3 with pi_psi in the place of pi*:

    alpha * sum_t [(logp_pos_t - D-bar_pos_t) - lam logp_neg_t + c D-bar_neg_t],

    with c = lam (``contrast="literal"``: lam times the whole less-preferred regret, App. C.3)
    or c = 1 (``"symmetric"``: lam on the likelihood part only),

    where D-bar_*[b, t] = D-bar(pi_label || pi_psi; s_t, a_t) is the *sequential* forward KL
    of Thm 5.2.4 (discounted, over the label policy's own rollouts, not truncated to the
    segment). It needs the dynamics, so only an exact testbed can compute it; it is the model
    the practical look-ahead of :func:`ppl_logits` approximates, and under regret labels it is
    correctly specified (its maximiser is pi*).

    Args:
        logp_pos, logp_neg: (B, T) log pi_psi of the taken actions.
        seqkl_pos, seqkl_neg: (B, T) D-bar at each step of each segment.
    Returns:
        (B,) logits of P(first > second).
    """
    _segments("logp_pos, logp_neg, seqkl_pos, seqkl_neg", logp_pos, logp_neg, seqkl_pos,
              seqkl_neg)
    _nonnegative(lam, "lam")
    _positive(alpha, "alpha")
    c = _kl_weight(lam, contrast)
    return alpha * ((logp_pos - seqkl_pos).sum(-1) - lam * logp_neg.sum(-1)
                    + c * seqkl_neg.sum(-1))


def ppl_deterministic_logits(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    lam: float = 1.0,
    L: int = 1,
    alpha: float = 1.0,
    boundary: str = "zero",
    contrast: str = "literal",
) -> torch.Tensor:
    """PPL-d logit: PPL with deterministic pseudo-labels delta_{a_t} (Alg. 4 lines 4-5).

    When the behaviour policy is unknown each segment is labelled by the deterministic policy
    that took its actions; KL(delta_a || pi_psi) = -log pi_psi(a|s), so this is
    :func:`ppl_logits` with kl = -logp (App. C.3 PPL-d, which prints lam = 1). For continuous
    actions -log of the density is the limit of KL(N(a, eps^2) || pi_psi) up to an additive
    constant that does not depend on psi (and cancels between the segments when lam = 1).

    Args:
        logp_pos, logp_neg: (B, T) log pi_psi of the taken actions.

    Returns:
        (B,) logits of P(first > second).
    """
    _segments("logp_pos, logp_neg", logp_pos, logp_neg)
    return ppl_logits(
        logp_pos, logp_neg, -logp_pos, -logp_neg, lam=lam, L=L, alpha=alpha, boundary=boundary,
        contrast=contrast,
    )


# --------------------------------------------------------------------------- losses


def preference_loss(
    logits: torch.Tensor, labels: torch.Tensor, scale: float = 1.0,
    reverse_logits: torch.Tensor | None = None,
) -> torch.Tensor:
    """The Bradley-Terry cross-entropy of §5.1.1 with soft labels y = P(first > second).

    Without ``reverse_logits``: scale * mean_b BCE(sigma(logit_b), y_b)
    = -scale * mean [y log s + (1 - y) log(1 - s)]; a hard y = 1 with the preferred segment
    first gives Eq. 5.1 / L_PPL. Computed with ``binary_cross_entropy_with_logits``, stable
    for large |logit|. ``scale`` multiplies the loss: the "alpha outside the log-sigmoid"
    reading of Eq. 5.1 is alpha = 1 in the logits and scale = alpha here.

    With ``reverse_logits`` (the same model's logit with the two segments swapped,
    S(second) - lam S(first)): CPL's biased cross-entropy (Eq. 5.1 as CPL's
    ``biased_bce_with_logits`` implements it for soft labels),

        scale * mean [ y softplus(-logit) + (1 - y) softplus(-reverse_logit) ],

    so each term puts the asymmetric lam on its own less-preferred segment. With lam != 1 the
    plain form, BCE(sigma(S1 - lam S2), y), keeps lam on the second segment even in the
    (1 - y) term where that segment is the preferred one: for soft labels it is not CPL's
    loss. The two forms are the same number when y = 1 (hard labels, preferred first) and,
    for every y, when lam = 1 (then reverse_logit = -logit).

    Args:
        logits: (B,) from :func:`cpl_logits`, :func:`ppl_logits`, ... (first in the pos slot).
        labels: (B,) in [0, 1].
        reverse_logits: optional (B,) the same logits with first and second swapped.

    Returns:
        () the mean loss over pairs.
    """
    _tensor(logits, "logits")
    _tensor(labels, "labels")
    require(logits.ndim == 1, f"logits must have shape (B,), got {tuple(logits.shape)}")
    require(
        labels.shape == logits.shape,
        f"labels {tuple(labels.shape)} and logits {tuple(logits.shape)} must both be (B,)",
    )
    require(logits.shape[0] >= 1, "preference_loss needs at least one pair")
    _positive(scale, "scale")
    y = labels.to(dtype=logits.dtype, device=logits.device)
    with torch.no_grad():
        require(bool(((y >= 0) & (y <= 1)).all()), "labels must lie in [0, 1]")
    if reverse_logits is None:
        return scale * F.binary_cross_entropy_with_logits(logits, y)
    _tensor(reverse_logits, "reverse_logits")
    require(reverse_logits.shape == logits.shape,
            f"reverse_logits {tuple(reverse_logits.shape)} and logits "
            f"{tuple(logits.shape)} must both be (B,)")
    ones = torch.ones_like(logits)
    fwd = F.binary_cross_entropy_with_logits(logits, ones, reduction="none")
    rev = F.binary_cross_entropy_with_logits(reverse_logits, ones, reduction="none")
    return scale * (y * fwd + (1 - y) * rev).mean()


def bc_loss(logp: torch.Tensor) -> torch.Tensor:
    """Behaviour cloning -mean_segments sum_t log pi_psi(a_t|s_t) (App. C.3 BC).

    The pre-training stage of RLHF: maximise the likelihood of every segment, whatever its
    preference.

    Args:
        logp: (B, T) log pi_psi of the taken actions (e.g. both segments of every pair stacked).

    Returns:
        () the loss.
    """
    _segments("logp", logp)
    return -logp.sum(-1).mean()


def sft_loss(logp_pos: torch.Tensor) -> torch.Tensor:
    """Supervised fine-tuning -mean_pairs sum_t log pi_psi(a_t^+|s_t^+) (App. C.3 SFT).

    BC restricted to the preferred segments; the less-preferred ones are ignored.

    Args:
        logp_pos: (B, T) log pi_psi of the preferred segments' actions.

    Returns:
        () the loss.
    """
    _segments("logp_pos", logp_pos)
    return -logp_pos.sum(-1).mean()
