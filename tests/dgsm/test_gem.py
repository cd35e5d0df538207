"""GEM projection: constraints hold, matches the primal QP, fallbacks counted, BN untouched."""

import numpy as np
import pytest
import qpsolvers
import quadprog
import torch
from torch import nn

import dgsm.gem as gem
from dgsm.errors import DgsmError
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

    monkeypatch.setattr(qpsolvers, "solve_qp", broken_solver)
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


def test_counters_add_up_over_calls_and_failures(monkeypatch):
    g, G = conflicting_gradients("random", seed=4)
    counters = ProjectionCounters()
    for _ in range(2):
        project_gradient(g, G, counters=counters)
    project_gradient(G[0], G[:1], counters=counters)  # agrees with its only constraint
    assert counters == ProjectionCounters(calls=3, projections=2, qp_failures=0)
    monkeypatch.setattr(qpsolvers, "solve_qp", lambda P, q, lb, solver: None)
    for _ in range(2):
        project_gradient(g, G, counters=counters)
    assert counters == ProjectionCounters(calls=5, projections=4, qp_failures=2)


def test_one_past_gradient_is_projected_onto_its_half_space():
    # g = (1, -1), g_1 = (0, 1): <g, g_1> = -1 < 0. The dual weight is at least the margin 0.5
    # and the unregularised optimum -<g, g_1> / |g_1|^2 = 1, so v ~ 1 and g~ ~ g + v g_1 = (1, 0)
    # (eps 1e-3 on the unit Gram matrix 1 pulls v to 1 / 1.001).
    g = torch.tensor([1.0, -1.0], dtype=torch.float64)
    G = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    out = project_gradient(g, G)
    np.testing.assert_allclose(out.numpy(), [1.0, -1.0 + 1 / 1.001], atol=1e-9)


def test_a_gradient_orthogonal_to_every_past_one_is_returned_as_it_is():
    g = torch.tensor([1.0, 0.0, 0.0])
    G = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
    counters = ProjectionCounters()
    assert project_gradient(g, G, counters=counters) is g
    assert agem_project(g, G) is g
    assert counters.projections == 0


def test_without_past_gradients_nothing_is_projected():
    g = torch.tensor([1.0, -2.0])
    counters = ProjectionCounters()
    assert project_gradient(g, torch.zeros(0, 2), counters=counters) is g
    assert counters == ProjectionCounters(calls=1, projections=0, qp_failures=0)
    assert agem_project(g, torch.zeros(1, 2)) is g  # a zero reference gradient constrains nothing


def test_messages_name_the_problem():
    with pytest.raises(DgsmError, match=r"^GemConfig.solver='osqp' not one of daqp, quadprog$"):
        GemConfig(solver="osqp")
    with pytest.raises(DgsmError, match=r"^project_gradient: g or G holds non-finite values$"):
        project_gradient(torch.tensor([1.0, float("nan")]), torch.ones(1, 2))
    with pytest.raises(DgsmError, match=r"^project_gradient: g or G holds non-finite values$"):
        project_gradient(torch.ones(2), torch.tensor([[1.0, float("inf")]]))
    with pytest.raises(DgsmError, match="want g"):
        project_gradient(torch.zeros(2, 2), torch.zeros(1, 2))


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        ("raise", "daqp: forced"),
        ("none", "daqp returned no finite solution"),
        ("below margin", "violates the constraints"),
        ("breaks a constraint", "violates the constraints"),
    ],
)
def test_an_unusable_dual_solution_is_a_qp_failure_naming_the_solver(monkeypatch, answer, message):
    # Unit Gram matrix, <g_r, g> = (-1, 1): the projected dot products are (-1 + v_1, 1 + v_2),
    # so v = (1, 0.5) keeps both constraints at the margin 0.5 (the honest answer), v = (0.5,
    # 0.5) leaves -0.5 < 0 and v = (1, 0.4) keeps them but with v_2 below the margin.
    def solver(P, q, lb, solver):
        if answer == "raise":
            raise ValueError("forced")
        return {
            "none": None,
            "below margin": np.array([1.0, 0.4]),
            "breaks a constraint": np.array([0.5, 0.5]),
        }[answer]

    monkeypatch.setattr(qpsolvers, "solve_qp", solver)
    with pytest.raises(gem.QPFailure, match=message):
        gem.solve_gem_dual(np.eye(2), np.array([-1.0, 1.0]), GemConfig())
    monkeypatch.setattr(qpsolvers, "solve_qp", lambda P, q, lb, solver: np.array([1.0, 0.5]))
    np.testing.assert_allclose(
        gem.solve_gem_dual(np.eye(2), np.array([-1.0, 1.0]), GemConfig()), [1.0, 0.5]
    )


def test_a_flat_gradient_is_written_in_each_parameters_dtype_even_without_a_grad():
    net = nn.Linear(2, 1)
    params = trainable_parameters(net)
    assert all(p.grad is None for p in params)
    write_flat_gradient(params, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert net.weight.grad.dtype == torch.float32
    np.testing.assert_allclose(net.weight.grad.numpy(), [[1.0, 2.0]])
    np.testing.assert_allclose(net.bias.grad.numpy(), [3.0])


def test_past_gradients_of_no_closure_and_of_unused_parameters_are_zero():
    net = SmallNet()
    params = trainable_parameters(net)
    total = sum(p.numel() for p in params)
    assert past_gradients(net, [], params).shape == (0, total)
    assert past_gradients(net, []).shape == (0, total)
    x = torch.randn(4, 3, 5)
    rows = past_gradients(net, [lambda: net.conv(x).sum()])
    out_size = net.out.weight.numel() + net.out.bias.numel()
    assert rows.shape == (1, total) and rows[0, -out_size:].abs().max() == 0
    assert rows[0, :-out_size].abs().max() > 0
