"""Preference losses of Chapter 5: identities between CPL, PPL, PPL-d and DPO, exact KLs,
look-ahead weights, the cross-entropy and its gradient direction, and input checks.

Conventions checked (the module docstring's): alpha inside the logit, lam scales the whole
second-segment score, look-ahead boundary "zero" = literal 1/L with w_j = min(j, L) / L.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import entropy

from distalign.errors import UserError
from distalign.preference.losses import (
    bc_loss,
    categorical_kl,
    contrastive_kl,
    cpl_logits,
    dpo_logits,
    gaussian_kl,
    lookahead_weights,
    ppl_deterministic_logits,
    ppl_logits,
    preference_loss,
    sampled_kl,
    sft_loss,
)

DT = torch.float64


def _tabular(seed: int, B: int = 5, T: int = 6, A: int = 4):
    """A softmax policy's per-step log-probs (B, T, A) and taken actions (B, T)."""
    g = torch.Generator().manual_seed(seed)
    logp_all = torch.log_softmax(torch.randn(B, T, A, generator=g, dtype=DT), -1)
    actions = torch.randint(A, (B, T), generator=g)
    return logp_all, actions


def _taken(logp_all: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    return logp_all.gather(-1, actions[..., None]).squeeze(-1)


def _ppl_reference(logp_pos, logp_neg, kl_pos, kl_neg, lam, L, alpha, boundary):
    """App. C.3 PPL(lambda) with explicit loops over t and l (the literal formula)."""
    B, T = logp_pos.shape
    out = []
    for b in range(B):
        s = 0.0
        for t in range(T):
            s += float(logp_pos[b, t]) - lam * float(logp_neg[b, t])
            if L == 0:
                continue
            terms = [
                -float(kl_pos[b, t + l]) + lam * float(kl_neg[b, t + l])
                for l in range(1, L + 1)  # noqa: E741
                if t + l < T
            ]
            if boundary == "zero":
                s += sum(terms) / L
            elif terms:
                s += sum(terms) / len(terms)
        out.append(alpha * s)
    return torch.tensor(out, dtype=DT)


# ----------------------------------------------------------------------------- identities


def test_vectorised_ppl_matches_the_looped_formula():
    g = torch.Generator().manual_seed(0)
    lp, ln, kp, kn = (torch.randn(3, 7, generator=g, dtype=DT) for _ in range(4))
    for L in (0, 1, 2, 3, 6, 10):
        for boundary in ("zero", "mean"):
            for lam, alpha in ((1.0, 1.0), (0.5, 0.1), (2.0, 3.0)):
                got = ppl_logits(lp, ln, kp, kn, lam=lam, L=L, alpha=alpha, boundary=boundary)
                want = _ppl_reference(lp, ln, kp, kn, lam, L, alpha, boundary)
                torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_l0_is_cpl_exactly_whatever_the_kl():
    g = torch.Generator().manual_seed(1)
    lp, ln = (torch.randn(4, 5, generator=g) for _ in range(2))
    kp = torch.full((4, 5), float("inf"))
    kn = torch.full((4, 5), float("nan"))
    for lam, alpha in ((1.0, 1.0), (0.5, 0.1)):
        cpl = cpl_logits(lp, ln, lam=lam, alpha=alpha)
        assert torch.equal(ppl_logits(lp, ln, kp, kn, lam=lam, L=0, alpha=alpha), cpl)
        assert torch.equal(ppl_deterministic_logits(lp, ln, lam=lam, L=0, alpha=alpha), cpl)
    # and the CPL formula itself, alpha inside, lam on the second segment only
    want = 0.1 * (lp.sum(1) - 0.5 * ln.sum(1))
    torch.testing.assert_close(cpl_logits(lp, ln, lam=0.5, alpha=0.1), want)


def test_onehot_labels_exact_kl_is_ppl_deterministic():
    """Alg. 4 lines 4-5: pi(.|s_t) <- delta_{a_t}; exact KL(delta_a || pi_psi) = -log pi_psi(a)."""
    logp_pos_all, a_pos = _tabular(2)
    logp_neg_all, a_neg = _tabular(3)
    A = logp_pos_all.shape[-1]
    onehot_pos = torch.nn.functional.one_hot(a_pos, A).to(DT)
    onehot_neg = torch.nn.functional.one_hot(a_neg, A).to(DT)
    kl_pos = categorical_kl(onehot_pos, logp_pos_all)
    kl_neg = categorical_kl(onehot_neg, logp_neg_all)
    lp, ln = _taken(logp_pos_all, a_pos), _taken(logp_neg_all, a_neg)
    torch.testing.assert_close(kl_pos, -lp, rtol=0, atol=1e-14)
    for L in (1, 2, 5, 9):
        for boundary in ("zero", "mean"):
            kw = dict(lam=0.7, L=L, alpha=0.3, boundary=boundary)
            torch.testing.assert_close(
                ppl_logits(lp, ln, kl_pos, kl_neg, **kw),
                ppl_deterministic_logits(lp, ln, **kw),
                rtol=1e-13,
                atol=1e-13,
            )
    # App. C.3 PPL-d (lam = 1): sum_t [log pi+/pi- + (1/L) sum_l log pi+_{t+l}/pi-_{t+l}]
    w = torch.clamp(torch.arange(lp.shape[1]), max=2).to(DT) / 2
    want = (lp - ln).sum(1) + ((lp - ln) * w).sum(1)
    torch.testing.assert_close(ppl_deterministic_logits(lp, ln, L=2), want)


def test_reference_labels_with_sampled_kl_give_lookahead_weighted_dpo():
    """§5.2.3 end: pi^+ = pi^- = pi_ref recovers DPO -- with the text's sampled KL, and only up
    to the look-ahead weights w_j: PPL - CPL = alpha sum_j w_j [(lp - ref_p) - lam (ln - ref_n)].
    With the exact KL the identity fails."""
    logp_pos_all, a_pos = _tabular(4, T=8)
    logp_neg_all, a_neg = _tabular(5, T=8)
    ref_pos_all, _ = _tabular(6, T=8)
    ref_neg_all, _ = _tabular(7, T=8)
    lp, ln = _taken(logp_pos_all, a_pos), _taken(logp_neg_all, a_neg)
    rp, rn = _taken(ref_pos_all, a_pos), _taken(ref_neg_all, a_neg)
    kp, kn = sampled_kl(rp, lp), sampled_kl(rn, ln)
    T = lp.shape[1]
    for L in (1, 3, 12):
        for boundary in ("zero", "mean"):
            for lam, alpha in ((1.0, 1.0), (0.5, 0.1)):
                w = lookahead_weights(T, L, boundary, dtype=DT)
                diff = ppl_logits(lp, ln, kp, kn, lam, L, alpha, boundary) - cpl_logits(
                    lp, ln, lam, alpha
                )
                want = alpha * (w * ((lp - rp) - lam * (ln - rn))).sum(1)
                torch.testing.assert_close(diff, want, rtol=1e-12, atol=1e-12)
    # L = 1, boundary zero, lam = 1: exactly DPO (beta = alpha) over steps 1..T-1
    diff = ppl_logits(lp, ln, kp, kn, L=1, alpha=0.2) - cpl_logits(lp, ln, alpha=0.2)
    dpo = dpo_logits(lp[:, 1:], ln[:, 1:], rp[:, 1:], rn[:, 1:], beta=0.2)
    torch.testing.assert_close(diff, dpo, rtol=1e-12, atol=1e-12)
    # ... but not DPO over the whole segment (step 0 is never looked ahead to)
    assert not torch.allclose(diff, dpo_logits(lp, ln, rp, rn, beta=0.2))
    # exact categorical KL(pi_ref || pi_psi): the correspondence is the approximation's only
    kp_exact = categorical_kl(ref_pos_all.exp(), logp_pos_all)
    kn_exact = categorical_kl(ref_neg_all.exp(), logp_neg_all)
    assert (kp_exact >= 0).all() and (kn_exact >= 0).all()
    diff_exact = ppl_logits(lp, ln, kp_exact, kn_exact, L=1) - cpl_logits(lp, ln)
    assert (diff_exact - dpo_logits(lp[:, 1:], ln[:, 1:], rp[:, 1:], rn[:, 1:])).abs().max() > 0.1


def test_dpo_formula():
    g = torch.Generator().manual_seed(8)
    lp, ln, rp, rn = (torch.randn(3, 4, generator=g, dtype=DT) for _ in range(4))
    want = 0.5 * ((lp.sum(1) - rp.sum(1)) - (ln.sum(1) - rn.sum(1)))
    torch.testing.assert_close(dpo_logits(lp, ln, rp, rn, beta=0.5), want)
    # pi_psi = pi_ref: no preference either way
    assert torch.equal(dpo_logits(rp, rn, rp, rn), torch.zeros(3, dtype=DT))


def test_swap_symmetry_only_for_lam_one():
    g = torch.Generator().manual_seed(9)
    lp, ln, kp, kn = (torch.randn(4, 5, generator=g, dtype=DT) for _ in range(4))
    a = ppl_logits(lp, ln, kp, kn, lam=1.0, L=2)
    b = ppl_logits(ln, lp, kn, kp, lam=1.0, L=2)
    torch.testing.assert_close(a, -b)
    y = torch.tensor([1.0, 0.0, 0.3, 0.8], dtype=DT)
    torch.testing.assert_close(preference_loss(a, y), preference_loss(b, 1 - y))
    a = ppl_logits(lp, ln, kp, kn, lam=0.5, L=2)
    b = ppl_logits(ln, lp, kn, kp, lam=0.5, L=2)
    assert not torch.allclose(a, -b)


# ----------------------------------------------------------------------------- divergences


def test_categorical_kl_matches_scipy_including_zero_label_mass():
    rng = np.random.default_rng(10)
    p = rng.dirichlet(np.ones(5), size=(3, 4))
    p[0, 0] = [0.0, 0.5, 0.0, 0.5, 0.0]  # 0 log 0 = 0
    q = rng.dirichlet(np.ones(5), size=(3, 4))
    got = categorical_kl(torch.tensor(p), torch.tensor(np.log(q)))
    want = entropy(p, q, axis=-1)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-14)
    # q(a) = 0 where p(a) = 0 is fine, with a finite gradient
    logq = torch.tensor([0.0, -math.inf, -math.inf], dtype=DT, requires_grad=True)
    kl = categorical_kl(torch.tensor([1.0, 0.0, 0.0], dtype=DT), logq)
    kl.backward()
    assert kl.item() == 0.0 and torch.isfinite(logq.grad).all()
    torch.testing.assert_close(logq.grad, torch.tensor([-1.0, 0.0, 0.0], dtype=DT))


