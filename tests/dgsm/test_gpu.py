"""The GPU path: the learner on ``--device cuda`` in bf16 (skipped without a CUDA device)."""

import pytest
import torch

from dgsm.gem import flat_gradient, trainable_parameters
from dgsm.predictor import Constraints, PredictorSetup, StgcnnPredictor
from dgsm.strategies import make_strategy
from dgsm.trainer import TrainConfig
from tests.dgsm.test_strategies import BATCH, MEMORIES, _context, _cosines

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def test_a_bf16_gsm_step_on_the_gpu_keeps_the_projection_and_fp32_weights():
    cfg = TrainConfig(device="cuda", precision="auto", strategy="gsm")
    predictor = StgcnnPredictor(PredictorSetup(8, 12, 0, "cuda", cfg))
    memories = [m.to("cuda") for m in MEMORIES]
    batch = BATCH.to("cuda")
    loss = predictor.update(batch, Constraints(make_strategy("gsm"), _context(memories)))
    assert predictor.dtype == torch.bfloat16 and loss == loss
    model = predictor.model
    params = trainable_parameters(model)
    assert all(p.dtype == torch.float32 and p.device.type == "cuda" for p in params)
    with torch.autocast("cuda", dtype=torch.bfloat16):
        model.zero_grad(set_to_none=True)
        make_strategy("gsm").backward(model, batch, _context(memories))
        grads = [torch.autograd.grad(model.loss(m), params) for m in memories]
    G = torch.stack([torch.cat([g.reshape(-1) for g in row]) for row in grads])
    assert _cosines(G, flat_gradient(params)).min() >= -1e-2
