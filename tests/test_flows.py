"""Contract tests of train/model/flows.py's ConditionalGlow in float64, on both StackFLOW configurations (small hidden).

Each truth is independent of the code under test: autograd's Jacobian for log|det J|, a numeric integral for the
normalisation, batch statistics for ActNorm's initialisation, a fresh copy for save/load.
"""

from __future__ import annotations

import io
import math

import pytest
import torch

from train.model.flows import ActNorm, ConditionalGlow, from_nflows_state_dict

DT = torch.float64
# (features, context_features): the pose flow (22 × 6D) and the offset flow (PCA γ), with small contexts.
CONFIGS = [(132, 64), (32, 48)]
IDS = ["pose-132", "offset-32"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # These tensors are tiny: with intra-op threads on a busy machine each call waits for the others (20× slower).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _data(b: int, d: int, c: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Correlated, shifted, anisotropic x (B, D) (far from N(0, I), so ActNorm and LU matter) and a context."""
    g = _gen(seed)
    mix = torch.randn(d, d, generator=g, dtype=DT) / math.sqrt(d) + torch.eye(d, dtype=DT)
    x = (torch.randn(b, d, generator=g, dtype=DT) @ mix) * torch.linspace(0.2, 3.0, d, dtype=DT) + 1.5
    return x, torch.randn(b, c, generator=g, dtype=DT)


def _flow(
    d: int, c: int, *, hidden: int = 16, dropout: float = 0.0, batch_norm: bool = True, layers: int = 4
):
    torch.manual_seed(0)  # nn.Linear's default init draws from the global generator
    return ConditionalGlow(
        d, c, hidden_features=hidden, num_layers=layers, num_blocks_per_layer=2, dropout=dropout,
        batch_norm=batch_norm,
    ).to(DT)  # fmt: skip


@torch.no_grad()
def _randomise(flow: ConditionalGlow, seed: int, scale: float = 0.3) -> None:
    """Move every parameter away from its near-identity start, so that couplings and LU factors bite."""
    g = _gen(seed)
    for name, p in flow.named_parameters():
        # Triangular factors with O(1) entries are badly conditioned in 132 dimensions: scale them by 1/√D.
        s = scale / math.sqrt(flow.features) if name.endswith(("lower_entries", "upper_entries")) else scale
        p.add_(s * torch.randn(p.shape, generator=g, dtype=p.dtype))


def _ready(d: int, c: int, seed: int = 1, **kw) -> tuple[ConditionalGlow, torch.Tensor, torch.Tensor]:
    """A flow initialised on a training batch, then randomised; returns it with that batch."""
    flow = _flow(d, c, **kw)
    x, ctx = _data(64, d, c, seed)
    flow.train()
    flow.log_prob(x, ctx)
    _randomise(flow, seed + 100)
    return flow, x, ctx


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_round_trip(d, c, mode):
    flow, x, ctx = _ready(d, c)
    flow.train(mode == "train")
    z, logabsdet = flow.to_noise(x, ctx)
    assert z.shape == x.shape and logabsdet.shape == (x.shape[0],)
    assert (z - x).abs().max() > 0.1  # the flow is far from the identity
    assert torch.allclose(flow.from_noise(z, ctx), x, atol=1e-6, rtol=0)
    z2 = torch.randn(x.shape, generator=_gen(7), dtype=DT)
    assert torch.allclose(flow.to_noise(flow.from_noise(z2, ctx), ctx)[0], z2, atol=1e-6, rtol=0)


@pytest.mark.parametrize(("d", "c"), [(5, 3), (6, 2), *CONFIGS], ids=["odd-5", "even-6", *IDS])
def test_logabsdet_matches_autograd(d, c):
    flow, x, ctx = _ready(d, c)
    flow.eval()
    for i in range(2):
        row = ctx[i : i + 1]
        jac = torch.autograd.functional.jacobian(
            lambda v, row=row: flow.to_noise(v[None], row)[0][0], x[i], vectorize=True
        )
        sign, expected = torch.linalg.slogdet(jac)
        assert sign != 0
        got = flow.to_noise(x[i : i + 1], ctx[i : i + 1])[1][0]
        assert torch.allclose(got, expected, atol=1e-8, rtol=1e-10), (i, got, expected)
    # Input- and context-independent (what makes z = 0 the mode).
    logabsdet = flow.to_noise(x, ctx)[1]
    assert torch.allclose(logabsdet, logabsdet[0].expand_as(logabsdet), atol=1e-12)


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
def test_zero_noise_is_the_mode(d, c):
    flow, _, ctx = _ready(d, c)
    flow.eval()
    with torch.no_grad():
        mode = flow.mode(ctx[:4])
        best = flow.log_prob(mode, ctx[:4])
        x, z = flow.sample(500, ctx[:4], generator=_gen(3))
        others = flow.log_prob(x.reshape(-1, d), ctx[:4].repeat_interleave(500, 0)).reshape(4, 500)
        # Near the mode as well: small z, where a wrong mode would show first.
        near = flow.from_noise(1e-3 * z[:, 0], ctx[:4])
    assert (others < best[:, None]).all()
    assert (flow.log_prob(near, ctx[:4]) < best).all()
    # The density at the mode is the base peak times the constant Jacobian.
    logabsdet = flow.to_noise(mode, ctx[:4])[1]
    assert torch.allclose(best, logabsdet - 0.5 * d * math.log(2 * math.pi), atol=1e-10)


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
def test_every_parameter_gets_a_gradient(d, c):
    # The fork's defaults: dropout 0.5 and batch norm, in training mode; the first call also initialises ActNorm.
    flow = _flow(d, c, dropout=0.5)
    x, ctx = _data(32, d, c, 2)
    flow.train()
    for name, loss in [
        ("log_prob", lambda: -flow.log_prob(x, ctx).mean()),
        ("sample", lambda: flow.sample(3, ctx, generator=_gen(4))[0].square().mean()),
    ]:
        flow.zero_grad(set_to_none=True)
        loss().backward()
        missing = [n for n, p in flow.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
        assert not missing, f"{name}: no gradient for {missing}"
    # Reparameterised samples carry the gradient back to the context (the backbone feature).
    ctx_leaf = ctx.clone().requires_grad_(True)
    flow.sample(3, ctx_leaf, generator=_gen(4))[0].sum().backward()
    assert ctx_leaf.grad.abs().sum() > 0


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
def test_train_and_eval_agree_after_initialisation(d, c):
    flow, x, ctx = _ready(d, c, batch_norm=False)
    train = flow.train().log_prob(x, ctx)
    assert torch.allclose(flow.eval().log_prob(x, ctx), train, atol=1e-10, rtol=0)

    # With batch norm they differ (batch vs running statistics) until the running statistics are the batch's;
    # even then, BN normalises with the biased variance but tracks the unbiased one (a factor B / (B − 1)).
    flow, x, ctx = _ready(d, c, batch_norm=True)
    train = flow.train().log_prob(x, ctx)
    fresh_gap = (flow.eval().log_prob(x, ctx) - train).abs().max()
    flow.train()
    with torch.no_grad():
        for _ in range(60):  # momentum 0.1: 0.9^60 ≈ 2e-3 of the starting statistics left
            flow.log_prob(x, ctx)
    settled_gap = (flow.eval().log_prob(x, ctx) - train).abs().max()
    assert fresh_gap > 1e-2
    assert settled_gap < 0.05 * fresh_gap


def test_actnorm_initialisation():
    d, c = 6, 3
    flow = _flow(d, c)
    x, ctx = _data(64, d, c, 5)
    x[:, 3] = 2.0  # a constant feature: std clamped at 1e-3, no division by zero
    outputs = []
    actnorms = [m for m in flow.modules() if isinstance(m, ActNorm)]
    hooks = [m.register_forward_hook(lambda m, args, out: outputs.append(out[0])) for m in actnorms]
    flow.train()
    flow.log_prob(x, ctx)
    for h in hooks:
        h.remove()
    assert len(outputs) == 4  # one per layer, each initialised on its own input
    for i, y in enumerate(outputs):
        varying = torch.ones(d, dtype=torch.bool)
        if i == 0:
            varying[3] = False
            assert torch.allclose(y[:, 3], torch.zeros(64, dtype=DT), atol=1e-9)
        assert torch.allclose(y.mean(0), torch.zeros(d, dtype=DT), atol=1e-9), i
        assert torch.allclose(y.std(0)[varying], torch.ones(int(varying.sum()), dtype=DT), atol=1e-9), i
    first = flow.layers[0]
    assert first.log_scale[3].item() == pytest.approx(-math.log(1e-3))
    # Later training batches do not re-initialise.
    before = first.log_scale.detach().clone()
    flow.log_prob(3 * x + 1, ctx)
    assert torch.equal(first.log_scale, before)
    with pytest.raises(ValueError, match="needs >= 2 rows"):
        _flow(d, c, batch_norm=False).train().log_prob(x[:1], ctx[:1])


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
def test_save_load_round_trip(d, c):
    flow, x, ctx = _ready(d, c)
    buffer = io.BytesIO()
    torch.save(flow.state_dict(), buffer)
    buffer.seek(0)
    loaded = _flow(d, c)
    loaded.load_state_dict(torch.load(buffer, weights_only=True))
    flow.eval(), loaded.eval()
    assert torch.equal(loaded.log_prob(x, ctx), flow.log_prob(x, ctx))
    assert torch.equal(loaded.mode(ctx), flow.mode(ctx))
    # The loaded flow is initialised: a training batch from elsewhere does not reset its ActNorms.
    actnorms = [m for m in loaded.modules() if isinstance(m, ActNorm)]
    before = [m.log_scale.detach().clone() for m in actnorms]
    loaded.train().log_prob(5 * x - 2, ctx)
    assert all(torch.equal(b, m.log_scale) for b, m in zip(before, actnorms, strict=True))


def test_density_integrates_to_one():
    # D = 2 with one fixed context: a midpoint-rule integral of exp(log_prob) over a box that holds the samples.
    flow, _, ctx = _ready(2, 3, seed=4)
    flow.eval()
    ctx = ctx[:1]
    with torch.no_grad():
        samples = flow.sample(20000, ctx, generator=_gen(9))[0][0]
        lo, hi = samples.min(0).values, samples.max(0).values
        lo, hi = lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)
        n = 500
        axes = [lo[i] + (hi[i] - lo[i]) * (torch.arange(n, dtype=DT) + 0.5) / n for i in range(2)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
        density = flow.log_prob(grid, ctx.expand(len(grid), -1)).exp()
    mass = density.sum() * torch.prod((hi - lo) / n)
    assert mass.item() == pytest.approx(1.0, abs=2e-3)
    # The box is not trivially wide: the density is far from uniform over it.
    assert density.max() > 20 * density.mean()


def test_sample_shapes_and_seed():
    d, c = 5, 3
    flow, _, ctx = _ready(d, c)
    flow.eval()
    x, z = flow.sample(7, ctx[:4], generator=_gen(11))
    assert x.shape == z.shape == (4, 7, d)
    assert torch.allclose(flow.from_noise(z[:, 3], ctx[:4]), x[:, 3], atol=1e-12)
    x2, _ = flow.sample(7, ctx[:4], generator=_gen(11))
    assert torch.equal(x, x2)
    assert not torch.equal(x, flow.sample(7, ctx[:4], generator=_gen(12))[0])


def test_runs_in_its_own_precision_under_autocast():
    # A float32 flow inside CPU bfloat16 autocast (and with a bfloat16 context, as a backbone under AMP gives).
    flow, x, ctx = _ready(32, 48)
    flow = flow.float().eval()
    x, ctx = x.float(), ctx.float()
    expected = flow.log_prob(x, ctx)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = flow.log_prob(x, ctx.bfloat16().float())
        mode = flow.mode(ctx.bfloat16())
    assert got.dtype == mode.dtype == torch.float32
    assert torch.allclose(got, flow.log_prob(x, ctx.bfloat16().float()), atol=1e-5)
    assert torch.allclose(mode, flow.mode(ctx.bfloat16().float()), atol=1e-5)
    assert not torch.allclose(
        expected, flow.log_prob(x.bfloat16().float(), ctx), atol=1e-3
    )  # bf16 would show


def test_bad_shapes_name_what_was_expected():
    flow = _flow(5, 3)
    x, ctx = _data(4, 5, 3, 0)
    with pytest.raises(ValueError, match=r"x must be \(B, 5\), got \(4, 6\)"):
        flow.log_prob(torch.zeros(4, 6, dtype=DT), ctx)
    with pytest.raises(ValueError, match=r"context must be \(4, 3\)"):
        flow.to_noise(x, ctx[:3])
    with pytest.raises(ValueError, match="features >= 2"):
        ConditionalGlow(1, 3)


def test_nflows_state_dict_keys():
    # Key names of the fork's ConditionalGlow (nflows Flow → CompositeTransform, one ActNorm, LULinear and
    # AdditiveCouplingTransform per layer; the fork's ResidualNet has no context layers in its blocks).
    flow = _flow(6, 3, layers=2)
    net = "_transform._transforms.{k}.transform_net."
    names = []
    for layer in range(2):
        k = 3 * layer
        names += [f"_transform._transforms.{k}.{n}" for n in ("log_scale", "shift", "initialized")]
        names += [
            f"_transform._transforms.{k + 1}.{n}"
            for n in ("lower_entries", "upper_entries", "unconstrained_upper_diag", "bias")
        ]
        names += [f"_transform._transforms.{k + 2}.{n}" for n in ("identity_features", "transform_features")]
        names += [
            net.format(k=k + 2) + f"{n}.{p}"
            for n in ("initial_layer", "final_layer")
            for p in ("weight", "bias")
        ]
        for b in range(2):
            block = net.format(k=k + 2) + f"blocks.{b}."
            names += [block + f"linear_layers.{i}.{p}" for i in range(2) for p in ("weight", "bias")]
            names += [
                block + f"batch_norm_layers.{i}.{p}"
                for i in range(2)
                for p in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
            ]
    ours = flow.state_dict()
    theirs = dict(zip(sorted(names), [None] * len(names), strict=True))
    theirs["_distribution._log_z"] = None
    renamed = from_nflows_state_dict(theirs)
    assert sorted(renamed) == sorted(ours)
    with pytest.raises(KeyError, match="unexpected key"):
        from_nflows_state_dict({"_transform.other": torch.zeros(1)})


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
def test_repeats_and_shared_factors_change_nothing(d, c):
    """``from_noise(z, c, repeats=R)`` equals passing ``c.repeat(R, 1)``, and a train step's three calls
    inside ``shared_factors`` give the same values and gradients as three independent calls."""
    from train.model.flows import shared_factors

    flow, x, ctx = _ready(d, c)
    flow.eval()
    R = 3
    z = torch.randn(R * x.shape[0], d, generator=_gen(11), dtype=DT)
    torch.testing.assert_close(flow.from_noise(z, ctx, repeats=R), flow.from_noise(z, ctx.repeat(R, 1)))

    def step():
        flow.zero_grad()
        total = (
            flow.log_prob(x, ctx).sum()
            + flow.mode(ctx).square().sum()
            + flow.from_noise(z, ctx, repeats=R).square().sum()
        )
        total.backward()
        return total.detach(), [p.grad.clone() for p in flow.parameters()]

    plain, plain_grads = step()
    with shared_factors(flow):
        shared, shared_grads = step()
    torch.testing.assert_close(shared, plain, rtol=1e-12, atol=0)
    for a, b in zip(shared_grads, plain_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # Outside the scope nothing stays cached: a parameter change is seen at once (a leaked cache of L, U or
    # of the context projection would give the old mode back).
    with torch.no_grad():
        before = flow.mode(ctx)
        for p in flow.parameters():
            p.add_(0.05)
        assert not torch.allclose(flow.mode(ctx), before, atol=1e-6)


@pytest.mark.parametrize(("d", "c"), CONFIGS, ids=IDS)
@pytest.mark.parametrize(("blocks", "batch_norm"), [(2, True), (1, True), (3, False), (0, True)])
def test_frozen_flow_equals_from_noise_with_its_gradients(d, c, blocks, batch_norm):
    """train.model.frozen_flow.FrozenFlow (context split off, batch norms folded, the last block's second Linear
    merged into the final one, LU + ActNorm inverses as one affine map, a hand-written backward) against the
    flow's own ``from_noise`` through autograd: values, and gradients to z and to θ of a context C₀ + θ Wᵀ."""
    from train.model.frozen_flow import FrozenFlow

    torch.manual_seed(0)
    flow = ConditionalGlow(d, c, hidden_features=24, num_layers=3, num_blocks_per_layer=blocks,
                           dropout=0.0, batch_norm=batch_norm).to(DT)  # fmt: skip
    x, ctx = _data(64, d, c, 7)
    flow.train()
    flow.log_prob(x, ctx)
    _randomise(flow, 8)
    g = _gen(9)
    with torch.no_grad():  # batch-norm statistics far from (0, 1)
        for m in flow.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g, dtype=DT))
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g, dtype=DT) + 0.2)
    flow.eval()
    flow.requires_grad_(False)
    B, P = 5, 7
    c0 = torch.randn(B, c, generator=g, dtype=DT)
    W = torch.randn(c, P, generator=g, dtype=DT) / P
    z0, theta0 = torch.randn(B, d, generator=g, dtype=DT), torch.randn(B, P, generator=g, dtype=DT)
    weights = torch.randn(B, d, generator=g, dtype=DT)
    for pose_weight in (None, W):
        frozen = FrozenFlow(flow, c0, pose_weight)
        assert frozen.fast
        grads = []
        for ours in (True, False):
            z, theta = z0.clone().requires_grad_(True), theta0.clone().requires_grad_(True)
            context = c0 if pose_weight is None else c0 + theta @ W.T
            out = (
                frozen.from_noise(z, None if pose_weight is None else theta)
                if ours
                else flow.from_noise(z, context)
            )
            ((weights * out).sum() + out.square().sum()).backward()
            grads.append((out.detach(), z.grad, theta.grad))
        (a, ga, ta), (b, gb, tb) = grads
        assert b.abs().max() > 0.1 and gb.abs().max() > 0.1
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-10)
        if pose_weight is None:
            assert ta is None and tb is None
        else:
            assert tb.abs().max() > 1e-3
            torch.testing.assert_close(ta, tb, rtol=1e-10, atol=1e-10)
        frozen.check(
            z0, c0 if pose_weight is None else c0 + theta0 @ W.T, None if pose_weight is None else theta0
        )
        assert frozen.fast


def test_frozen_flow_check_falls_back_when_it_disagrees():
    """FrozenFlow.check compares with the flow's own from_noise and, on a mismatch (here: the flow's weights
    changed after the constants were built), uses from_noise from then on; a flow in training mode is refused."""
    from train.model.frozen_flow import FrozenFlow

    flow, _, ctx = _ready(32, 48)
    flow.train()
    assert not FrozenFlow(flow, ctx[:4]).fast  # batch statistics: not a frozen flow
    flow.eval()
    frozen = FrozenFlow(flow, ctx[:4])
    z = torch.randn(4, 32, generator=_gen(3), dtype=DT)
    frozen.check(z, ctx[:4])
    assert frozen.fast
    with torch.no_grad():
        flow.layers[2].transform_net.final_layer.bias.add_(0.5)
    frozen.check(z, ctx[:4])
    assert not frozen.fast
    torch.testing.assert_close(frozen.from_noise(z), flow.from_noise(z, ctx[:4]))