def test_gaussian_kl_exact_vs_monte_carlo_and_torch():
    g = torch.Generator().manual_seed(11)
    D = 3
    mp, mq = torch.randn(D, generator=g, dtype=DT), torch.randn(D, generator=g, dtype=DT)
    sp = 0.3 * torch.randn(D, generator=g, dtype=DT)
    sq = 0.3 * torch.randn(D, generator=g, dtype=DT)
    exact = gaussian_kl(mp, sp, mq, sq)
    assert exact.shape == ()
    P = torch.distributions.Normal(mp, sp.exp())
    Q = torch.distributions.Normal(mq, sq.exp())
    torch.testing.assert_close(exact, torch.distributions.kl_divergence(P, Q).sum())
    # Monte-Carlo with the sampled (one-sample-per-draw) estimator of §5.2.3
    x = P.sample((200_000,))
    est = sampled_kl(P.log_prob(x).sum(-1)[None], Q.log_prob(x).sum(-1)[None])
    se = est.std() / math.sqrt(est.numel())
    assert abs(est.mean() - exact) < 4 * se
    # identical Gaussians: 0; different: positive; fixed shared std: |dmu|^2 / (2 std^2)
    assert gaussian_kl(mp, sp, mp, sp) == 0
    assert gaussian_kl(mp, sp, mp, sp + 0.1) > 0 and gaussian_kl(mp, sp, mq, sp) > 0
    batch = gaussian_kl(mp.expand(2, 4, D), -1.5, mq.expand(2, 4, D), -1.5)
    assert batch.shape == (2, 4)
    torch.testing.assert_close(batch, ((mp - mq) ** 2).sum().expand(2, 4) / (2 * math.exp(-3.0)))


