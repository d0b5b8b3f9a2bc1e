"""Conditional Glow for StackFLOW's two flows (docs/method.md §5.4): pose θ | c (D = 132) and offsets γ | c' (D = 32).

Written here rather than composed from a library: nflows 0.14's packaging pulls in tensorboard, whose protobuf
clashes with mediapipe's protobuf < 5 (the evaluator's keypoint detector), and it lacks the ProHMR fork's
ConditionalGlow; zuko has no data-dependent ActNorm, and its LU linear can go singular.

Data → noise: ``num_layers`` × [ActNorm → LULinear → AdditiveCoupling(context)], base N(0, I_D). The total
log|det J| = Σ ActNorm log-scales + Σ log diag(U) depends on neither x nor the context, so z = 0 maps to the
exact mode of p(x | c). The fork's details are kept: context only at the first layer of each coupling network,
near-zero final layers (each coupling starts close to the identity), ActNorm's std clamped at 1e-3, LU diagonal
``softplus(u) + 1e-3`` (never singular), and the fork's defaults (dropout 0.5, batch norm in the couplings).

ActNorm initialises itself from the first training-mode ``to_noise`` / ``log_prob`` batch (at least 2 rows); the
flag is a persistent buffer, so a loaded checkpoint does not re-initialise. Under DDP each rank initialises from
its own batch: run one training-mode forward on every rank *before* wrapping the model in DDP (DDP broadcasts rank
0's parameters and buffers when it is built), or feed every rank the same first batch.

State-dict keys follow nflows (``layers.{k}.…`` here is ``_transform._transforms.{k}.…`` there), so the fork's
weights load through :func:`from_nflows_state_dict`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ActNorm",
    "AdditiveCoupling",
    "ConditionalGlow",
    "LULinear",
    "ResidualNet",
    "from_nflows_state_dict",
    "shared_factors",
]

STD_MIN = 1e-3  # the fork's clamp of ActNorm's initial std
LU_EPS = 1e-3  # lower bound of U's diagonal


class ActNorm(nn.Module):
    """``y = exp(log_scale) · x + shift`` per feature; initialised from the first training batch."""

    def __init__(self, features: int):
        super().__init__()
        self.log_scale = nn.Parameter(torch.zeros(features))
        self.shift = nn.Parameter(torch.zeros(features))
        self.register_buffer("initialized", torch.tensor(False))

    @torch.no_grad()
    def _initialize(self, x: Tensor) -> None:
        if x.shape[0] < 2:
            raise ValueError(
                f"ActNorm initialises from a batch's std and needs >= 2 rows, got {tuple(x.shape)}"
            )
        std = x.std(dim=0).clamp_min(STD_MIN)
        self.log_scale.copy_(-std.log())
        self.shift.copy_(-(x / std).mean(dim=0))
        self.initialized.fill_(True)

    def forward(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        if self.training and not self.initialized:
            self._initialize(x)
        return x * self.log_scale.exp() + self.shift, self.log_scale.sum()

    def inverse(self, y: Tensor, context: Tensor | None = None) -> Tensor:
        return (y - self.shift) * torch.exp(-self.log_scale)


class LULinear(nn.Module):
    """``y = L U x + bias``: L unit lower-triangular, U upper with diagonal ``softplus(u) + 1e-3``; identity init."""

    def __init__(self, features: int):
        super().__init__()
        n = features * (features - 1) // 2
        self.features = features
        self.lower_entries = nn.Parameter(torch.zeros(n))
        self.upper_entries = nn.Parameter(torch.zeros(n))
        # softplus(u) + eps = 1 at initialisation.
        self.unconstrained_upper_diag = nn.Parameter(
            torch.full((features,), math.log(math.expm1(1 - LU_EPS)))
        )
        self.bias = nn.Parameter(torch.zeros(features))
        self.register_buffer("_lower_idx", torch.tril_indices(features, features, -1), persistent=False)
        self.register_buffer("_upper_idx", torch.triu_indices(features, features, 1), persistent=False)
        self._shared: dict[str, Tensor] | None = None  # see shared_factors

    def upper_diag(self) -> Tensor:
        return F.softplus(self.unconstrained_upper_diag) + LU_EPS

    def _factors(self) -> dict[str, Tensor]:
        """L, U (and lazily W = L U, log|det|), once per :func:`shared_factors` scope, else per call."""
        cache = self._shared
        if cache is not None and cache:
            return cache
        eye = torch.eye(self.features, dtype=self.bias.dtype, device=self.bias.device)
        zeros = torch.zeros_like(eye)
        lower = eye + zeros.index_put(tuple(self._lower_idx), self.lower_entries)
        upper = torch.diag(self.upper_diag()) + zeros.index_put(tuple(self._upper_idx), self.upper_entries)
        factors = {"lower": lower, "upper": upper}
        if cache is not None:
            cache.update(factors)
        return factors

    def lower_upper(self) -> tuple[Tensor, Tensor]:
        f = self._factors()
        return f["lower"], f["upper"]

    def forward(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        f = self._factors()
        if "weight" not in f:
            f["weight"] = f["lower"] @ f["upper"]
            f["logabsdet"] = self.upper_diag().log().sum()
        return F.linear(x, f["weight"], self.bias), f["logabsdet"]

    def inverse(self, y: Tensor, context: Tensor | None = None) -> Tensor:
        lower, upper = self.lower_upper()
        # Row vectors: x Uᵀ Lᵀ = y − b, solved from the right with the two triangular factors.
        t = torch.linalg.solve_triangular(lower.T, y - self.bias, upper=True, left=False, unitriangular=True)
        return torch.linalg.solve_triangular(upper.T, t, upper=False, left=False)


@contextlib.contextmanager
def shared_factors(module: nn.Module):
    """Within the block, each :class:`LULinear` in ``module`` builds its L, U and L U once (not per call),
    and each coupling net projects a given context tensor once (``W_c context + b`` of its first layer).

    A train step calls each flow three times (NLL, mode, samples) with the same parameters, the pose flow
    with the same context c each time; the shared values are the same tensors (one autograd node each,
    gradients accumulate through it). Scope it to one forward: the cached tensors belong to that forward's
    graph, and a context must not be modified in place inside the scope.
    """
    layers = [m for m in module.modules() if isinstance(m, (LULinear, ResidualNet))]
    for layer in layers:
        layer._shared = {}
    try:
        yield
    finally:
        for layer in layers:
            layer._shared = None


class ResidualBlock(nn.Module):
    """``x + Linear(Dropout(ReLU(BN(Linear(ReLU(BN(x)))))))``; the last Linear starts near zero, U(±1e-3)."""

    def __init__(self, features: int, *, dropout: float, batch_norm: bool):
        super().__init__()
        norm = (lambda: nn.BatchNorm1d(features)) if batch_norm else nn.Identity
        self.batch_norm_layers = nn.ModuleList([norm(), norm()])
        self.linear_layers = nn.ModuleList([nn.Linear(features, features) for _ in range(2)])
        self.dropout = nn.Dropout(dropout)
        nn.init.uniform_(self.linear_layers[1].weight, -1e-3, 1e-3)
        nn.init.uniform_(self.linear_layers[1].bias, -1e-3, 1e-3)

    def forward(self, x: Tensor) -> Tensor:
        t = self.linear_layers[0](F.relu(self.batch_norm_layers[0](x)))
        t = self.linear_layers[1](self.dropout(F.relu(self.batch_norm_layers[1](t))))
        return x + t


class ResidualNet(nn.Module):
    """The coupling's conditioner: ``Linear([x_I ; context] → H)``, residual blocks, near-zero ``Linear(H → out)``.

    The context enters only the first Linear (the fork's choice; plain nflows also gates every block with it).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        context_features: int,
        hidden_features: int,
        *,
        num_blocks: int,
        dropout: float,
        batch_norm: bool,
    ):
        super().__init__()
        self.initial_layer = nn.Linear(in_features + context_features, hidden_features)
        self.blocks = nn.ModuleList(
            [
                ResidualBlock(hidden_features, dropout=dropout, batch_norm=batch_norm)
                for _ in range(num_blocks)
            ]
        )
        self.final_layer = nn.Linear(hidden_features, out_features)
        bound = 0.01 / math.sqrt(hidden_features)
        nn.init.uniform_(self.final_layer.weight, -bound, bound)
        nn.init.uniform_(self.final_layer.bias, -bound, bound)
        self._shared: dict[int, tuple[Tensor, Tensor]] | None = None  # see shared_factors

    def forward(self, x: Tensor, context: Tensor, repeats: int = 1) -> Tensor:
        """x (R·B, in), context (B, C) repeated R times sample-major (R = ``repeats``) → (R·B, out)."""
        if repeats == 1 and self._shared is None:
            t = self.initial_layer(torch.cat([x, context], dim=1))
        else:
            t = self._first_layer_split(x, context, repeats)
        for block in self.blocks:
            t = block(t)
        return self.final_layer(t)

    def _first_layer_split(self, x: Tensor, context: Tensor, repeats: int) -> Tensor:
        # The first layer is W_x x + (W_c context + b): the context part is computed on the B distinct rows,
        # and once per shared_factors scope for a context tensor seen before (the pose flow's c).
        d, layer = x.shape[1], self.initial_layer
        hit = None if self._shared is None else self._shared.get(id(context))
        if hit is not None and hit[0] is context:
            u = hit[1]
        else:
            u = F.linear(context, layer.weight[:, d:], layer.bias)
            if self._shared is not None:
                self._shared[id(context)] = (context, u)  # the reference keeps id() unique
        if repeats > 1:
            u = u.repeat(repeats, 1)
        return torch.addmm(u, x, layer.weight[:, :d].T)


