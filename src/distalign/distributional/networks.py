"""Quantile networks batched over independent runs.

Every parameter carries a leading run axis R, so R independent learners train in one set of
tensor ops (``torch.baddbmm`` per layer, one Adam); runs never mix, and equality with a
separately built R = 1 network holds to float rounding. A network is a torso
(:class:`BatchedTorso`: MLP, Nature CNN, MinAtar CNN) followed by a head
(:class:`BatchedQuantileNet`, :class:`BatchedIQN`); :func:`build_network` builds any pair and
:func:`torso_for` picks the torso for an observation shape. :class:`BatchedQuantileMLP` keeps
its original parameter layout (``weights.i``, ``biases.i``) so old checkpoints load. Run r is
initialised from its own seed alone: ``init="torch"`` draws PyTorch's default init,
``"dopamine"`` Dopamine's variance scaling (weights U(-b, b), b = 3^(1/4) / sqrt(fan_in),
zero biases). Details: docs/algorithms/distributional.md#networks-and-initialisation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from distalign.errors import UserError, require

INITS = ("torch", "dopamine")
TORSOS = ("mlp", "nature", "minatar")
HEADS = ("quantile", "iqn")
# How the R runs of a conv layer are computed (see _BatchedConvTorso). "loop", the default,
# runs the very op of an R = 1 network per run, and is the fastest on CPU.


def _weight_bound(fan_in: int, init: str) -> float:
    if init == "dopamine":
        return math.sqrt(3.0 * (1.0 / math.sqrt(3.0)) / fan_in)
    return 1.0 / math.sqrt(fan_in)


@torch.no_grad()
def _draw_(w: torch.Tensor, b: torch.Tensor, fan_in: int, g: torch.Generator,
           init: str) -> None:
    """Fill one run's slice of a layer: w then b, in that order, from ``g`` (on the CPU, so
    the draws do not depend on the device)."""
    bound = _weight_bound(fan_in, init)
    w.copy_(torch.empty(w.shape).uniform_(-bound, bound, generator=g))
    if init == "dopamine":
        b.zero_()
    else:
        b.copy_(torch.empty(b.shape).uniform_(-bound, bound, generator=g))


def _check_init(init: str) -> None:
    require(init in INITS, f"unknown init {init!r}; choose one of {', '.join(INITS)}")


class BatchedModule(nn.Module):
    """A module whose parameters all have a leading run axis R, run r drawn from seeds[r].

    Subclasses implement :meth:`_draw_run`, which fills run i's slice of every parameter from
    one generator in a fixed order; composite modules call their parts' ``_draw_run`` in
    turn with the same generator, so the whole network of a run is one reproducible stream.
    Constructors draw the parameters unless ``reset=False`` (which leaves them uninitialised:
    it is for composites that redraw all their parts at once, torso first, right after).
    """

    n_runs: int
    init: str

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        raise NotImplementedError

    @torch.no_grad()
    def reset_parameters(self, seeds: Sequence[int]) -> None:
        """Redraw every run's parameters: run i from ``manual_seed(seeds[i])``."""
        require(len(seeds) == self.n_runs,
                f"need one seed per run: got {len(seeds)} seeds for {self.n_runs} runs")
        for i, seed in enumerate(seeds):
            self._draw_run(i, torch.Generator().manual_seed(int(seed)))


class BatchedLinear(BatchedModule):
    """R independent affine maps: (R, K, in) -> (R, K, out) by one ``torch.baddbmm``.

    ``weight`` is (R, in, out) (inputs first, so no transpose is needed) and ``bias``
    (R, 1, out), the layout of :class:`BatchedQuantileMLP`.
    """

    def __init__(self, in_features: int, out_features: int, seeds: Sequence[int],
                 device: torch.device | str = "cpu", init: str = "torch", *, reset: bool = True):
        super().__init__()
        _check_init(init)
        self.n_runs, self.init = len(seeds), init
        self.in_features, self.out_features = in_features, out_features
        r = self.n_runs
        self.weight = nn.Parameter(torch.empty(r, in_features, out_features, device=device))
        self.bias = nn.Parameter(torch.empty(r, 1, out_features, device=device))
        if reset:
            self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        _draw_(self.weight[i], self.bias[i], self.in_features, g, self.init)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, h, self.weight)


