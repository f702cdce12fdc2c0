"""Batched torsos and heads: shapes, exact run independence, the papers' architectures, IQN's
Eq. 4, input scaling, initialisation, and that BatchedQuantileMLP is unchanged.

The references below are written out independently of ``networks.py``: plain ``nn.Conv2d`` /
``nn.Linear`` stacks with one run's weights copied in (Mnih et al. 2015; Young & Tian 2019),
Eq. 4 of Dabney et al. (2018) as an explicit sum per tau in float64, and the original
BatchedQuantileMLP initialisation and forward pass.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from distalign.distributional.networks import (
    HEADS,
    TORSOS,
    BatchedMinAtarCNN,
    BatchedMLPTorso,
    BatchedNatureCNN,
    BatchedQuantileMLP,
    BatchedQuantileNet,
    build_network,
    torso_for,
)
from distalign.errors import UserError

A, N, M, K = 3, 5, 4, 2
HIDDEN = (16, 8)
SHAPES = {"mlp": (7,), "nature": (4, 84, 84), "minatar": (6, 10, 10)}
COMBOS = [(t, h) for t in TORSOS for h in HEADS]


def _net(torso, head, seeds, **kw):
    return build_network(torso, head, SHAPES[torso], A, N, HIDDEN, list(seeds), "cpu", **kw)


def _inputs(torso, r, k=K, m=M, seed=0):
    """Observations (R, k, *shape) of the torso's natural dtype and levels taus (R, k, m)."""
    g = torch.Generator().manual_seed(seed)
    shape = (r, k, *SHAPES[torso])
    if torso == "nature":
        x = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    elif torso == "minatar":
        x = torch.randint(0, 2, shape, generator=g).float()
    else:
        x = torch.randn(shape, generator=g)
    return x, torch.rand(r, k, m, generator=g)


def _call(net, x, taus):
    return net(x, taus) if net.takes_taus else net(x)


def _loss(y):
    # Weighs every output of a run differently (the same weights in every run), so a mixed-up
    # element shows in the grads, and the runs' losses simply add up.
    w = torch.linspace(-1.0, 2.0, y[0].numel()).view_as(y[0])
    return (w * y + 0.1 * y.square()).sum()


# ---------------------------------------------------------------------------------------------
# shapes and the call convention
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("torso", "head"), COMBOS)
def test_output_shapes(torso, head):
    net = _net(torso, head, [0, 1])
    x, taus = _inputs(torso, 2)
    y = _call(net, x, taus)
    assert net.takes_taus == (head == "iqn")
    assert y.dtype == torch.float32
    assert y.shape == ((2, K, A, M) if head == "iqn" else (2, K, A, N))
    if head == "iqn":  # M is chosen per call
        assert net(x, taus[..., :1]).shape == (2, K, A, 1)
    assert all(p.shape[0] == 2 for p in net.parameters())  # every parameter has the run axis


def test_torso_feature_sizes():
    nature = BatchedNatureCNN([0])
    minatar = BatchedMinAtarCNN(6, [0])
    assert (nature.encode_dim, nature.out_features) == (3136, 512)  # 64 x 7 x 7 -> fc 512
    assert (minatar.encode_dim, minatar.out_features) == (1024, 128)  # 16 x 8 x 8 -> fc 128
    x, _ = _inputs("nature", 1)
    assert nature(x).shape == (1, K, 512)
    mlp = BatchedMLPTorso(7, (), [0])
    assert (mlp.encode_dim, mlp.out_features) == (7, 7)  # no hidden layer: the identity
    mlp = BatchedMLPTorso(7, HIDDEN, [0])
    assert (mlp.encode_dim, mlp.out_features) == (HIDDEN[-1], HIDDEN[-1])


def test_mlp_input_is_flattened():
    net = build_network("mlp", "iqn", (2, 3), A, N, HIDDEN, [0, 1])
    x = torch.randn(2, K, 2, 3)
    taus = torch.rand(2, K, M)
    assert torch.equal(net(x, taus), net(x.reshape(2, K, 6), taus))
    qnet = build_network("mlp", "quantile", (2, 3), A, N, HIDDEN, [0, 1])
    assert torch.equal(qnet(x), qnet(x.reshape(2, K, 6)))


# ---------------------------------------------------------------------------------------------
# batched runs are independent (exactly) and match single runs (to float rounding)
# ---------------------------------------------------------------------------------------------


