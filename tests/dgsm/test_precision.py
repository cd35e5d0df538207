"""bf16 on the matrix units: GEM's constraint still holds, the loss stays within 2 % of fp32's
after the same steps, and ``auto`` picks bf16 only where the CPU multiplies it natively."""

import pytest
import torch

from bench.train import BenchConfig, synthetic_scenes
from dgsm import precision
from dgsm.errors import DgsmError
from dgsm.gem import flat_gradient, trainable_parameters
from dgsm.model import ModelConfig
from dgsm.predictor import Constraints, PredictorSetup, StgcnnPredictor
from dgsm.strategies import Strategy, make_strategy
from dgsm.trainer import TrainConfig
from tests.dgsm.test_strategies import (
    BATCH,
    MEMORIES,
    SLACK,
    _context,
    _cosines,
    _gradient,
    learned_past,  # noqa: F401 - the fixture behind ``model``
    model,  # noqa: F401 - a fixture
)


def test_gsm_projects_the_bf16_gradient_against_the_bf16_memory_gradients(model):  # noqa: F811
    with precision.autocast(torch.bfloat16, "cpu"):
        g = _gradient(model, model.loss(BATCH))
        G = torch.stack([_gradient(model, model.loss(m)) for m in MEMORIES])
        assert _cosines(G, g).min() < -0.1  # a real conflict, in bf16 too
        ctx = _context(MEMORIES)
        model.zero_grad(set_to_none=True)
        make_strategy("gsm").backward(model, BATCH, ctx)
    projected = flat_gradient(trainable_parameters(model))
    assert projected.dtype == torch.float32 and ctx.counters.projections == 1
    assert _cosines(G, projected).min() >= -SLACK


def _trained(name: str, batches) -> StgcnnPredictor:
    cfg = TrainConfig(precision=name, optimizer="adam", learning_rate=0.003)
    predictor = StgcnnPredictor(PredictorSetup(20, 40, 0, "cpu", cfg))
    strategy = Strategy()
    for batch in batches:
        predictor.update(batch, Constraints(strategy, _context([])))
    return predictor


def test_bf16_reaches_a_validation_nll_within_two_percent_of_fp32_after_the_same_steps():
    scenes = synthetic_scenes(BenchConfig(n_scenes=1280), ModelConfig())
    train, val = scenes[:1024], scenes[1024:]
    batches = list(train.minibatches(128, 0)) * 4
    fp32, bf16 = _trained("fp32", batches), _trained("bf16", batches)
    start = _trained("fp32", []).validation_loss(val)
    nll = {"fp32": fp32.validation_loss(val), "bf16": bf16.validation_loss(val)}
    assert nll["fp32"] < start - 0.3  # it learnt: the comparison is not of two untrained models
    assert abs(nll["bf16"] / nll["fp32"] - 1) <= 0.02
    assert bf16.dtype == torch.bfloat16 and fp32.dtype == torch.float32


@pytest.mark.parametrize(
    "flags, expected", [("fpu sse2 avx512f amx_bf16 amx_tile", "bf16"), ("fpu sse2 avx2", "fp32")]
)
def test_auto_is_bf16_only_on_a_cpu_with_native_bf16(tmp_path, monkeypatch, flags, expected):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
    monkeypatch.setattr(precision, "CPUINFO", cpuinfo)
    assert precision.resolve_precision("auto", "cpu") == expected
    assert precision.resolve_precision("fp32", "cpu") == "fp32"
    with pytest.raises(DgsmError, match="option precision 'fp16' not one of auto, fp32, bf16"):
        TrainConfig(precision="fp16")


def test_a_compiled_model_gives_the_eager_models_loss_and_gradients():
    scenes = synthetic_scenes(BenchConfig(n_scenes=64), ModelConfig())
    made = [
        StgcnnPredictor(PredictorSetup(20, 40, 0, "cpu", TrainConfig(compile=compiled)))
        for compiled in (False, True)
    ]
    losses, grads = [], []
    for predictor in made:
        loss = predictor.model.loss(scenes)
        loss.backward()
        losses.append(float(loss.detach()))
        grads.append(flat_gradient(trainable_parameters(predictor.model)))
    assert abs(losses[0] - losses[1]) < 1e-5
    assert torch.allclose(grads[0], grads[1], atol=1e-5)
    assert set(made[1].state_dict()) == set(made[0].state_dict())  # checkpoints unchanged
