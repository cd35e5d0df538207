"""GEM gradient projection (paper, Sec. III-D) over every trainable parameter of a model.

Sign convention. With the past-scenario gradients as the rows of ``G`` ([t, P], g_r as they
are; the paper's G is the negative of this), the projection

    min_z 1/2 ||z - g||^2   s.t.   G z >= 0

has the Lagrangian 1/2 ||z - g||^2 - v^T G z with v >= 0; stationarity gives z = g + G^T v and
the dual is

    min_v 1/2 v^T G G^T v + (G g)^T v   s.t.   v >= 0,    g~ = G^T v + g,

the same problem as the paper's equation with its G = -[g_1 .. g_{c-1}] (both signs flip).
Only past scenarios enter the constraints (the reference code also put the current gradient
among them). As in GEM's published code, the margin gamma is the lower bound of the dual
(v >= gamma), which biases the update towards backward transfer; ``eps`` regularises the
Gram matrix. Unlike GEM, ``eps`` is relative to the mean squared norm of the past gradients,
so the projection does not change when the loss is rescaled (GEM adds an absolute 1e-3, which
swamps the Gram matrix when gradients are small).

If the QP solver fails (or returns an answer that breaks the constraints), the projection
falls back to A-GEM: project g on the half-space of the mean past gradient, and it is counted.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dgsm.errors import DgsmError

QP_SOLVERS = ("daqp", "quadprog")
"""Solvers that solve the small dense GEM dual exactly. OSQP is left out on purpose: at its
default tolerances it returns wrong projections on correlated gradients while reporting success."""


@dataclass(frozen=True)
class GemConfig:
    """Tunables of the projection: GEM's margin (memory strength), regularisation and solver."""

    margin: float = 0.5
    eps: float = 1e-3
    solver: str = "daqp"

    def __post_init__(self) -> None:
        if self.solver not in QP_SOLVERS:
            raise DgsmError(f"GemConfig.solver={self.solver!r} not one of {', '.join(QP_SOLVERS)}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise DgsmError(f"GemConfig.margin={self.margin} must be finite and >= 0")
        if not (np.isfinite(self.eps) and self.eps > 0):
            raise DgsmError(f"GemConfig.eps={self.eps} must be finite and > 0")


@dataclass
class ProjectionCounters:
    """How often ``project_gradient`` was called, changed the gradient, and needed A-GEM."""

    calls: int = 0
    projections: int = 0
    qp_failures: int = 0


class QPFailure(RuntimeError):
    """The QP solver gave no usable solution of the GEM dual."""


def solve_gem_dual(gram: np.ndarray, past_dot_current: np.ndarray, config: GemConfig) -> np.ndarray:
    """The dual solution v [t] (dimensionless weights of the past gradients); QPFailure if none."""
    t = len(past_dot_current)
    scale = float(np.mean(np.diag(gram)))
    gram_unit = gram / scale
    linear_unit = past_dot_current / scale
    hessian = 0.5 * (gram_unit + gram_unit.T) + config.eps * np.eye(t)
    lower = np.full(t, config.margin)
    import qpsolvers  # here, not at import: 0.3 s of every command's start-up otherwise

    try:
        v = qpsolvers.solve_qp(hessian, linear_unit, lb=lower, solver=config.solver)
    except (qpsolvers.QPError, ValueError, ArithmeticError) as error:
        raise QPFailure(f"{config.solver}: {error}") from error
    if v is None or not np.isfinite(v).all():
        raise QPFailure(f"{config.solver} returned no finite solution")
    below_margin = v < config.margin - 1e-9 * (1.0 + config.margin)
    past_dot_projected = linear_unit + gram_unit @ v
    if below_margin.any() or (past_dot_projected < -(config.eps * v + 1e-6)).any():
        raise QPFailure(f"{config.solver} returned a solution that violates the constraints")
    return v


def agem_project(g: torch.Tensor, past: torch.Tensor) -> torch.Tensor:
    """A-GEM: g projected so that it does not oppose the mean past gradient (same units as g)."""
    reference = past.to(torch.float64).mean(dim=0)
    current = g.to(torch.float64)
    dot = torch.dot(current, reference)
    norm_sq = torch.dot(reference, reference)
    if dot >= 0 or norm_sq == 0:
        return g
    return (current - (dot / norm_sq) * reference).to(g.dtype)


def project_gradient(
    g: torch.Tensor,
    G: torch.Tensor,
    margin: float = GemConfig.margin,
    eps: float = GemConfig.eps,
    solver: str = GemConfig.solver,
    counters: ProjectionCounters | None = None,
) -> torch.Tensor:
    """The GEM-projected gradient [P] (g itself when no <g, g_r> < 0), same units as g."""
    config = GemConfig(margin=margin, eps=eps, solver=solver)
    if g.ndim != 1 or G.ndim != 2 or G.shape[1] != g.shape[0]:
        raise DgsmError(
            f"project_gradient: want g [P] and G [t, P], got {tuple(g.shape)} and {tuple(G.shape)}"
        )
    if not (torch.isfinite(g).all() and torch.isfinite(G).all()):
        raise DgsmError("project_gradient: g or G holds non-finite values")
    counters = counters if counters is not None else ProjectionCounters()
    counters.calls += 1
    if G.shape[0] == 0:
        return g
    past = G.to(torch.float64)
    current = g.to(torch.float64)
    past_dot_current = past @ current
    if (past_dot_current >= 0).all():
        return g
    counters.projections += 1
    gram = (past @ past.T).cpu().numpy()
    try:
        v = solve_gem_dual(gram, past_dot_current.cpu().numpy(), config)
    except QPFailure:
        counters.qp_failures += 1
        return agem_project(g, G)
    weights = torch.from_numpy(v).to(device=past.device)
    return (current + past.T @ weights).to(g.dtype)


def trainable_parameters(module: nn.Module) -> list[nn.Parameter]:
    """Every parameter of ``module`` with requires_grad, output layers included, in order."""
    return [p for p in module.parameters() if p.requires_grad]


def flatten_gradients(
    grads: Sequence[torch.Tensor | None], parameters: Sequence[nn.Parameter]
) -> torch.Tensor:
    """One flat vector [P] of per-parameter gradients (zeros where a gradient is None)."""
    return torch.cat(
        [
            (torch.zeros_like(p) if grad is None else grad).reshape(-1)
            for grad, p in zip(grads, parameters, strict=True)
        ]
    )


def flat_gradient(parameters: Sequence[nn.Parameter]) -> torch.Tensor:
    """The parameters' current ``.grad`` as one flat vector [P] (zeros where .grad is None)."""
    return flatten_gradients([p.grad for p in parameters], parameters)


def write_flat_gradient(parameters: Sequence[nn.Parameter], flat: torch.Tensor) -> None:
    """Write a flat gradient [P] into the parameters' ``.grad`` (trainable_parameters order)."""
    total = sum(p.numel() for p in parameters)
    if flat.shape != (total,):
        raise DgsmError(
            f"write_flat_gradient: flat gradient has shape {tuple(flat.shape)}, want ({total},)"
        )
    offset = 0
    for p in parameters:
        piece = flat[offset : offset + p.numel()].view_as(p).to(p.dtype)
        if p.grad is None:
            p.grad = piece.clone()
        else:
            p.grad.copy_(piece)
        offset += p.numel()


@contextmanager
def preserved_buffers(module: nn.Module) -> Iterator[None]:
    """Restore every buffer of ``module`` on exit (BatchNorm running stats and batch counters)."""
    saved = [(buffer, buffer.detach().clone()) for buffer in module.buffers()]
    try:
        yield
    finally:
        with torch.no_grad():
            for buffer, value in saved:
                buffer.copy_(value)


def past_gradients(
    module: nn.Module,
    loss_closures: Sequence[Callable[[], torch.Tensor]],
    parameters: Sequence[nn.Parameter] | None = None,
) -> torch.Tensor:
    """Gradients [t, P] of each past-scenario loss, leaving ``.grad`` and all buffers untouched.

    Each closure runs one batched forward pass of ``module`` over a past scenario's memory and
    returns its scalar loss; the module stays in the mode the caller set.
    """
    parameters = list(parameters) if parameters is not None else trainable_parameters(module)
    rows = []
    with preserved_buffers(module):
        for closure in loss_closures:
            loss = closure()
            grads = torch.autograd.grad(loss, parameters, allow_unused=True)
            rows.append(flatten_gradients(grads, parameters))
    if not rows:
        total = sum(p.numel() for p in parameters)
        return torch.zeros(0, total)
    return torch.stack(rows)


Constrain = Callable[[torch.Tensor], torch.Tensor]
"""Maps a flat update direction [P] to the closest one that keeps the step's constraints."""


class ProjectedAdam(torch.optim.Optimizer):
    """Adam whose final update direction, not only its gradient, keeps the step's constraints.

    Adam moves along m_hat / (sqrt(v_hat) + eps), a per-parameter rescaled average of past
    gradients, so a projected gradient fed to torch's Adam does not give a projected step:
    the parameters may still move against a past scenario's gradient. Here the moments are
    updated with the (projected) gradient as in Adam, and the resulting direction is passed
    through ``constrain`` (the same GEM or A-GEM projection, against the same past gradients)
    before the step, so <direction, g_r> >= 0 holds for the step actually taken.
    """

    def __init__(
        self,
        params,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    @torch.no_grad()
    def step(self, constrain: Constrain | None = None) -> None:  # type: ignore[override]
        """One Adam step; ``constrain`` projects the flat direction of every parameter."""
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            beta1, beta2 = group["betas"]
            directions = []
            for p in params:
                state = self.state[p]
                if not state:
                    state["step"] = 0
                    state["m"] = torch.zeros_like(p)
                    state["v"] = torch.zeros_like(p)
                state["step"] += 1
                state["m"].mul_(beta1).add_(p.grad, alpha=1 - beta1)
                state["v"].mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
                m_hat = state["m"] / (1 - beta1 ** state["step"])
                v_hat = state["v"] / (1 - beta2 ** state["step"])
                directions.append(m_hat / (v_hat.sqrt() + group["eps"]))
            flat = torch.cat([d.flatten() for d in directions])
            if constrain is not None:
                flat = constrain(flat)
            offset = 0
            for p in params:
                p.add_(flat[offset : offset + p.numel()].view_as(p), alpha=-group["lr"])
                offset += p.numel()


OPTIMIZERS = {"sgd": torch.optim.SGD, "adam": ProjectedAdam}
"""The paper trains with SGD, whose step is the projected gradient itself. Adam rescales and
averages gradients, so its step is projected again (``ProjectedAdam``): both keep GEM's and
A-GEM's constraints for the step actually taken."""