def _assert_float_close(got, want, what):
    """float32 results of a batch of R runs against an R = 1 network: the same per-run
    arithmetic, but baddbmm/conv over other shapes may take another kernel or thread split
    (oneDNN and MKL choose by CPU ISA and shape), so only reassociation-level agreement is
    promised. 1e-5 of the tensor's scale covers that (seen up to 3e-7 with AVX-512, AVX2 and
    2 threads); a run reading another run's weights or inputs would be off by O(1)."""
    scale = max(float(want.detach().abs().max()), 1e-30)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * scale, msg=what)


@pytest.mark.parametrize(("torso", "head"), COMBOS)
def test_run_r_equals_a_single_run(torso, head):
    seeds = [11, 12, 13]
    batched = _net(torso, head, seeds)
    x, taus = _inputs(torso, 3)
    y = _call(batched, x, taus)
    _loss(y).backward()
    for r, seed in enumerate(seeds):
        single = _net(torso, head, [seed])
        y1 = _call(single, x[r:r + 1], taus[r:r + 1])
        # per-run losses add up, so run r's gradient is that of its own loss alone
        _loss(y1).backward()
        _assert_float_close(y[r:r + 1], y1, lambda m, r=r: f"output of run {r}: {m}")
        for (name, pb), ps in zip(batched.named_parameters(), single.parameters(), strict=True):
            # the initial weights are one generator stream per seed, copied: exact
            assert torch.equal(pb[r:r + 1], ps), name
            _assert_float_close(pb.grad[r:r + 1], ps.grad,
                                lambda m, r=r, name=name: f"grad {name} of run {r}: {m}")


@pytest.mark.parametrize(("torso", "head"), COMBOS)
def test_runs_in_a_batch_do_not_mix_exactly(torso, head):
    """Run independence, bit for bit: new inputs, levels and weights for runs 1 and 2 leave
    run 0's outputs and gradients unchanged. Exact because both passes run the same ops on
    the same shapes (only values differ), so every kernel choice is the same."""
    def outputs_and_grads(x, taus, shift):
        net = _net(torso, head, [11, 12, 13])
        with torch.no_grad():
            for p in net.parameters():
                p[1:].add_(shift * (torch.rand(p[1:].shape, generator=g) - 0.5))
        y = _call(net, x, taus)
        _loss(y).backward()
        return y, [(name, p.grad) for name, p in net.named_parameters()]

    g = torch.Generator().manual_seed(7)
    x, taus = _inputs(torso, 3)
    y, grads = outputs_and_grads(x, taus, 0.0)
    x2, taus2 = _inputs(torso, 3, seed=1)
    x2[0], taus2[0] = x[0], taus[0]
    y2, grads2 = outputs_and_grads(x2, taus2, 0.05)
    assert torch.equal(y2[0], y[0])
    assert not torch.equal(y2[1], y[1])  # the other runs did change
    for (name, a), (_, b) in zip(grads, grads2, strict=True):
        assert torch.equal(a[0], b[0]), name


@pytest.mark.parametrize(("torso", "head"), COMBOS)
def test_seeds_reproduce_and_differ(torso, head):
    a, b, c = _net(torso, head, [4, 5]), _net(torso, head, [4, 5]), _net(torso, head, [6, 5])
    for pa, pb, pc in zip(a.parameters(), b.parameters(), c.parameters(), strict=True):
        assert torch.equal(pa, pb)
        assert not torch.equal(pa[0], pa[1])  # runs of one batch start apart
        assert not torch.equal(pa[0], pc[0]) and torch.equal(pa[1], pc[1])


def test_torso_alone_has_the_weights_of_the_torso_in_a_net():
    """Draw order is torso first: the torso of a full network equals the torso built alone."""
    alone = BatchedNatureCNN([3, 9])
    for head in HEADS:
        net = _net("nature", head, [3, 9])
        for pa, pn in zip(alone.parameters(), net.torso.parameters(), strict=True):
            assert torch.equal(pa, pn)


@pytest.mark.parametrize("head", HEADS)
def test_state_dict_round_trip_and_deepcopy(head):
    import copy

    src = _net("minatar", head, [0, 1])
    dst = _net("minatar", head, [7, 8])
    dst.load_state_dict(src.state_dict())
    x, taus = _inputs("minatar", 2)
    assert torch.equal(_call(dst, x, taus), _call(src, x, taus))
    assert torch.equal(_call(copy.deepcopy(src), x, taus), _call(src, x, taus))


# ---------------------------------------------------------------------------------------------
# the papers' architectures, written with plain torch.nn layers
# ---------------------------------------------------------------------------------------------


