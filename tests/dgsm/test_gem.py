"""GEM projection: constraints hold, matches the primal QP, fallbacks counted, BN untouched."""

import numpy as np
import pytest
import quadprog
import torch
from torch import nn

import dgsm.gem as gem
from dgsm.gem import (
    GemConfig,
    ProjectionCounters,
    agem_project,
    flat_gradient,
    past_gradients,
    project_gradient,
    trainable_parameters,
    write_flat_gradient,
)
from dgsm.memory import DgsmError


def conflicting_gradients(kind: str, seed: int, t: int = 4, p: int = 60):
    """A current gradient g [P] and past gradients G [t, P] with at least one <g, g_r> < 0."""
    rng = np.random.default_rng(seed)
    if kind == "correlated":
        base = rng.normal(size=p)
        past = base + 0.01 * rng.normal(size=(t, p))
        current = -0.5 * base + rng.normal(size=p)
    else:
        past = rng.normal(size=(t, p))
        current = rng.normal(size=p) - past[0]
    g = torch.tensor(current, dtype=torch.float64)
    G = torch.tensor(past, dtype=torch.float64)
    assert (G @ g < 0).any()
    return g, G


def primal_projection(g: torch.Tensor, G: torch.Tensor) -> np.ndarray:
    """Brute force: min 1/2 ||z - g||^2 s.t. G z >= 0 solved on all P variables by quadprog."""
    p = len(g)
    return quadprog.solve_qp(np.eye(p), g.numpy(), G.numpy().T, np.zeros(len(G)))[0]


@pytest.mark.parametrize("kind", ["random", "correlated"])
@pytest.mark.parametrize("solver", ["daqp", "quadprog"])
def test_projection_matches_the_primal_qp_and_satisfies_every_constraint(kind, solver):
    for seed in range(5):
        g, G = conflicting_gradients(kind, seed)
        projected = project_gradient(g, G, margin=0.0, eps=1e-10, solver=solver)
        expected = primal_projection(g, G)
        scale = float((G * G).sum(1).mean())
        np.testing.assert_allclose(projected.numpy(), expected, atol=1e-5 * np.sqrt(scale))
        assert ((G @ projected).numpy() >= -1e-6 * scale).all()


@pytest.mark.parametrize("kind", ["random", "correlated"])
def test_default_projection_keeps_constraints_up_to_the_regulariser(kind):
    config = GemConfig()
    for seed in range(5):
        g, G = conflicting_gradients(kind, seed)
        projected = project_gradient(g, G)
        weights = np.linalg.lstsq(G.numpy().T, (projected - g).numpy(), rcond=None)[0]
        assert (weights >= config.margin - 1e-6).all()
        scale = float((G * G).sum(1).mean())
        slack = config.eps * scale * weights + 1e-6 * scale
        assert ((G @ projected).numpy() >= -slack).all()


def test_quadprog_and_daqp_agree():
    for kind in ("random", "correlated"):
        g, G = conflicting_gradients(kind, seed=11)
        daqp = project_gradient(g, G, solver="daqp")
        qp = project_gradient(g, G, solver="quadprog")
        np.testing.assert_allclose(daqp.numpy(), qp.numpy(), rtol=1e-6, atol=1e-8)


def test_gradient_returned_unchanged_when_no_constraint_is_violated():
    rng = np.random.default_rng(3)
    G = torch.tensor(rng.normal(size=(3, 20)))
    g = G.sum(0) * 10 + torch.tensor(rng.normal(size=20)) * 0.01
    assert (G @ g >= 0).all()
    counters = ProjectionCounters()
    out = project_gradient(g, G, counters=counters)
    assert out is g
    assert counters == ProjectionCounters(calls=1, projections=0, qp_failures=0)


def test_projection_is_invariant_to_the_gradient_scale():
    g, G = conflicting_gradients("random", seed=5)
    unit = project_gradient(g, G)
    tiny = project_gradient(1e-5 * g, 1e-5 * G)
    np.testing.assert_allclose(tiny.numpy(), 1e-5 * unit.numpy(), rtol=1e-6, atol=1e-14)


