"""A :class:`train.model.flows.ConditionalGlow` frozen for a post-optimisation run: ``from_noise`` from the same
weights, with every per-run constant built once and each coupling's conditioner as one autograd node.

Post-optimisation (:mod:`train.eval.postopt`) decodes θ = f_θ(z_θ | c) and γ = f_γ(z_γ | c') and back-propagates
to z every step, with the network frozen and in eval mode. :class:`FrozenFlow` keeps the flow's arithmetic and
rearranges it where the algebra is exact:

* **The context.** Each coupling net's first layer is ``W_x x_I + W_c context + b``. Its context part is
  ``u = C₀ W_cᵀ + b`` (H, B), made once; for the offset flow, whose context is ``C₀ + θ W_θᵀ``, the θ part is
  ``M θ`` with ``M = W_c W_θ`` (H, 132), so a step multiplies θ by an H × 132 matrix instead of pushing a
  C-wide context through H × C weights.
* **The batch norms** in eval mode are fixed affine maps; the one after each block's first Linear is folded
  into that Linear's rows (``diag(s) W``, ``s b + c``). Dropout is the identity.
* **The last block's second Linear** feeds only the net's final Linear (the residual stream ends there), so
  ``W_f (t + W₂ a + b₂) + b_f = W_f t + (W_f W₂) a + (W_f b₂ + b_f)``: a (D_T × H) product replaces an H × H one.
  With the release sizes (H = 1024, 2 blocks) that removes one of the four H² products of every coupling,
  forward and backward, and those products are most of a post-optimisation step (docs/benchmarks.md).
* **One node per coupling** (:class:`_Conditioner`): the forward keeps the ReLU outputs only, the backward
  runs the transposed products and the ReLU masks by hand (no parameter gradients: the weights are frozen).
  Activations are (features, batch) so that every product is ``W @ x`` with W as stored, and the backward
  uses a contiguous ``Wᵀ`` copy made once per run: on one thread at B = 32 both are the fastest layout MKL has
  for these shapes (``W.T @ g`` on the stored W is about 50 % slower).
* **Between couplings**, the inverses of an LU linear and an ActNorm are one affine map ``z ↦ z A + c``,
  composed once in float64 from the triangular factors (one small product a step instead of two triangular
  solves and two elementwise passes, forward and backward).

The result equals ``flow.from_noise(z, context)`` up to float reassociation (with a bfloat16 ``grad_dtype`` the
backward's products are rounded to bfloat16: an approximation, measured in tests/test_postopt.py). Like the
flow, it runs in the flow's dtype with autocast off. :meth:`FrozenFlow.check`
compares the two on the run's start and, if they differ or the flow is not built the way this module expects,
falls back to the flow's own ``from_noise``.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from train.model.flows import ActNorm, AdditiveCoupling, LULinear

__all__ = ["FrozenFlow"]


class _Net:
    """The constants of one coupling net for (features, batch) activations; see the module docstring.

    ``blocks``: per residual block (s₁, c₁, W₁, W₁ᵀ, b₁, W₂, W₂ᵀ, b₂) with BN₁(x) = s₁ x + c₁ (H, 1) and BN₂
    folded into (W₁, b₁); the last block's W₂ is None (merged into ``final``). ``final``: (W_f, M, c_f) with
    ``M = W_f W₂`` of the last block (None without blocks) and c_f (D_T, 1).
    """

    def __init__(self, net, identity_features: int, grad_dtype: torch.dtype | None) -> None:
        self.W_x = net.initial_layer.weight[:, :identity_features].detach().contiguous()  # (H, D_I)
        blocks = [_block_constants(b) for b in net.blocks]
        W_f = net.final_layer.weight.detach()
        b_f = net.final_layer.bias.detach()
        M = None
        if blocks:
            *head, (s1, c1, W1, b1, W2, b2) = blocks
            M = W_f @ W2  # (D_T, H): one rounding per entry, as the unmerged W_f (W₂ a) has
            b_f = b_f + W_f @ b2[:, 0]
            blocks = [*head, (s1, c1, W1, b1, None, None)]
        self.blocks = [
            (s1, c1, W1, _transposed(W1, grad_dtype), b1, W2, _transposed(W2, grad_dtype), b2)
            for s1, c1, W1, b1, W2, b2 in blocks
        ]
        self.final = (W_f, M, b_f[:, None])
        self.W_f_t = W_f.T.contiguous()
        self.M_t = None if M is None else M.T.contiguous()


def _transposed(W: Tensor | None, dtype: torch.dtype | None) -> Tensor | None:
    return None if W is None else W.T.to(dtype or W.dtype).contiguous()


def _block_constants(block) -> tuple[Tensor, ...]:
    """(s₁, c₁, W₁, b₁, W₂, b₂) of an eval-mode :class:`train.model.flows.ResidualBlock`, BN₂ folded into W₁, b₁."""
    if block.training:
        raise ValueError("the flow is in training mode: dropout and batch statistics are on")
    (n1, n2), (l1, l2) = block.batch_norm_layers, block.linear_layers
    s1, c1 = _affine(n1, l1.weight.shape[1], l1.weight)
    s2, c2 = _affine(n2, l2.weight.shape[1], l2.weight)
    W1 = (s2[:, None] * l1.weight).detach().contiguous()
    b1 = (s2 * l1.bias + c2).detach()
    W2, b2 = l2.weight.detach(), l2.bias.detach()
    return s1[:, None].detach(), c1[:, None].detach(), W1, b1[:, None], W2, b2[:, None]


def _affine(norm, features: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """An eval-mode batch norm (or Identity) as ``s x + c``: (s, c), each (features,)."""
    if isinstance(norm, torch.nn.Identity):
        return like.new_ones(features), like.new_zeros(features)
    if not isinstance(norm, torch.nn.BatchNorm1d):
        raise TypeError(f"unexpected norm layer {type(norm).__name__}")
    if norm.running_var is None:
        raise ValueError("batch norm without running statistics")
    scale = torch.rsqrt(norm.running_var + norm.eps)
    if norm.weight is not None:
        scale = scale * norm.weight
    shift = -norm.running_mean * scale + (norm.bias if norm.bias is not None else 0.0)
    return scale, shift


def _inverse_affine(layer) -> tuple[Tensor, Tensor]:
    """The inverse of an ActNorm or LULinear as a row-vector affine map ``z ↦ z A + c``: A (D, D), c (1, D),
    float64. ActNorm: ``(y − shift) e^{−s}``; LU: ``(y − b) W⁻ᵀ`` with ``W = L U``, inverted from its
    triangular factors."""

    if isinstance(layer, ActNorm):
        scale = torch.exp(-layer.log_scale.double())
        return torch.diag(scale), (-layer.shift.double() * scale)[None]
    lower, upper = (f.double() for f in layer.lower_upper())
    eye = torch.eye(lower.shape[0], dtype=torch.float64, device=lower.device)
    # W⁻¹ = U⁻¹ L⁻¹; the map needs its transpose.
    inv_lower = torch.linalg.solve_triangular(lower, eye, upper=False, unitriangular=True)
    A = torch.linalg.solve_triangular(upper, inv_lower, upper=True).T
    return A, -(layer.bias.double()[None] @ A)


def _mm_t(W_t: Tensor, g: Tensor) -> Tensor:
    """``Wᵀ g`` from the run's transposed copy, in its dtype (float32 accumulation) and back."""
    if W_t.dtype == g.dtype:
        return torch.mm(W_t, g)
    return torch.mm(W_t, g.to(W_t.dtype)).to(g.dtype)