def _reference_convnet(torso, r: int) -> tuple[nn.Sequential, nn.Sequential]:
    """(conv part psi, fc part) as standard layers holding run r's weights."""
    layers: list[nn.Module] = []
    for conv in torso.convs:
        c = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel, conv.stride)
        c.weight.data.copy_(conv.weight[r])
        c.bias.data.copy_(conv.bias[r])
        layers += [c, nn.ReLU()]
    fc = nn.Linear(torso.fc.in_features, torso.fc.out_features)
    fc.weight.data.copy_(torso.fc.weight[r].T)
    fc.bias.data.copy_(torso.fc.bias[r, 0])
    return nn.Sequential(*layers, nn.Flatten()), nn.Sequential(fc, nn.ReLU())


def test_nature_cnn_is_mnih_2015_and_scales_uint8():
    torso = BatchedNatureCNN([0, 1])
    specs = [(c.in_channels, c.out_channels, c.kernel, c.stride) for c in torso.convs]
    assert specs == [(4, 32, 8, 4), (32, 64, 4, 2), (64, 64, 3, 1)]
    x, _ = _inputs("nature", 2)
    assert x.dtype == torch.uint8
    y = torso(x)
    for r in range(2):
        conv, fc = _reference_convnet(torso, r)
        ref = fc(conv(x[r].float() / 255.0))
        torch.testing.assert_close(y[r], ref, rtol=1e-5, atol=1e-6)
    # float frames in [0, 255] are scaled the same way; pre-scaled ones would not be
    assert torch.equal(torso(x.float()), y)
    assert not torch.allclose(torso(x.float() / 255.0), y)


def test_minatar_cnn_is_young_tian_2019_and_not_rescaled():
    torso = BatchedMinAtarCNN(6, [0, 1])
    assert [(c.out_channels, c.kernel, c.stride) for c in torso.convs] == [(16, 3, 1)]
    x, _ = _inputs("minatar", 2)
    y = torso(x)
    for r in range(2):
        conv, fc = _reference_convnet(torso, r)
        torch.testing.assert_close(y[r], fc(conv(x[r])), rtol=1e-5, atol=1e-6)
    assert torch.equal(torso(x.bool()), y)
    assert torch.equal(torso(x.to(torch.uint8)), y)


def test_quantile_head_is_linear_on_torso_features():
    net = _net("minatar", "quantile", [0, 1])
    x, _ = _inputs("minatar", 2)
    h = net.torso(x)
    for r in range(2):
        ref = h[r] @ net.head.weight[r] + net.head.bias[r]
        torch.testing.assert_close(net(x)[r], ref.view(K, A, N))


# ---------------------------------------------------------------------------------------------
# IQN, Dabney et al. (2018) Eq. 4
# ---------------------------------------------------------------------------------------------