def test_gaussian_policy_gradients_flow_through_ppl():
    torch.manual_seed(12)
    B, T, S, D = 4, 5, 3, 2
    net = torch.nn.Linear(S, D).double()
    log_std = torch.full((D,), -1.0, dtype=DT)
    states = torch.randn(2, B, T, S, dtype=DT)
    actions = torch.randn(2, B, T, D, dtype=DT)
    label_means = torch.randn(2, B, T, D, dtype=DT)
    mean = net(states)
    logp = torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).sum(-1)
    kl = gaussian_kl(label_means, log_std, mean, log_std)
    logits = ppl_logits(logp[0], logp[1], kl[0], kl[1], lam=0.5, L=3, alpha=0.1)
    preference_loss(logits, torch.ones(B, dtype=DT)).backward()
    assert all(torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in net.parameters())


# ----------------------------------------------------------------------------- look-ahead


def test_lookahead_weights_by_hand():
    h = 0.5
    W_zero = torch.tensor(
        [[0, h, h, 0], [0, 0, h, h], [0, 0, 0, h], [0, 0, 0, 0]], dtype=DT
    )  # T = 4, L = 2: row t averages x_{t+1}, x_{t+2}, missing terms 0, divided by 2
    W_mean = torch.tensor(
        [[0, h, h, 0], [0, 0, h, h], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=DT
    )  # row 2 has only x_3: divided by 1
    assert torch.equal(lookahead_weights(4, 2, "zero", per_step=True, dtype=DT), W_zero)
    assert torch.equal(lookahead_weights(4, 2, "mean", per_step=True, dtype=DT), W_mean)
    assert torch.equal(lookahead_weights(4, 2, dtype=DT), torch.tensor([0, h, 1, 1], dtype=DT))
    assert torch.equal(
        lookahead_weights(4, 2, "mean", dtype=DT), torch.tensor([0, h, 1, 1.5], dtype=DT)
    )
    # L > T - 1
    torch.testing.assert_close(
        lookahead_weights(3, 5, dtype=DT), torch.tensor([0, 0.2, 0.4], dtype=DT)
    )
    torch.testing.assert_close(
        lookahead_weights(3, 5, "mean", dtype=DT), torch.tensor([0, 0.5, 1.5], dtype=DT)
    )
    assert torch.equal(lookahead_weights(3, 0), torch.zeros(3))
    assert torch.equal(lookahead_weights(1, 0, per_step=True), torch.zeros(1, 1))


def test_lookahead_column_sums_are_min_j_l_over_l():
    for T in (2, 3, 7, 16):
        for L in (1, 2, 5, 20):
            j = torch.arange(T, dtype=DT)
            closed = torch.clamp(j, max=L) / L
            W = lookahead_weights(T, L, "zero", per_step=True, dtype=DT)
            torch.testing.assert_close(W.sum(0), closed, rtol=0, atol=1e-14)
            torch.testing.assert_close(lookahead_weights(T, L, dtype=DT), closed)
            # "mean": every row that has a term is an average (sums to 1), the last has none
            Wm = lookahead_weights(T, L, "mean", per_step=True, dtype=DT)
            torch.testing.assert_close(Wm.sum(1)[:-1], torch.ones(T - 1, dtype=DT))
            assert Wm[-1].sum() == 0


def test_contrastive_kl_signs():
    kl = torch.ones(1, 4, dtype=DT)
    # pulls towards the first segment's label, away from the second's
    assert contrastive_kl(kl, torch.zeros_like(kl), L=1) == -3.0
    assert contrastive_kl(torch.zeros_like(kl), kl, lam=0.5, L=1) == 1.5


# ----------------------------------------------------------------------------- losses


def test_preference_loss_is_soft_label_cross_entropy():
    x = torch.tensor([-3.0, -0.2, 0.0, 0.7, 5.0], dtype=DT)
    y = torch.tensor([0.0, 0.25, 0.5, 1.0, 0.9], dtype=DT)
    s = torch.sigmoid(x)
    want = -(y * torch.log(s) + (1 - y) * torch.log(1 - s)).mean()
    torch.testing.assert_close(preference_loss(x, y), want)
    torch.testing.assert_close(preference_loss(x, y, scale=0.1), 0.1 * want)
    big = preference_loss(torch.tensor([-1e4, 1e4]), torch.tensor([1.0, 0.0]))
    assert torch.isfinite(big) and big.item() == pytest.approx(1e4)


def test_gradient_raises_the_preferred_segment_likelihood():
    lp = torch.randn(3, 4, dtype=DT, requires_grad=True)
    ln = torch.randn(3, 4, dtype=DT, requires_grad=True)
    preference_loss(cpl_logits(lp, ln, lam=0.5, alpha=0.1), torch.ones(3, dtype=DT)).backward()
    assert (lp.grad < 0).all() and (ln.grad > 0).all()  # descent: lp up, ln down
    # a tabular softmax policy trained on one hard-labelled pair: the first segment's actions
    # (preferred) become likelier, the second's less likely
    S, A, T = 3, 4, 5
    theta = torch.zeros(S, A, dtype=DT, requires_grad=True)
    s = torch.tensor([[0, 1, 2, 0, 1], [0, 1, 2, 0, 1]])
    a = torch.tensor([[1, 2, 3, 1, 2], [0, 0, 0, 0, 0]])
    opt = torch.optim.SGD([theta], lr=0.5)
    for _ in range(20):
        logp = torch.log_softmax(theta, -1)[s, a]
        loss = preference_loss(
            ppl_deterministic_logits(logp[:1], logp[1:], L=2, alpha=0.5), torch.ones(1, dtype=DT)
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    probs = torch.softmax(theta, -1).detach()
    assert (probs[s[0], a[0]] > 1 / A).all() and (probs[s[1], a[1]] < 1 / A).all()
    assert T == s.shape[1]


def test_bc_and_sft():
    logp = torch.tensor([[-1.0, -2.0], [-0.5, -0.5]])
    assert bc_loss(logp).item() == pytest.approx(2.0)
    assert sft_loss(logp[:1]).item() == pytest.approx(3.0)


# ----------------------------------------------------------------------------- bad input


Z = torch.zeros(2, 3)
P = torch.full((2, 3, 4), 0.25)
Q = torch.log(P)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: cpl_logits(Z, torch.zeros(2, 4)), "shape"),
        (lambda: cpl_logits(Z[0], Z[0]), r"\(B, T\)"),
        (lambda: cpl_logits(Z, Z, lam=-0.1), "lam"),
        (lambda: cpl_logits(Z, Z, alpha=0.0), "alpha"),
        (lambda: cpl_logits(Z, Z, alpha=float("nan")), "alpha"),
        (lambda: cpl_logits(Z.numpy(), Z), "torch.Tensor"),
        (lambda: dpo_logits(Z, Z, Z, Z, beta=-1.0), "beta"),
        (lambda: ppl_logits(Z, Z, Z, torch.zeros(2, 2)), "kl_neg"),
        (lambda: ppl_logits(Z, Z, Z, Z, L=-1), "L must be >= 0"),
        (lambda: ppl_logits(Z, Z, Z, Z, L=1.5), "must be an int"),
        (lambda: ppl_logits(Z, Z, Z, Z, boundary="clip"), "boundary"),
        (lambda: ppl_deterministic_logits(Z[:, :1], Z[:, :1], L=1), "at least 2 steps"),
        (lambda: lookahead_weights(0, 0), "T must be"),
        (lambda: preference_loss(Z[0, :2], torch.tensor([0.0, 1.5])), r"\[0, 1\]"),
        (lambda: preference_loss(Z[0, :2], torch.tensor([0.0, float("nan")])), r"\[0, 1\]"),
        (lambda: preference_loss(Z[0], Z[0, :2]), "labels"),
        (lambda: preference_loss(Z, Z), r"\(B,\)"),
        (lambda: preference_loss(Z[0], Z[0], scale=0.0), "scale"),
        (lambda: categorical_kl(P, Q[..., :3]), "same shape"),
        (lambda: categorical_kl(P * 2, Q), "sum to 1"),
        (lambda: categorical_kl(-P, Q), r"\[0, 1\]"),
        (lambda: categorical_kl(P, torch.zeros(2, 3, 4)), "log_softmax"),
        (lambda: gaussian_kl(torch.zeros(3), 0.0, torch.zeros(4), 0.0), "broadcast"),
        (lambda: sampled_kl(Z, Z.T), "shape"),
        (lambda: bc_loss(torch.zeros(2, 3, 1)), r"\(B, T\)"),
    ],
)
def test_bad_input_raises_user_error(call, match):
    with pytest.raises(UserError, match=match):
        call()