def _relu_grad(grad: Tensor, out: Tensor) -> Tensor:
    """The gradient through a ReLU from its output: ``grad`` where ``out > 0``, else 0 (ReLU's own kernel)."""
    return torch.ops.aten.threshold_backward(grad, out, 0)


class _Conditioner(torch.autograd.Function):
    """One coupling net, x_I (D_I, B) and its first layer's context term u (H, B) → shift (D_T, B)."""

    @staticmethod
    def forward(ctx, x: Tensor, u: Tensor, net: _Net) -> Tensor:
        t = torch.addmm(u, net.W_x, x)
        saved = []
        for s1, c1, W1, _, b1, W2, _, b2 in net.blocks:
            p = torch.addcmul(c1, t, s1).clamp_min_(0)  # ReLU(BN₁(t))
            q = torch.addmm(b1, W1, p).clamp_min_(0)  # ReLU(BN₂(W₁ p + b₁)), BN₂ folded
            saved += [p, q]
            if W2 is not None:
                t = torch.addmm(t, W2, q).add_(b2)
        W_f, M, c_f = net.final
        out = torch.addmm(c_f, W_f, t)
        if M is not None:
            out.addmm_(M, saved[-1])
        ctx.net = net
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        net = ctx.net
        saved = ctx.saved_tensors
        g_t = torch.mm(net.W_f_t, grad)  # (H, B)
        g_q = None if net.M_t is None else torch.mm(net.M_t, grad)
        for i in reversed(range(len(net.blocks))):
            _, _, _, W1_t, _, _, W2_t, _ = net.blocks[i]
            p, q = saved[2 * i], saved[2 * i + 1]
            if W2_t is not None:  # t' = t + W₂ q + b₂
                g_q = _mm_t(W2_t, g_t)
            g_p = _mm_t(W1_t, _relu_grad(g_q, q))
            g_t = torch.addcmul(g_t, _relu_grad(g_p, p), net.blocks[i][0])
        g_x = torch.mm(net.W_x.T, g_t) if ctx.needs_input_grad[0] else None
        return g_x, (g_t if ctx.needs_input_grad[1] else None), None