def _phi_eq4(taus: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """phi_j(tau) = ReLU(sum_{i=0}^{n-1} cos(pi i tau) w_ij + b_j), one tau at a time."""
    n, d = w.shape
    out = torch.empty(*taus.shape, d, dtype=torch.float64)
    w, b = w.double(), b.double().reshape(d)
    for idx in torch.cartesian_prod(*[torch.arange(s) for s in taus.shape]):
        tau = float(taus[tuple(idx)])
        cos = torch.tensor([math.cos(math.pi * i * tau) for i in range(n)], dtype=torch.float64)
        out[tuple(idx)] = torch.relu(cos @ w + b)
    return out


def test_iqn_embedding_matches_eq4():
    net = _net("mlp", "iqn", [0, 1])
    assert net.n_cos == 64 and net.embed.weight.shape == (2, 64, HIDDEN[-1])
    _, taus = _inputs("mlp", 2, k=2, m=3)
    phi = net.tau_embedding(taus)
    for r in range(2):
        ref = _phi_eq4(taus[r], net.embed.weight[r], net.embed.bias[r])
        torch.testing.assert_close(phi[r].double(), ref, rtol=1e-5, atol=1e-5)


def test_iqn_mlp_output_matches_eq4():
    """Z_tau(x, a) = f(psi(x) * phi(tau)): psi = the whole MLP torso, f = a hidden layer of the
    torso's width + the output layer."""
    net = _net("mlp", "iqn", [0, 1])
    assert net.fc.weight.shape == (2, HIDDEN[-1], HIDDEN[-1])
    x, taus = _inputs("mlp", 2, m=3)
    z = net(x, taus)

    def lin(h, layer_w, layer_b, r):
        return h @ layer_w[r].double() + layer_b[r].reshape(-1).double()

    (w0, w1), (b0, b1) = net.torso.weights, net.torso.biases
    for r in range(2):
        phi = _phi_eq4(taus[r], net.embed.weight[r], net.embed.bias[r])
        for k in range(K):
            psi = torch.relu(lin(torch.relu(lin(x[r, k].double(), w0, b0, r)), w1, b1, r))
            for m in range(taus.shape[2]):
                h = torch.relu(lin(psi * phi[k, m], net.fc.weight, net.fc.bias, r))
                ref = lin(h, net.out.weight, net.out.bias, r)
                torch.testing.assert_close(z[r, k, :, m].double(), ref, rtol=1e-5, atol=1e-5)


def test_iqn_mlp_without_hidden_layers_is_linear_in_the_merge():
    net = build_network("mlp", "iqn", (5,), A, N, (), [0])
    assert net.fc is None and net.embed.weight.shape == (1, 64, 5)
    x, taus = torch.eye(5)[None], torch.rand(1, 5, M)
    phi = net.tau_embedding(taus)
    ref = (x[:, :, None, :] * phi) @ net.out.weight[0] + net.out.bias[0]
    torch.testing.assert_close(net(x, taus), ref.transpose(2, 3))


def test_iqn_nature_merges_at_the_conv_output():
    """As in the paper (and Dopamine): phi has the conv stack's width 3136, then fc 512."""
    net = _net("nature", "iqn", [0, 1])
    assert net.embed.weight.shape == (2, 64, 3136)
    assert net.torso.fc.weight.shape == (2, 3136, 512) and net.out.weight.shape == (2, 512, A)
    x, taus = _inputs("nature", 2, m=2)
    z = net(x, taus)
    for r in range(2):
        conv, fc = _reference_convnet(net.torso, r)
        psi = conv(x[r].float() / 255.0).double()
        phi = _phi_eq4(taus[r], net.embed.weight[r], net.embed.bias[r])
        h = fc((psi[:, None, :] * phi).float())
        ref = h @ net.out.weight[r] + net.out.bias[r]
        torch.testing.assert_close(z[r], ref.transpose(1, 2), rtol=1e-4, atol=1e-5)


def test_iqn_checks_taus_shape():
    net = _net("mlp", "iqn", [0, 1])
    x, taus = _inputs("mlp", 2)
    with pytest.raises(UserError):
        net(x, taus[:1])
    with pytest.raises(UserError):
        net(x, taus[..., 0])


# ---------------------------------------------------------------------------------------------
# gradients and initialisation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("torso", "head"), COMBOS)
def test_gradient_reaches_every_parameter_of_every_run(torso, head):
    net = _net(torso, head, [0, 1])
    x, taus = _inputs(torso, 2, k=4)
    _loss(_call(net, x, taus)).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        for r in range(2):
            assert p.grad[r].abs().sum() > 0, (name, r)


@pytest.mark.parametrize("torso", TORSOS)
def test_dopamine_init_is_variance_scaling_with_zero_biases(torso):
    net = _net(torso, "iqn", [0, 1], init="dopamine")
    for name, p in net.named_parameters():
        if name.endswith("bias") or ".biases." in name:
            assert torch.equal(p, torch.zeros_like(p)), name
            continue
        # (R, fan_in, fan_out) linear or (R, C_out, C_in, k, k) conv weights
        fan_in = p.shape[1] if p.dim() == 3 else math.prod(p.shape[2:])
        bound = math.sqrt(3.0 / math.sqrt(3.0) / fan_in)
        assert p.abs().max() <= bound, name
        assert p.abs().max() > 0.9 * bound, name
    torch_init = _net(torso, "iqn", [0, 1])
    for name, p in torch_init.named_parameters():
        fan_in = p.shape[1] if p.dim() == 3 else math.prod(p.shape[2:])
        if p.dim() == 2:  # conv bias: fan_in of its conv
            continue
        assert p.abs().max() <= 1.0 / math.sqrt(fan_in), name


def test_torch_init_of_conv_matches_pytorch_default_bounds():
    """PyTorch's default Conv2d init: weights and biases U(+-1/sqrt(C_in k^2))."""
    torso = BatchedNatureCNN([0])
    for conv in torso.convs:
        bound = 1.0 / math.sqrt(conv.in_channels * conv.kernel ** 2)
        for p in (conv.weight, conv.bias):
            assert bound * 0.9 < p.abs().max() <= bound


# ---------------------------------------------------------------------------------------------
# BatchedQuantileMLP is unchanged
# ---------------------------------------------------------------------------------------------


def _original_init(in_dim, n_actions, n_quantiles, hidden, seeds):
    """The original BatchedQuantileMLP.reset_parameters, restated."""
    sizes = [in_dim, *hidden, n_actions * n_quantiles]
    ws = [torch.empty(len(seeds), a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
    bs = [torch.empty(len(seeds), 1, b) for b in sizes[1:]]
    for i, seed in enumerate(seeds):
        g = torch.Generator().manual_seed(int(seed))
        for w, b in zip(ws, bs, strict=True):
            bound = 1.0 / math.sqrt(w.shape[1])
            w[i].copy_(torch.empty(w.shape[1:]).uniform_(-bound, bound, generator=g))
            b[i].copy_(torch.empty(b.shape[1:]).uniform_(-bound, bound, generator=g))
    return ws, bs


def _original_forward(ws, bs, x, n_actions, n_quantiles):
    h = x
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        h = torch.baddbmm(b, h, w)
        if i < len(ws) - 1:
            h = torch.relu(h)
    return h.view(*h.shape[:2], n_actions, n_quantiles)


@pytest.mark.parametrize(("in_dim", "hidden", "seeds"),
                         [(5, (), [7]), (4, (16,), [0, 1, 2]), (6, (32, 16), [3, 11])])
def test_quantile_mlp_unchanged(in_dim, hidden, seeds):
    net = BatchedQuantileMLP(in_dim, A, N, hidden, seeds)
    ws, bs = _original_init(in_dim, A, N, hidden, seeds)
    n = len(ws)
    assert list(net.state_dict()) == ([f"weights.{i}" for i in range(n)]
                                      + [f"biases.{i}" for i in range(n)])
    for p, q in zip([*net.weights, *net.biases], [*ws, *bs], strict=True):
        assert torch.equal(p, q)
    x = torch.randn(len(seeds), 9, in_dim, generator=torch.Generator().manual_seed(1))
    y = net(x)
    assert torch.equal(y, _original_forward(ws, bs, x, A, N))
    # MLP torso + linear head, in either spelling
    assert torch.equal(net.quantile_head(net.features(x)), y)
    split = BatchedQuantileNet(BatchedMLPTorso(in_dim, hidden, seeds), A, N, seeds)
    split_params = [*split.torso.weights, *split.torso.biases, split.head.weight, split.head.bias]
    for p, q in zip(split_params, [*ws[:-1], *bs[:-1], ws[-1], bs[-1]], strict=True):
        assert torch.equal(p, q)
    assert torch.equal(split(x), y)
    built = build_network("mlp", "quantile", (in_dim,), A, N, hidden, seeds)
    assert type(built) is BatchedQuantileMLP
    for p, q in zip(built.parameters(), net.parameters(), strict=True):
        assert torch.equal(p, q)
    with torch.no_grad():
        net.weights[0].zero_()
    net.reset_parameters(seeds)
    assert torch.equal(net.weights[0], ws[0])


def test_quantile_mlp_first_values_pinned():
    """Pinned values: torch's CPU generator stream for seed 0, U(-1/2, 1/2) for fan_in 4."""
    net = BatchedQuantileMLP(4, 1, 2, (), [0])
    u = torch.rand(4 * 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(net.weights[0].flatten(), (u * 1.0 - 0.5).view(4, 2).flatten())


# ---------------------------------------------------------------------------------------------
# factory and torso choice
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [dict(torso="resnet"), dict(head="c51"), dict(init="xavier"),
                                    dict(torso="nature", obs_shape=(4, 84)),
                                    dict(torso="nature", obs_shape=(4, 20, 20)),
                                    dict(obs_shape=()), dict(seeds=[]),
                                    dict(n_actions=0), dict(hidden=(0,))])
def test_build_network_errors_are_one_line(kwargs):
    args = dict(torso="mlp", head="quantile", obs_shape=(4,), n_actions=2, n_quantiles=4,
                hidden=(8,), seeds=[0], device="cpu")
    args.update(kwargs)
    with pytest.raises(UserError) as err:
        build_network(**args)
    assert "\n" not in str(err.value)


def test_torso_for():
    assert torso_for((4, 84, 84)) == "nature"
    assert torso_for((6, 10, 10)) == "minatar"
    assert torso_for((10, 10, 10)) == "minatar"
    assert torso_for((8,)) == "mlp"
    assert torso_for(()) == "mlp"
    for bad in [(11, 10, 10), (3, 84, 84), (2, 3)]:
        with pytest.raises(UserError):
            torso_for(bad)
    with pytest.raises(UserError, match="channel axis first"):
        torso_for((10, 10, 4))