class AdditiveCoupling(nn.Module):
    """``y_T = x_T + NN([x_I ; context])``, ``y_I = x_I``; log|det| = 0. ``transformed`` (D,) bool marks T."""

    def __init__(self, transformed: Tensor, context_features: int, hidden_features: int, **net_options):
        super().__init__()
        index = torch.arange(len(transformed))
        self.register_buffer("identity_features", index[~transformed])
        self.register_buffer("transform_features", index[transformed])
        self.transform_net = ResidualNet(
            len(self.identity_features),
            len(self.transform_features),
            context_features,
            hidden_features,
            **net_options,
        )

    def _shift(self, x: Tensor, context: Tensor, repeats: int = 1) -> Tensor:
        return self.transform_net(x[:, self.identity_features], context, repeats)

    def forward(self, x: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        y_t = x[:, self.transform_features] + self._shift(x, context)
        return x.index_copy(1, self.transform_features, y_t), x.new_zeros(())

    def inverse(self, y: Tensor, context: Tensor, repeats: int = 1) -> Tensor:
        x_t = y[:, self.transform_features] - self._shift(y, context, repeats)
        return y.index_copy(1, self.transform_features, x_t)


class ConditionalGlow(nn.Module):
    """The ProHMR fork's ConditionalGlow: x (B, D) | context (B, C) ↔ z (B, D), base N(0, I_D).

    In training mode, dropout makes ``from_noise`` only an approximate inverse of ``to_noise`` (different masks);
    batch norm uses the batch's statistics, so a batch of one row fails there (as in torch), and train and eval
    agree only once the running statistics have settled.
    """

    def __init__(
        self,
        features: int,
        context_features: int,
        *,
        hidden_features: int = 1024,
        num_layers: int = 4,
        num_blocks_per_layer: int = 2,
        dropout: float = 0.5,
        batch_norm: bool = True,
    ):
        super().__init__()
        if features < 2:
            raise ValueError(f"ConditionalGlow needs features >= 2 (a coupling splits them), got {features}")
        if context_features < 1 or hidden_features < 1 or num_layers < 1 or not 0.0 <= dropout < 1.0:
            raise ValueError(
                f"ConditionalGlow: context_features={context_features}, hidden_features={hidden_features} and "
                f"num_layers={num_layers} must be >= 1, dropout={dropout} in [0, 1)"
            )
        self.features, self.context_features = features, context_features
        transformed = torch.arange(features) % 2 == 1  # even indices pass through first; flipped every layer
        layers: list[nn.Module] = []
        for _ in range(num_layers):
            coupling = AdditiveCoupling(
                transformed,
                context_features,
                hidden_features,
                num_blocks=num_blocks_per_layer,
                dropout=dropout,
                batch_norm=batch_norm,
            )
            layers += [ActNorm(features), LULinear(features), coupling]
            transformed = ~transformed
        self.layers = nn.ModuleList(layers)

    def _check(self, x: Tensor, context: Tensor, name: str, repeats: int = 1) -> None:
        if x.ndim != 2 or x.shape[1] != self.features:
            raise ValueError(f"ConditionalGlow: {name} must be (B, {self.features}), got {tuple(x.shape)}")
        if repeats < 1 or x.shape[0] % repeats:
            raise ValueError(f"ConditionalGlow: repeats={repeats} must be >= 1 and divide {name}'s rows")
        rows = x.shape[0] // repeats
        if context.ndim != 2 or context.shape != (rows, self.context_features):
            raise ValueError(
                f"ConditionalGlow: context must be ({rows}, {self.context_features}) to match {name} "
                f"{tuple(x.shape)}" + (f" with repeats={repeats}" if repeats > 1 else "") + f", got "
                f"{tuple(context.shape)}"
            )

    @contextlib.contextmanager
    def _own_precision(self, x: Tensor):
        # Under AMP the flow still runs in its parameters' dtype: half-precision log-densities summed over 132
        # dimensions are too coarse, and the flows are ~1 % of the network's FLOPs (docs/method.md §5.6).
        dtype = self.layers[0].log_scale.dtype
        with torch.autocast(x.device.type, enabled=False):
            yield lambda t: t.to(dtype)

    def to_noise(self, x: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, D), context (B, C) -> z (B, D), log|det ∂z/∂x| (B,). Initialises ActNorm in training mode."""
        self._check(x, context, "x")
        with self._own_precision(x) as cast:
            x, context = cast(x), cast(context)
            logabsdet = x.new_zeros(x.shape[0])
            for layer in self.layers:
                x, ld = layer(x, context)
                logabsdet = logabsdet + ld
        return x, logabsdet

    def from_noise(self, z: Tensor, context: Tensor, *, repeats: int = 1) -> Tensor:
        """z (B, D), context (B, C) -> x (B, D); differentiable in z, context and the parameters.

        ``repeats`` = R: z (R·B, D) holds R draws per context row, sample-major (row r·B + b has context b);
        the same as ``from_noise(z, context.repeat(R, 1))``, with the context's share of each coupling net's
        first layer computed once instead of R times.
        """
        self._check(z, context, "z", repeats)
        with self._own_precision(z) as cast:
            z, context = cast(z), cast(context)
            for layer in reversed(self.layers):
                if isinstance(layer, AdditiveCoupling):
                    z = layer.inverse(z, context, repeats)
                else:
                    z = layer.inverse(z, context)
        return z

    def log_prob(self, x: Tensor, context: Tensor) -> Tensor:
        """log p(x | context) (B,), including the −D/2·log 2π of the base density."""
        z, logabsdet = self.to_noise(x, context)
        return -0.5 * z.square().sum(dim=1) - 0.5 * self.features * math.log(2 * math.pi) + logabsdet

    def mode(self, context: Tensor) -> Tensor:
        """The exact mode of p(x | context), ``from_noise(0)`` (B, D); call in eval mode for a deterministic one."""
        return self.from_noise(context.new_zeros(context.shape[0], self.features), context)

    def sample(
        self, num_samples: int, context: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """K = num_samples reparameterised draws per context row: x (B, K, D) and their noise z (B, K, D).

        ``generator`` lives on ``context``'s device; without one, torch's global generator is used.
        """
        b, dtype = context.shape[0], self.layers[0].log_scale.dtype
        z = torch.randn(
            b, num_samples, self.features, generator=generator, dtype=dtype, device=context.device
        )
        x = self.from_noise(z.reshape(b * num_samples, -1), context.repeat_interleave(num_samples, dim=0))
        return x.reshape(b, num_samples, -1), z


def from_nflows_state_dict(state: Mapping[str, Tensor], prefix: str = "") -> dict[str, Tensor]:
    """Rename an nflows (ProHMR fork) ConditionalGlow state dict, keys ``{prefix}_transform._transforms.{k}.…``,
    to this module's ``layers.{k}.…``; the base distribution's buffers are dropped. Load the result strictly."""
    head = prefix + "_transform._transforms."
    out = {}
    for key, value in state.items():
        if key.startswith(head):
            out["layers." + key[len(head) :]] = value
        elif not key.startswith((prefix + "_distribution.", prefix + "_embedding_net.")) and key.startswith(
            prefix
        ):
            raise KeyError(f"from_nflows_state_dict: unexpected key {key!r} (not a ConditionalGlow entry)")
    return out