@pytest.mark.parametrize("failure", ["none", "raise", "wrong"])
def test_qp_failure_falls_back_to_agem_and_is_counted(monkeypatch, failure):
    def broken_solver(P, q, lb, solver):
        if failure == "raise":
            raise ValueError("forced failure")
        if failure == "wrong":
            return lb * 0.0 + 1e6 * (np.arange(len(lb)) == 0) - 1e6 * (np.arange(len(lb)) == 1)
        return None

    monkeypatch.setattr(gem.qpsolvers, "solve_qp", broken_solver)
    g, G = conflicting_gradients("random", seed=2)
    counters = ProjectionCounters()
    out = project_gradient(g, G, counters=counters)
    assert counters == ProjectionCounters(calls=1, projections=1, qp_failures=1)
    torch.testing.assert_close(out, agem_project(g, G))
    assert float(out @ G.mean(0)) >= -1e-9 * float(G.mean(0).norm() * g.norm())


def test_agem_leaves_a_gradient_that_agrees_with_the_mean_past_gradient():
    g = torch.tensor([1.0, -2.0, 0.5])
    G = torch.tensor([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    out = agem_project(g, G)
    assert float(out @ G.mean(0)) == pytest.approx(0.0, abs=1e-6)
    agreeing = torch.tensor([0.0, 1.0, 0.0])
    assert agem_project(agreeing, G) is agreeing


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [({"solver": "osqp"}, "solver='osqp'"), ({"margin": -1.0}, "margin"), ({"eps": 0.0}, "eps")],
)
def test_bad_settings_raise(kwargs, fragment):
    g, G = conflicting_gradients("random", seed=0)
    with pytest.raises(DgsmError, match=fragment):
        project_gradient(g, G, **kwargs)


def test_mismatched_shapes_raise():
    with pytest.raises(DgsmError, match="G \\[t, P\\]"):
        project_gradient(torch.zeros(5), torch.zeros(2, 4))


class SmallNet(nn.Module):
    """Conv + BatchNorm + output layer, with a frozen embedding to check it is left out."""

    def __init__(self) -> None:
        super().__init__()
        self.frozen = nn.Linear(3, 3)
        self.frozen.requires_grad_(False)
        self.conv = nn.Conv1d(3, 8, 3, padding=1)
        self.norm = nn.BatchNorm1d(8)
        self.out = nn.Linear(8, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.frozen(x.transpose(1, 2)).transpose(1, 2)
        h = torch.relu(self.norm(self.conv(h)))
        return self.out(h.mean(-1))


def test_flat_gradient_covers_every_trainable_parameter_including_the_output_layer():
    torch.manual_seed(0)
    net = SmallNet()
    params = trainable_parameters(net)
    names = [n for n, p in net.named_parameters() if p.requires_grad]
    assert names == [
        "conv.weight",
        "conv.bias",
        "norm.weight",
        "norm.bias",
        "out.weight",
        "out.bias",
    ]
    net(torch.randn(4, 3, 10)).square().mean().backward()
    flat = flat_gradient(params)
    assert flat.shape == (sum(p.numel() for p in params),)
    tail = net.out.weight.numel() + net.out.bias.numel()
    torch.testing.assert_close(
        flat[-tail:], torch.cat([net.out.weight.grad.reshape(-1), net.out.bias.grad])
    )
    write_flat_gradient(params, 2 * flat)
    torch.testing.assert_close(flat_gradient(params), 2 * flat)
    with pytest.raises(DgsmError, match="want"):
        write_flat_gradient(params, flat[:-1])


def test_past_gradients_leave_batchnorm_stats_and_grads_untouched():
    torch.manual_seed(1)
    net = SmallNet().train()
    memories = [torch.randn(6, 3, 10) + shift for shift in (0.0, 3.0)]
    net(torch.randn(6, 3, 10)).sum().backward()
    params = trainable_parameters(net)
    grads_before = flat_gradient(params).clone()
    buffers_before = {n: b.clone() for n, b in net.named_buffers()}
    closures = [lambda m=m: net(m).square().mean() for m in memories]
    G = past_gradients(net, closures)
    for name, buffer in net.named_buffers():
        assert torch.equal(buffer, buffers_before[name]), name
    assert torch.equal(flat_gradient(params), grads_before)
    assert G.shape == (2, sum(p.numel() for p in params))
    for row, memory in zip(G, memories, strict=True):
        reference = SmallNet()
        reference.load_state_dict(net.state_dict())
        reference.train()
        reference(memory).square().mean().backward()
        torch.testing.assert_close(row, flat_gradient(trainable_parameters(reference)))
    assert net.norm.num_batches_tracked.item() == buffers_before["norm.num_batches_tracked"].item()