def test_discounted_lookahead_weights_are_the_truncated_geometric_sums():
    from distalign.preference.losses import lookahead_weights

    T, L, g = 6, 3, 0.9
    w = lookahead_weights(T, L, discount=g, dtype=torch.float64)
    expected = [sum(g**lag for lag in range(1, min(j, L) + 1)) for j in range(T)]
    assert torch.allclose(w, torch.tensor(expected, dtype=torch.float64))
    with pytest.raises(UserError, match="boundary zero"):
        lookahead_weights(T, L, boundary="mean", discount=g)


# ----------------------------------------------------------------------------- CPL's soft labels


def _cpl_biased_bce_transcribed(adv1, adv2, y_cpl, bias):
    """CPL's ``biased_bce_with_logits`` written out from its formula, element by element, in
    CPL's convention (y = 1 means the *second* segment is preferred):
    loss = y * -log sigma(adv2 - bias adv1) + (1 - y) * -log sigma(adv1 - bias adv2)."""
    out = []
    for a1, a2, y in zip(adv1.tolist(), adv2.tolist(), y_cpl.tolist(), strict=True):
        logit21 = a2 - bias * a1
        logit12 = a1 - bias * a2
        nlp21 = math.log1p(math.exp(-logit21)) if logit21 > -30 else -logit21
        nlp12 = math.log1p(math.exp(-logit12)) if logit12 > -30 else -logit12
        out.append(y * nlp21 + (1 - y) * nlp12)
    return sum(out) / len(out)