class BatchedConv2d(BatchedModule):
    """R independent 2-D convolutions (no padding). ``weight`` is (R, C_out, C_in, k, k), i.e.
    run r's slice is exactly an ``nn.Conv2d`` weight, and ``bias`` is (R, C_out).

    The layer holds the parameters only; :class:`_BatchedConvTorso` applies them run by run.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int,
                 seeds: Sequence[int], device: torch.device | str = "cpu", init: str = "torch",
                 *, reset: bool = True):
        super().__init__()
        _check_init(init)
        self.n_runs, self.init = len(seeds), init
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel, self.stride = kernel, stride
        r = self.n_runs
        self.weight = nn.Parameter(
            torch.empty(r, out_channels, in_channels, kernel, kernel, device=device))
        self.bias = nn.Parameter(torch.empty(r, out_channels, device=device))
        if reset:
            self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        fan_in = self.in_channels * self.kernel * self.kernel
        _draw_(self.weight[i], self.bias[i], fan_in, g, self.init)


def _relu_layers(h: torch.Tensor, weights: nn.ParameterList, biases: nn.ParameterList,
                 n: int) -> torch.Tensor:
    """The first ``n`` batched layers h <- ReLU(h W + b) (indexing, not slicing: slicing a
    ParameterList builds a new module on every call)."""
    for i in range(n):
        h = torch.relu(torch.baddbmm(biases[i], h, weights[i]))
    return h


def _flat(x: torch.Tensor) -> torch.Tensor:
    """(R, K, ...) -> (R, K, D) (a no-op on 3-D input)."""
    return x if x.dim() == 3 else x.reshape(*x.shape[:2], -1)


# ---------------------------------------------------------------------------------------------
# torsos
# ---------------------------------------------------------------------------------------------


class BatchedTorso(BatchedModule):
    """Observation features: ``torso(x)`` (R, K, ...) -> (R, K, out_features).

    For the implicit quantile network a torso is split in two, ``torso(x) ==
    project(encode(x))``: ``encode`` is psi, of width ``encode_dim``, and ``project`` the
    layers after it. The CNN torsos split before their fully connected layer, as the paper
    does ("psi is the function computed by the convolutional layers and f the subsequent
    fully-connected layers", Dabney et al. 2018): ``merge_before_fc = True`` and ``project``
    is the fc layer + ReLU. The MLP torso is psi whole (``project`` is the identity,
    ``merge_before_fc = False``); the IQN head then adds its own fc layer of the torso's
    width, so f has a hidden layer as on Atari (merging before the MLP's last layer instead
    would, with one hidden layer, multiply phi into the raw, e.g. one-hot, input).
    """

    encode_dim: int
    out_features: int
    merge_before_fc: bool

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def project(self, h: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(self.encode(x))


class BatchedMLPTorso(BatchedTorso):
    """ReLU MLP on flat observations (R, K, D) (trailing axes are flattened): widths
    ``hidden``; ``out_features = hidden[-1]`` (``D`` if ``hidden`` is empty: the identity).

    Parameters ``weights.i`` (R, fan_in, fan_out) and ``biases.i`` (R, 1, fan_out), drawn
    layer by layer (w then b), the order and layout of :class:`BatchedQuantileMLP`.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], seeds: Sequence[int],
                 device: torch.device | str = "cpu", init: str = "torch", *, reset: bool = True):
        super().__init__()
        _check_init(init)
        self.n_runs, self.init = len(seeds), init
        sizes = [in_dim, *hidden]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            self.weights.append(nn.Parameter(torch.empty(self.n_runs, fan_in, fan_out,
                                                         device=device)))
            self.biases.append(nn.Parameter(torch.empty(self.n_runs, 1, fan_out, device=device)))
        self.out_features = self.encode_dim = sizes[-1]
        if reset:
            self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        for w, b in zip(self.weights, self.biases, strict=True):
            _draw_(w[i], b[i], w.shape[1], g, self.init)

    def _input(self, x: torch.Tensor) -> torch.Tensor:
        x = _flat(x)
        return x if x.is_floating_point() else x.float()

    merge_before_fc = False

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The whole MLP (psi of the IQN)."""
        return _relu_layers(self._input(x), self.weights, self.biases, len(self.weights))

    def project(self, h: torch.Tensor) -> torch.Tensor:
        """The identity: psi is the whole MLP."""
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encode(x)


class _BatchedConvTorso(BatchedTorso):
    """Conv stack (each conv + ReLU, no padding) -> flatten (C, H, W order, as
    ``nn.Flatten``) -> fully connected + ReLU, on input (R, K, C, H, W).

    Each run's conv stack is one ``F.conv2d`` per layer, the very op an R = 1 network runs,
    so run r's outputs and gradients equal those of the network built alone from seeds[r] up
    to float rounding (the fully connected layer is one batched matmul, whose kernel may
    differ with R; on some CPUs by ~1e-7 relative). On 2 CPU cores this loop over runs was
    faster than one grouped convolution (``groups=R``) or ``torch.vmap`` at K = 32 (Nature,
    fwd+bwd, R = 3: ~10 %), and unlike them it is the R = 1 computation, so only it is kept.
    """

    divisor: float | None = None  # the input is divided by this before the first conv
    merge_before_fc = True

    def __init__(self, obs_shape: Sequence[int], convs: Sequence[tuple[int, int, int]],
                 fc: int, seeds: Sequence[int], device: torch.device | str, init: str,
                 name: str, reset: bool):
        super().__init__()
        _check_init(init)
        require(len(obs_shape) == 3,
                f"the {name} torso needs (C, H, W) observations, got shape {tuple(obs_shape)}")
        self.n_runs, self.init = len(seeds), init
        self.obs_shape = tuple(int(s) for s in obs_shape)
        c, h, w = self.obs_shape
        self.convs = nn.ModuleList()
        for out_c, k, s in convs:
            require(h >= k and w >= k,
                    f"observation {self.obs_shape} too small for the {name} torso")
            self.convs.append(BatchedConv2d(c, out_c, k, s, seeds, device, init, reset=False))
            c, h, w = out_c, (h - k) // s + 1, (w - k) // s + 1
        self.encode_dim = c * h * w
        self.fc = BatchedLinear(self.encode_dim, fc, seeds, device, init, reset=False)
        self.out_features = fc
        if reset:
            self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        for conv in self.convs:
            conv._draw_run(i, g)
        self.fc._draw_run(i, g)

    def _input(self, x: torch.Tensor) -> torch.Tensor:
        require(x.dim() == 5 and tuple(x.shape[2:]) == self.obs_shape
                and x.shape[0] == self.n_runs,
                f"expected input (R={self.n_runs}, K, {', '.join(map(str, self.obs_shape))}), "
                f"got {tuple(x.shape)}")
        x = x.float()
        return x if self.divisor is None else x / self.divisor

    def _conv_stack(self, x: torch.Tensor, ws: Sequence[torch.Tensor],
                    bs: Sequence[torch.Tensor]) -> torch.Tensor:
        """One run's conv stack: (K, C, H, W) -> (K, encode_dim)."""
        for conv, w, b in zip(self.convs, ws, bs, strict=True):
            x = torch.relu(F.conv2d(x, w, b, stride=conv.stride))
        return x.flatten(1)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The conv stack, flattened: psi (R, K, encode_dim) of the IQN."""
        x = self._input(x)
        ws = [conv.weight for conv in self.convs]
        bs = [conv.bias for conv in self.convs]
        return torch.stack([self._conv_stack(x[i], [w[i] for w in ws], [b[i] for b in bs])
                            for i in range(self.n_runs)])

    def project(self, h: torch.Tensor) -> torch.Tensor:
        """The fully connected layer + ReLU."""
        return torch.relu(self.fc(h))


class BatchedNatureCNN(_BatchedConvTorso):
    """The DQN torso of Mnih et al. (2015), also QR-DQN's (Dabney et al. 2018) and Dopamine's:
    conv 32 8x8 stride 4 -> conv 64 4x4 stride 2 -> conv 64 3x3 stride 1 -> flatten
    (3136 = 64 x 7 x 7 on 84 x 84 frames) -> fc 512, each followed by a ReLU.

    Input (R, K, 4, 84, 84) frames with values in [0, 255], uint8 or float: the torso always
    divides by 255 itself (as Dopamine's ``preprocess_atari_inputs``), so a replay buffer can
    keep uint8 frames (4x less memory) and pass them straight in. Do not pre-scale floats.
    Any (C, H, W) with H, W >= 36 works; the papers' is (4, 84, 84).
    """

    divisor = 255.0

    def __init__(self, seeds: Sequence[int], device: torch.device | str = "cpu",
                 init: str = "torch", obs_shape: Sequence[int] = (4, 84, 84),
                 *, reset: bool = True):
        super().__init__(obs_shape, [(32, 8, 4), (64, 4, 2), (64, 3, 1)], 512, seeds, device,
                         init, "nature", reset)


class BatchedMinAtarCNN(_BatchedConvTorso):
    """The MinAtar baseline torso of Young & Tian (2019): conv 16 3x3 stride 1 -> ReLU ->
    flatten (16 x 8 x 8 = 1024 on 10 x 10 grids) -> fc 128 -> ReLU.

    Input (R, K, C, 10, 10) with 0/1 values (bool, uint8 or float; not rescaled). MinAtar's
    environments emit (10, 10, C): move the channel axis first.
    """

    def __init__(self, in_channels: int, seeds: Sequence[int],
                 device: torch.device | str = "cpu", init: str = "torch",
                 obs_shape: Sequence[int] | None = None, *,
                 reset: bool = True):
        shape = (in_channels, 10, 10) if obs_shape is None else tuple(obs_shape)
        require(shape[0] == in_channels,
                f"obs_shape {shape} disagrees with in_channels={in_channels}")
        super().__init__(shape, [(16, 3, 1)], 128, seeds, device, init, "minatar",
                         reset)


# ---------------------------------------------------------------------------------------------
# heads
# ---------------------------------------------------------------------------------------------


class BatchedQuantileNet(BatchedModule):
    """Torso + linear quantile head (QR-DQN, Dabney et al. 2018 "Distributional RL with
    quantile regression"): ``net(x)`` (R, K, ...) -> quantile locations (R, K, A, N).

    Parameters ``torso.*``, ``head.weight`` (R, F, A*N), ``head.bias``. All of them are
    redrawn from ``seeds`` here, torso first, so the torso's weights equal those of the same
    torso built alone with the same seeds. ``BatchedQuantileNet(BatchedMLPTorso(...))`` holds
    the same numbers as :class:`BatchedQuantileMLP` with the same arguments.
    """

    takes_taus = False

    def __init__(self, torso: BatchedTorso, n_actions: int, n_quantiles: int,
                 seeds: Sequence[int], device: torch.device | str = "cpu", init: str = "torch"):
        super().__init__()
        _check_init(init)
        require(torso.n_runs == len(seeds),
                f"torso has {torso.n_runs} runs but {len(seeds)} seeds were given")
        self.n_runs, self.init = len(seeds), init
        self.n_actions, self.n_quantiles = n_actions, n_quantiles
        self.torso = torso
        self.head = BatchedLinear(torso.out_features, n_actions * n_quantiles, seeds, device,
                                  init, reset=False)
        self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        self.torso._draw_run(i, g)
        self.head._draw_run(i, g)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Torso output (R, K, F)."""
        return self.torso(x)

    def quantile_head(self, h: torch.Tensor) -> torch.Tensor:
        """Features (R, K, F) -> quantile locations (R, K, A, N)."""
        r, k, _ = h.shape
        return self.head(h).view(r, k, self.n_actions, self.n_quantiles)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.quantile_head(self.features(x))


class BatchedQuantileMLP(BatchedModule):
    """MLP torso + quantile head: obs (R, K, D) -> quantile locations (R, K, A, N).

    Each run is initialised from its own seed with PyTorch's ``nn.Linear`` default
    (U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases), so run r starts from the
    same weights whatever else shares its batch.

    It is :class:`BatchedMLPTorso` (``features``: every layer but the last, with ReLUs)
    followed by a linear quantile head (``quantile_head``: the last layer), but all layers
    live in one pair of lists ``weights.i`` / ``biases.i``, the head last: the layout (and so
    the checkpoints and the weights a seed gives) of the original single-class network.
    """

    takes_taus = False

    def __init__(self, in_dim: int, n_actions: int, n_quantiles: int, hidden: tuple[int, ...],
                 seeds: list[int], device: torch.device | str = "cpu", *, init: str = "torch"):
        super().__init__()
        _check_init(init)
        self.n_runs, self.init = len(seeds), init
        self.n_actions = n_actions
        self.n_quantiles = n_quantiles
        sizes = [in_dim, *hidden, n_actions * n_quantiles]
        r = len(seeds)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            self.weights.append(nn.Parameter(torch.empty(r, fan_in, fan_out, device=device)))
            self.biases.append(nn.Parameter(torch.empty(r, 1, fan_out, device=device)))
        self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        for w, b in zip(self.weights, self.biases, strict=True):
            _draw_(w[i], b[i], w.shape[1], g, self.init)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The MLP torso: (R, K, D) (trailing axes flattened) -> (R, K, hidden[-1])."""
        return _relu_layers(_flat(x), self.weights, self.biases, len(self.weights) - 1)

    def quantile_head(self, h: torch.Tensor) -> torch.Tensor:
        """The linear quantile head: (R, K, F) -> (R, K, A, N)."""
        h = torch.baddbmm(self.biases[-1], h, self.weights[-1])
        r, k, _ = h.shape
        return h.view(r, k, self.n_actions, self.n_quantiles)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.quantile_head(self.features(x))


class BatchedIQN(BatchedModule):
    """Implicit quantile network (Dabney et al. 2018, "Implicit Quantile Networks for
    Distributional RL", Eq. 4): ``net(x, taus)`` with x (R, K, ...) and levels taus (R, K, M)
    in (0, 1) -> quantile values Z_tau(x, a) (R, K, A, M).

    Z_tau(x, a) = f(psi(x) * phi(tau))_a with
    phi_j(tau) = ReLU(sum_{i=0}^{n-1} cos(pi i tau) w_ij + b_j), j = 1..d, n = ``n_cos``
    (64 in the paper), d = ``torso.encode_dim``, psi = ``torso.encode``, and f = a fully
    connected layer + ReLU then a linear layer to A outputs. CNN torsos: psi is the conv
    stack (d = 3136 on Atari, 1024 on MinAtar) and f's hidden layer is the torso's own fc
    (512 / 128), exactly the paper's and Dopamine's network. MLP torsos: psi is the whole
    MLP (d = hidden[-1]) and f's hidden layer, ``fc`` (R, d, d), belongs to the head
    (none if ``hidden`` is empty: f is then the output layer alone). The sum starts at
    i = 0 as Eq. 4 writes it (Dopamine uses i = 1..n; the i = 0 term is a constant input
    that the bias could absorb).

    Parameters ``torso.*``, ``embed`` (R, n, d) (phi), [``fc``], ``out`` (R, F, A), redrawn
    from ``seeds`` in that order.
    """

    takes_taus = True

    def __init__(self, torso: BatchedTorso, n_actions: int, seeds: Sequence[int],
                 device: torch.device | str = "cpu", init: str = "torch", n_cos: int = 64):
        super().__init__()
        _check_init(init)
        require(torso.n_runs == len(seeds),
                f"torso has {torso.n_runs} runs but {len(seeds)} seeds were given")
        require(n_cos >= 1, f"iqn_embedding must be >= 1, got {n_cos}")
        self.n_runs, self.init = len(seeds), init
        self.n_actions, self.n_cos = n_actions, n_cos
        self.torso = torso
        d = torso.encode_dim
        self.embed = BatchedLinear(n_cos, d, seeds, device, init, reset=False)
        # f's hidden layer: the torso's fc (CNNs) or one of the MLP's width (see above)
        no_fc = torso.merge_before_fc or (isinstance(torso, BatchedMLPTorso)
                                          and len(torso.weights) == 0)
        self.fc = None if no_fc else BatchedLinear(d, d, seeds, device, init, reset=False)
        width = torso.out_features if self.fc is None else d
        self.out = BatchedLinear(width, n_actions, seeds, device, init, reset=False)
        self.register_buffer("_i_pi", torch.arange(n_cos, dtype=torch.float32, device=device)
                             * math.pi, persistent=False)
        self.reset_parameters(seeds)

    def _draw_run(self, i: int, g: torch.Generator) -> None:
        self.torso._draw_run(i, g)
        self.embed._draw_run(i, g)
        if self.fc is not None:
            self.fc._draw_run(i, g)
        self.out._draw_run(i, g)

    def tau_embedding(self, taus: torch.Tensor) -> torch.Tensor:
        """phi(tau) of Eq. 4: levels (R, K, M) -> (R, K, M, d)."""
        r, k, m = taus.shape
        cos = torch.cos(taus.to(self._i_pi.dtype).reshape(r, k * m, 1) * self._i_pi)
        return torch.relu(self.embed(cos)).view(r, k, m, -1)

    def forward(self, x: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        psi = self.torso.encode(x)
        r, k, d = psi.shape
        require(taus.dim() == 3 and tuple(taus.shape[:2]) == (r, k),
                f"taus must be (R={r}, K={k}, M), got {tuple(taus.shape)}")
        m = taus.shape[2]
        h = (psi.unsqueeze(2) * self.tau_embedding(taus)).reshape(r, k * m, d)
        h = self.torso.project(h)
        if self.fc is not None:
            h = torch.relu(self.fc(h))
        z = self.out(h)
        return z.view(r, k, m, self.n_actions).transpose(2, 3).contiguous()


# ---------------------------------------------------------------------------------------------
# factory
# ---------------------------------------------------------------------------------------------


def torso_for(obs_shape: Sequence[int]) -> str:
    """The torso an observation shape calls for: ``"nature"`` for Atari's stacked frames
    (4, 84, 84), ``"minatar"`` for MinAtar's (C, 10, 10) grids (C <= 10), ``"mlp"`` for flat
    (1-D) vectors and for ``()`` (a Discrete space, one-hot encoded: build with shape (n,)).
    """
    shape = tuple(int(s) for s in obs_shape)
    if len(shape) <= 1:
        return "mlp"
    if shape == (4, 84, 84):
        return "nature"
    if len(shape) == 3 and shape[1:] == (10, 10) and 1 <= shape[0] <= 10:
        return "minatar"
    hint = ("; MinAtar emits (10, 10, C): move the channel axis first"
            if len(shape) == 3 and shape[:2] == (10, 10) else "")
    raise UserError(f"no torso for observation shape {shape}{hint}; pass torso='mlp' to "
                    "flatten it or a conv torso name explicitly")


def build_network(torso: str, head: str, obs_shape: tuple[int, ...], n_actions: int,
                  n_quantiles: int, hidden: tuple[int, ...], seeds: list[int],
                  device: torch.device | str = "cpu", iqn_embedding: int = 64, *,
                  init: str = "torch") -> nn.Module:
    """Build a batched (R = len(seeds)) torso x head network.

    torso: ``"mlp"`` (input (R, K, *obs_shape), flattened to (R, K, D), D = prod(obs_shape);
    widths ``hidden``), ``"nature"`` (Mnih et al. 2015) or ``"minatar"`` (Young & Tian 2019),
    both with input (R, K, *obs_shape); their architecture is fixed by the papers, so
    ``hidden`` is ignored. head: ``"quantile"`` (``net(x)`` -> (R, K, A, N), N =
    ``n_quantiles``) or ``"iqn"`` (``net(x, taus)`` -> (R, K, A, M) for taus (R, K, M);
    ``n_quantiles`` is unused, M is per call; ``iqn_embedding`` is Eq. 4's n). Every
    returned module has ``takes_taus`` (False / True) to tell the two calls apart.

    ``"mlp"`` + ``"quantile"`` is :class:`BatchedQuantileMLP` itself, so it reproduces the
    agent's network for the same seeds. ``init``: see the module docstring; the conv torsos:
    :class:`_BatchedConvTorso`.
    """
    require(torso in TORSOS, f"unknown torso {torso!r}; choose one of {', '.join(TORSOS)}")
    require(head in HEADS, f"unknown head {head!r}; choose one of {', '.join(HEADS)}")
    _check_init(init)
    require(len(seeds) >= 1, "need at least one seed (one per run)")
    require(n_actions >= 1, f"n_actions must be >= 1, got {n_actions}")
    require(head != "quantile" or n_quantiles >= 1,
            f"n_quantiles must be >= 1, got {n_quantiles}")
    require(all(int(h) >= 1 for h in hidden), f"hidden sizes must be >= 1, got {hidden}")
    shape = tuple(int(s) for s in obs_shape)
    require(len(shape) >= 1 and all(s >= 1 for s in shape),
            f"obs_shape must be non-empty and positive, got {shape} (a Discrete space of n "
            "states, one-hot encoded, is (n,))")
    seeds = [int(s) for s in seeds]
    if torso == "mlp" and head == "quantile":
        return BatchedQuantileMLP(math.prod(shape), n_actions, n_quantiles, tuple(hidden), seeds,
                                  device, init=init)
    body: BatchedTorso
    if torso == "mlp":
        body = BatchedMLPTorso(math.prod(shape), hidden, seeds, device, init, reset=False)
    elif torso == "nature":
        body = BatchedNatureCNN(seeds, device, init, shape, reset=False)
    else:
        body = BatchedMinAtarCNN(shape[0], seeds, device, init, shape, reset=False)
    if head == "quantile":
        return BatchedQuantileNet(body, n_actions, n_quantiles, seeds, device, init)
    return BatchedIQN(body, n_actions, seeds, device, init, iqn_embedding)