class FrozenFlow:
    """``from_noise`` of a frozen, eval-mode :class:`train.model.flows.ConditionalGlow` whose context is fixed for
    the run up to a linear term in θ: ``context = C₀ + θ W_θᵀ`` (the offset flow's ``c + W_θ θ + b_θ + E``;
    ``pose_weight`` W_θ None = the pose flow's constant ``c``). See the module docstring.

    ``fast=False`` runs the flow's own ``from_noise`` every step (the official code's computation).
    ``grad_dtype``: the dtype of the backward's H² products (bfloat16 on CPUs that multiply it natively);
    None = the weights' own.
    """

    def __init__(
        self,
        flow,
        context0: Tensor,
        pose_weight: Tensor | None = None,
        *,
        fast: bool = True,
        grad_dtype: torch.dtype | None = None,
    ) -> None:
        self.flow, self.context0, self.pose_weight = flow, context0, pose_weight
        self.grad_dtype = grad_dtype
        self.fast = False
        if not fast:
            return
        try:
            with torch.no_grad():
                self._build()
        except (AttributeError, TypeError, ValueError, RuntimeError):  # not the expected architecture
            self.fast = False

    def _build(self) -> None:

        self.steps: list[tuple[str, object, tuple]] = []  # (kind, layer, its constants), in from_noise order
        thetas = []
        for layer in reversed(self.flow.layers):
            if isinstance(layer, (ActNorm, LULinear)):
                A, c = _inverse_affine(layer)
                if self.steps and self.steps[-1][0] == "affine":  # z ↦ (z A₁ + c₁) A + c, one product
                    A1, c1 = self.steps[-1][2]
                    A, c = A1 @ A, c1 @ A + c
                    self.steps.pop()
                self.steps.append(("affine", None, (A, c)))
            elif isinstance(layer, AdditiveCoupling):
                net = layer.transform_net
                if net.training:
                    raise ValueError("the flow is in training mode: its batch norms use batch statistics")
                first = net.initial_layer
                n_id = len(layer.identity_features)
                W_c = first.weight[:, n_id:]
                u = torch.addmm(first.bias, self.context0.to(W_c), W_c.T)  # (B, H)
                if self.pose_weight is not None:
                    thetas.append(W_c @ self.pose_weight.to(W_c))  # (H, 132)
                self.steps.append(("coupling", layer, (_Net(net, n_id, self.grad_dtype), u.T.contiguous())))
                self.hidden = first.weight.shape[0]
            else:
                raise TypeError(f"unexpected flow layer {type(layer).__name__}")
        dtype = self.flow.layers[0].log_scale.dtype  # the maps were composed in float64
        self.steps = [(k, x, tuple(t.to(dtype).contiguous() for t in d) if k == "affine" else d)
                      for k, x, d in self.steps]  # fmt: skip
        self.theta_map = torch.cat(thetas) if thetas else None  # (L·H, 132)
        self.fast = True

    @torch.no_grad()
    def check(
        self, z: Tensor, context: Tensor, theta: Tensor | None = None, rtol: float = 1e-4, rows: int = 2
    ) -> None:
        """Use the frozen form only if it reproduces ``flow.from_noise(z, context)`` on the first ``rows`` rows
        of this start (a check of the architecture and the constants: a few rows cost a fraction of B)."""
        if not self.fast:
            return
        z, context = z[:rows], context[:rows]
        theta = None if theta is None else theta[:rows]
        ref = self.flow.from_noise(z, context)
        try:
            ours = self._from_noise(z, theta, rows=z.shape[0])
            ok = ours.shape == ref.shape and bool(((ours - ref).abs() <= rtol * (1 + ref.abs())).all())
        except (RuntimeError, TypeError, ValueError, AttributeError):
            ok = False
        self.fast = ok

    def from_noise(self, z: Tensor, theta: Tensor | None = None) -> Tensor:
        """z (B, D) → x (B, D); θ (B, 132) for a flow built with ``pose_weight``."""
        dtype = self.flow.layers[0].log_scale.dtype
        with torch.autocast(z.device.type, enabled=False):  # as ConditionalGlow's own precision
            return self._from_noise(z.to(dtype), None if theta is None else theta.to(dtype))

    def _from_noise(self, z: Tensor, theta: Tensor | None, rows: int | None = None) -> Tensor:
        """:meth:`from_noise`; ``rows`` = z holds the first rows of the B contexts only (:meth:`check`)."""
        if not self.fast:
            ctx = self.context0 if theta is None else self.context0 + theta @ self.pose_weight.T
            return self.flow.from_noise(z, ctx)
        # (H, B) per coupling; split, not sliced, so the backward is one concatenation.
        extra = None if theta is None else (self.theta_map @ theta.T).split(self.hidden)
        k = 0
        for kind, layer, data in self.steps:
            if kind == "affine":
                A, c = data
                z = torch.addmm(c, z, A)
            else:
                net, u = data
                if rows is not None:
                    u = u[:, :rows]
                if extra is not None:
                    u = u + extra[k]
                k += 1
                shift = _Conditioner.apply(z[:, layer.identity_features].T, u, net).T  # (B, D_T)
                tf = layer.transform_features
                z = z.index_copy(1, tf, z[:, tf] - shift)
        return z