def test_soft_labels_with_lambda_use_cpls_biased_cross_entropy():
    g = torch.Generator().manual_seed(13)
    lp, ln = (torch.randn(6, 5, generator=g, dtype=DT) for _ in range(2))
    y = torch.tensor([1.0, 0.9, 0.5, 0.3, 0.0, 0.75], dtype=DT)  # P(first preferred)
    for lam, alpha in ((0.5, 0.1), (0.5, 1.0), (0.2, 2.0)):
        fwd = cpl_logits(lp, ln, lam=lam, alpha=alpha)
        rev = cpl_logits(ln, lp, lam=lam, alpha=alpha)
        got = preference_loss(fwd, y, reverse_logits=rev)
        # CPL's adv_i = alpha sum_t log pi(a_t|s_t); its y is P(second) = 1 - ours
        want = _cpl_biased_bce_transcribed(alpha * lp.sum(1), alpha * ln.sum(1), 1 - y, lam)
        assert got.item() == pytest.approx(want, rel=1e-12, abs=1e-12)
        # ... which is not the plain BCE of sigma(S1 - lam S2) once a label is soft
        assert abs(preference_loss(fwd, y).item() - want) > 1e-3
        # hard labels, preferred first: the two forms are one loss
        ones = torch.ones(6, dtype=DT)
        torch.testing.assert_close(preference_loss(fwd, ones, reverse_logits=rev),
                                   preference_loss(fwd, ones), rtol=1e-13, atol=1e-13)
    # lam = 1: the reverse logit is -logit and the biased form is the plain BCE for every y
    fwd, rev = cpl_logits(lp, ln, alpha=0.3), cpl_logits(ln, lp, alpha=0.3)
    torch.testing.assert_close(preference_loss(fwd, y, reverse_logits=rev),
                               preference_loss(fwd, y), rtol=1e-12, atol=1e-12)
    with pytest.raises(UserError, match="reverse_logits"):
        preference_loss(fwd, y, reverse_logits=rev[:3])


