"""``python -m bench train``: its reference stack is the batched model's function, its FLOP
count is the convolutions' and products' own, and a short run reports every figure."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench import train
from dgsm.model import ModelConfig, SocialSTGCNN, future_displacements, model_inputs, scene_nll
from dgsm.precision import native_bf16

ROOT = Path(__file__).resolve().parents[2]


def test_the_reference_stack_computes_the_models_loss_and_gradients_scene_by_scene():
    config = ModelConfig()
    scenes = train.synthetic_scenes(train.BenchConfig(n_scenes=4), config)
    model = SocialSTGCNN(config, seed=3)
    stack = train.ReferenceStack(model)
    model.loss(scenes).backward()
    total = torch.zeros(())
    for s in range(len(scenes)):
        scene = scenes[s].trimmed()
        features, kernel = model_inputs(scene)
        params = stack(features.permute(3, 0, 1, 2), kernel[..., 0])
        target = future_displacements(scene)
        total = total + scene_nll(params, target, torch.ones(1, 5), config.probability_floor)[0]
    (total / len(scenes)).backward()
    assert abs(float(total.detach()) / len(scenes) - float(model.loss(scenes).detach())) < 1e-5
    conv = model.txpcnns[1].weight.grad
    assert torch.allclose(stack.txpcnns[1].weight.grad, conv, atol=1e-5)
    temporal = model.stgcns[0].temporal_conv.weight.grad.view(5, 3, 5).permute(0, 2, 1)
    assert torch.allclose(stack.blocks[0].temporal.weight.grad[..., 0], temporal, atol=1e-5)


def test_the_flop_count_is_the_convolutions_forward_and_twice_that_backward():
    config = ModelConfig()
    scenes = train.synthetic_scenes(train.BenchConfig(n_scenes=8), config)
    flops = train.flops_per_scene(SocialSTGCNN(config), scenes)
    # TXP-CNN: 20->40 then four 40->40 3x3 convolutions over 5 x 5 maps, 2 FLOPs a multiply-add
    forward = 2 * 25 * 9 * 40 * (20 + 4 * 40 + 40)
    assert forward * 3 <= flops <= forward * 3 * 1.02  # the rest: the small graph products


def test_a_short_run_reports_each_precision_against_its_peak_and_the_reference():
    short = train.BenchConfig(validation_steps=8, validation_scenes=128)
    figures = train.measure(seconds=1.0, compiled=False, bench=short)
    assert figures["device"] == "cpu"
    gaps = figures["bf16_val_nll_rel_diffs"]
    assert len(gaps) == len(train.VALIDATION_SEEDS) and len(set(gaps)) == len(gaps)
    assert figures["bf16_val_nll_rel_diff"] == pytest.approx(abs(sum(gaps) / len(gaps)), rel=1e-2)
    assert figures["loss_max_abs_diff"] <= 1e-5 and figures["compared_steps"] >= 3
    assert figures["fp32"]["native"] and figures["bf16"]["native"] == native_bf16("cpu")
    for name in ("fp32", "bf16"):
        part = figures[name]
        assert part["samples_per_s"] > 0 and part["fraction_of_peak"] > 0
        achieved = figures["flops_per_scene"] * part["samples_per_s"] / 1e9
        assert abs(part["achieved_gflops"] - achieved) < 0.2
        if part["native"]:  # an emulated precision's peak and bound are the emulation's
            assert part["fraction_of_peak"] < 1
            # a step runs these convolutions and more, so it cannot beat their time alone
            assert 0 < part["fraction_of_conv_bound"] < 1 and part["conv_bound_speedup"] > 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is there")
def test_a_cuda_run_without_a_gpu_is_one_line_naming_the_option():
    result = subprocess.run(
        [sys.executable, "-m", "bench", "train", "--device", "cuda", "--seconds", "1"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert result.returncode == 2 and not result.stdout
    assert result.stderr.strip().splitlines() == [
        "bench train: error: --device cuda: torch sees no CUDA device here"
    ]