def test_biased_cross_entropy_gradient_keeps_lambda_on_the_less_preferred_side():
    """A tie (y = 0.5) is symmetric in the two segments: each term raises its own preferred
    segment at full weight and lowers the other at weight lam, so both get the same net
    gradient -(1 - lam) / 4 per step. The plain BCE of sigma(S1 - lam S2) sees the tie as
    satisfied at S1 = S2 = 0 and gives no gradient at all."""
    lp = torch.zeros(1, 3, dtype=DT, requires_grad=True)
    ln = torch.zeros(1, 3, dtype=DT, requires_grad=True)
    lam = 0.5
    y = torch.tensor([0.5], dtype=DT)
    preference_loss(cpl_logits(lp, ln, lam=lam), y,
                    reverse_logits=cpl_logits(ln, lp, lam=lam)).backward()
    torch.testing.assert_close(lp.grad, ln.grad)
    torch.testing.assert_close(lp.grad, torch.full((1, 3), -(1 - lam) / 4, dtype=DT))
    lp.grad = None
    preference_loss(cpl_logits(lp, ln, lam=lam), y).backward()
    assert torch.equal(lp.grad, torch.zeros(1, 3, dtype=DT))


# ----------------------------------------------------------------------------- contrast


def test_symmetric_contrast_scales_only_the_likelihood():
    g = torch.Generator().manual_seed(14)
    lp, ln, kp, kn = (torch.randn(4, 7, generator=g, dtype=DT) for _ in range(4))
    for L, boundary in ((1, "zero"), (3, "mean"), (6, "zero")):
        w = lookahead_weights(7, L, boundary, dtype=DT)
        lit = ppl_logits(lp, ln, kp, kn, lam=0.5, L=L, alpha=0.1, boundary=boundary)
        sym = ppl_logits(lp, ln, kp, kn, lam=0.5, L=L, alpha=0.1, boundary=boundary,
                         contrast="symmetric")
        # App. C.3 literally: lam on the whole less-preferred score
        torch.testing.assert_close(lit, 0.1 * ((lp.sum(1) - 0.5 * ln.sum(1))
                                               + (w * (0.5 * kn - kp)).sum(1)))
        # symmetric: the contrast -KL+ + KL- unscaled
        torch.testing.assert_close(sym, 0.1 * ((lp.sum(1) - 0.5 * ln.sum(1))
                                               + (w * (kn - kp)).sum(1)))
        # at lam = 1 the readings coincide
        torch.testing.assert_close(
            ppl_logits(lp, ln, kp, kn, L=L, boundary=boundary),
            ppl_logits(lp, ln, kp, kn, L=L, boundary=boundary, contrast="symmetric"))
    # the same choice for the exact regret model and for PPL-d
    from distalign.preference.losses import regret_logits

    torch.testing.assert_close(regret_logits(lp, ln, kp, kn, lam=0.5, contrast="symmetric"),
                               (lp - kp).sum(1) - 0.5 * ln.sum(1) + kn.sum(1))
    torch.testing.assert_close(regret_logits(lp, ln, kp, kn, lam=0.5),
                               (lp - kp).sum(1) - 0.5 * (ln - kn).sum(1))
    torch.testing.assert_close(
        ppl_deterministic_logits(lp, ln, lam=0.5, L=2, contrast="symmetric"),
        ppl_logits(lp, ln, -lp, -ln, lam=0.5, L=2, contrast="symmetric"))
    with pytest.raises(UserError, match="contrast"):
        ppl_logits(lp, ln, kp, kn, contrast="both")


def test_literal_contrast_nets_a_pull_towards_the_preferred_behaviour():
    """Finding (2) of the contrast note: with both segments' labels equal to one policy q,
    the literal contrast at lam < 1 leaves -(1 - lam) KL(q || pi_psi) in the logit, so its
    gradient pulls pi_psi towards q; the symmetric one leaves no KL term at all."""
    q = torch.tensor([[0.7, 0.2, 0.1]], dtype=DT).expand(4, 3)
    theta = torch.zeros(4, 3, dtype=DT, requires_grad=True)
    logp_all = torch.log_softmax(theta, -1)
    kl = categorical_kl(q, logp_all)[None]  # (1, T = 4)
    zeros = torch.zeros(1, 4, dtype=DT)
    lit = ppl_logits(zeros, zeros, kl, kl, lam=0.5, L=1)
    sym = ppl_logits(zeros, zeros, kl, kl, lam=0.5, L=1, contrast="symmetric")
    assert lit.item() < 0 and sym.item() == pytest.approx(0.0, abs=1e-14)
    (-lit).backward()  # maximising the logit (hard label, first preferred)
    assert (theta.grad[1:, 0] < 0).all()  # descent raises the logit of q's favourite action
