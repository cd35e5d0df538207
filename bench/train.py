"""Training throughput against the machine's limit and the reference's own per-scene loop.

Run: ``python -m bench train [--seconds 20] [--json]``.

Measured in one run, on torch's current threads:

- the GEMM peak of each precision (``bench.machine.gemm_gflops``: 2048-square products, smaller
  where a precision has no units of its own, fp32 and bf16), before and after the trainers;
- the model's FLOPs per scene of one training step (forward and backward), counted by
  ``torch.utils.flop_counter`` on one batched step: matrix products and convolutions, the
  work a GEMM peak bounds (elementwise work is not counted);
- the convolution bound of each precision (``conv_seconds_per_step``, the faster of a
  measurement before and one after the trainers): the time a step spends in the TXP-CNN's
  oneDNN convolutions alone, forward and backward, on the step's shapes. It
  caps any step built on these kernels: ``conv_bound_speedup`` is that cap over the
  reference, ``fraction_of_conv_bound`` how close the trainer comes to it;
- batched training (``SocialSTGCNN.loss`` on 128-scene batches, SGD) in fp32 and in bf16
  (``dgsm.precision.autocast``: bf16 matrix products, fp32 weights, loss and gradients):
  samples/s, achieved GFLOP/s (FLOPs per scene x samples/s) and its fraction of the GEMM peak
  of its precision;
- the reference's own loop (``ReferenceStack``): the upstream Social-STGCNN layer stack
  (``Conv2d``, the einsum graph product, ``BatchNorm2d``, ``nn.PReLU``) with the same weights,
  one unpadded scene per forward, no masks, graph kernels precomputed as the reference's data
  loader does, each scene's loss the reference's own bivariate loss in plain ops
  (``reference_loss``), 128 scene losses summed per step, fp32 (the reference has no other);
- the same batched trainers with ``torch.compile`` of the loss (``*_compiled``: inductor fuses
  the elementwise work between the convolutions; the trainers do not compile, as batches of
  other agent counts would each compile again), their losses against the reference's
  (``compiled_loss_max_abs_diff``) and the warm-up time, compilation included;
- ``native`` per trainer: whether the device multiplies its precision in hardware
  (``dgsm.precision.native_bf16``). Where it does not (bf16 on a CPU without AVX-512: about
  1 GFLOP/s, emulated), the GEMM peak and the convolution bound of that precision are the
  emulation's, which a step that does part of its work in fp32 beats (3.8x the "peak" on a
  2-core AVX2 EPYC): they bound only native precisions;
- the accuracy guard ``bf16_val_nll_rel_diff``: the held-out NLL of bf16 training against
  fp32's after the same ``BenchConfig.validation_steps`` (40) steps, NLL_bf16 / NLL_fp32 - 1
  for each of ``VALIDATION_SEEDS`` (data and weights; ``bf16_val_nll_rel_diffs``) and the
  magnitude of their mean (target: within 2 %). The NLL falls steeply over those steps, so one
  seed's figure is as much the drift between two trajectories as precision (bf16 comes out
  ahead about as often as behind); the mean over seeds is what a systematic loss of accuracy
  would move.

The trainers start from the same weights, see the same batches of the same synthetic scenes and
take turns (each trainer's timed steps add up to about the same wall time), so load from other
processes hits them alike. ``loss_max_abs_diff`` compares the fp32 batched losses with the
reference's step by step: one batched step moves the weights as 128 one-scene passes do.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from bench.machine import gemm_gflops, synchronize
from dgsm.data import Scenes
from dgsm.model import (
    ModelConfig,
    SocialSTGCNN,
    future_displacements,
    model_inputs,
)
from dgsm.precision import autocast, native_bf16
from simloop.errors import SimloopError

BATCH_SIZE = 128
"""Scenes per step: the paper's batch size (``TrainConfig.batch_size``)."""
LEARNING_RATE = 0.001
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}
VALIDATION_LR = 0.003
"""The accuracy guard's learning rate (its steps: ``BenchConfig.validation_steps``)."""
VALIDATION_SEEDS = (0, 1, 2)
"""Seeds of the accuracy guard's data and weights."""


@dataclass(frozen=True)
class BenchConfig:
    """Synthetic data and schedule of the benchmark."""

    n_scenes: int = 2048
    n_agents: int = 5
    speed_range: tuple[float, float] = (3.0, 15.0)
    yaw_rate_std: float = 0.05
    position_noise: float = 0.05
    spread: float = 30.0
    dt: float = 0.1
    warmup_steps: int = 2
    seed: int = 0
    validation_steps: int = 40
    """The accuracy guard's Adam steps: enough to move the NLL well below its start."""
    validation_scenes: int = 512
    """The accuracy guard's held-out scenes."""


def synthetic_scenes(config: BenchConfig, model: ModelConfig) -> Scenes:
    """Seeded scenes of vehicles on gently curving paths with position noise, metres."""
    rng = np.random.default_rng(config.seed)
    shape = (config.n_scenes, config.n_agents)
    frames = model.obs_frames + model.fut_frames
    start = rng.uniform(-config.spread, config.spread, (*shape, 1, 2))
    heading0 = rng.uniform(-np.pi, np.pi, (*shape, 1))
    yaw_rate = rng.normal(0.0, config.yaw_rate_std, (*shape, 1))
    speed = rng.uniform(*config.speed_range, (*shape, 1))
    heading = heading0 + yaw_rate * np.arange(frames)
    step = speed[..., None] * config.dt * np.stack((np.cos(heading), np.sin(heading)), -1)
    positions = start + np.cumsum(step, axis=2)
    positions += rng.normal(0.0, config.position_noise, positions.shape)
    mask = np.ones(shape, dtype=bool)
    return Scenes.from_positions(positions.astype(np.float32), mask, model.obs_frames)


class _ReferenceBlock(nn.Module):
    """One ST-GCNN layer as the reference builds it: 1x1 ``Conv2d``, the einsum graph product,
    ``BatchNorm2d``, ``nn.PReLU``, the (k, 1) temporal ``Conv2d``, ``BatchNorm2d``, and a
    residual 1x1 ``Conv2d`` with ``BatchNorm2d``; on [1, C, T, A]."""

    def __init__(self, block) -> None:
        super().__init__()
        out_channels, in_channels = block.graph_conv.weight.shape
        taps = block.taps
        self.conv = nn.Conv2d(in_channels, out_channels, 1)
        self.norm_in = nn.BatchNorm2d(out_channels, block.norm_in.eps, block.norm_in.momentum)
        self.prelu_in = nn.PReLU()
        self.temporal = nn.Conv2d(out_channels, out_channels, (taps, 1), padding=(taps // 2, 0))
        self.norm_out = nn.BatchNorm2d(out_channels, block.norm_out.eps, block.norm_out.momentum)
        self.residual = None
        if block.residual_conv is not None:
            self.residual = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1),
                nn.BatchNorm2d(out_channels, block.residual_norm.eps, block.residual_norm.momentum),
            )
        self.prelu_out = nn.PReLU()
        with torch.no_grad():
            self.conv.weight.copy_(block.graph_conv.weight[:, :, None, None])
            self.conv.bias.copy_(block.graph_conv.bias)
            stacked = block.temporal_conv.weight.view(out_channels, taps, out_channels)
            self.temporal.weight.copy_(stacked.permute(0, 2, 1)[..., None])
            self.temporal.bias.copy_(block.temporal_conv.bias)
            pairs = [(self.norm_in, block.norm_in), (self.norm_out, block.norm_out)]
            pairs += [(self.prelu_in, block.prelu_in), (self.prelu_out, block.prelu_out)]
            if self.residual is not None:
                self.residual[0].weight.copy_(block.residual_conv.weight[:, :, None, None])
                self.residual[0].bias.copy_(block.residual_conv.bias)
                pairs.append((self.residual[1], block.residual_norm))
            for mine, theirs in pairs:
                for name, value in theirs.state_dict().items():
                    getattr(mine, name).copy_(value)

    def forward(self, x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
        residual = x if self.residual is None else self.residual(x)
        h = torch.einsum("nctv,tvw->nctw", self.conv(x), kernel)
        h = self.norm_out(self.temporal(self.prelu_in(self.norm_in(h))))
        return self.prelu_out(h + residual)


class ReferenceStack(nn.Module):
    """The reference's Social-STGCNN layer stack for one unpadded scene, with the weights of a
    ``paper`` SocialSTGCNN (the same function: the real transposes the paper describes).
    ``forward(features [1, 2, To, A], kernel [To, A, A])`` gives raw Gaussian parameters
    [1, A, Tf, 5]."""

    def __init__(self, model: SocialSTGCNN) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(_ReferenceBlock(block) for block in model.stgcns)
        self.txpcnns = nn.ModuleList()
        self.prelus = nn.ModuleList()
        for conv, prelu in zip(model.txpcnns, model.txp_prelus, strict=True):
            self.txpcnns.append(_copied_conv(conv))
            self.prelus.append(nn.PReLU())
            with torch.no_grad():
                self.prelus[-1].weight.copy_(prelu.weight)
        self.output = _copied_conv(model.txp_output)

    def forward(self, features: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
        x = features
        for block in self.blocks:
            x = block(x, kernel)
        x = x.permute(0, 2, 1, 3)
        x = self.prelus[0](self.txpcnns[0](x))
        for conv, prelu in zip(self.txpcnns[1:], self.prelus[1:], strict=True):
            x = prelu(conv(x)) + x
        return self.output(x).permute(0, 3, 1, 2)


def reference_loss(params: torch.Tensor, target: torch.Tensor, floor: float) -> torch.Tensor:
    """The reference's bivariate loss of one scene, as its code computes it: the density of
    each step's displacement ``target`` [1, A, Tf, 2] under ``params`` [1, A, Tf, 5] (sigma =
    exp, rho = tanh) in plain ops, clamped at ``floor``, -log, averaged. Kept here, apart from
    the model's own loss, so that the baseline does not move when the model's code does."""
    dx = target[..., 0] - params[..., 0]
    dy = target[..., 1] - params[..., 1]
    sx, sy = torch.exp(params[..., 2]), torch.exp(params[..., 3])
    rho = torch.tanh(params[..., 4])
    sxsy = sx * sy
    z = (dx / sx) ** 2 + (dy / sy) ** 2 - 2 * (rho * dx * dy / sxsy)
    one_minus_rho2 = 1 - rho**2
    density = torch.exp(-z / (2 * one_minus_rho2)) / (2 * math.pi * sxsy * one_minus_rho2.sqrt())
    return -torch.log(torch.clamp(density, min=floor)).mean()


def _copied_conv(conv: nn.Conv2d) -> nn.Conv2d:
    """A plain ``Conv2d`` (contiguous weights) with ``conv``'s shape and weights."""
    copy = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, padding=conv.padding)
    with torch.no_grad():
        copy.weight.copy_(conv.weight)
        copy.bias.copy_(conv.bias)
    return copy


class _TimedTrainer:
    """One trainer's step function with its losses and the time spent in timed steps."""

    def __init__(self, step: Callable[[int], float]) -> None:
        self.step = step
        self.losses: list[float] = []
        self.seconds = 0.0
        self.timed_steps = 0

    def run(self, timed: bool) -> None:
        start = time.perf_counter()
        self.losses.append(self.step(len(self.losses)))
        if timed:
            self.seconds += time.perf_counter() - start
            self.timed_steps += 1

    def samples_per_s(self) -> float:
        return self.timed_steps * BATCH_SIZE / max(self.seconds, 1e-12)


def flops_per_scene(model: SocialSTGCNN, batch: Scenes) -> float:
    """FLOPs of one training step per scene (forward and backward, matrix products and
    convolutions), counted on one step over ``batch``; the model's gradients are cleared."""
    with FlopCounterMode(display=False) as counter:
        model.loss(batch).backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / len(batch)


def conv_seconds_per_step(
    model: SocialSTGCNN, n_agents: int, dtype: torch.dtype, repeats: int = 20
) -> float:
    """Seconds one training step of ``BATCH_SIZE`` scenes spends in the TXP-CNN's convolutions
    alone (forward and all three backward products of each, in the step's precision; the
    output layer in fp32 as ``SocialSTGCNN`` runs it), on random maps of the step's shapes:
    the fastest repeat. No step that runs these convolutions can be faster."""
    cfg = model.config
    convs = [*model.txpcnns, model.txp_output]
    maps = []
    for i, conv in enumerate(convs):
        kind = dtype if i < len(model.txpcnns) else torch.float32
        x = torch.randn(BATCH_SIZE, conv.in_channels, cfg.output_size, n_agents)
        x = x.to(model.device, kind)
        maps.append(x.contiguous(memory_format=torch.channels_last))
    grads = [
        torch.ones_like(x[:, :1])
        .expand(-1, conv.out_channels, -1, -1)
        .contiguous(memory_format=torch.channels_last)
        for conv, x in zip(convs, maps, strict=True)
    ]

    weights = [
        (conv.weight.detach().to(x.dtype).requires_grad_(), conv.bias.detach().to(x.dtype))
        for conv, x in zip(convs, maps, strict=True)
    ]
    for x, (_, bias) in zip(maps, weights, strict=True):
        x.requires_grad_()
        bias.requires_grad_()

    def step() -> None:  # autograd: one convolution_backward each, all three gradients
        for conv, x, (weight, bias), grad in zip(convs, maps, weights, grads, strict=True):
            x.grad = weight.grad = bias.grad = None  # written, not accumulated, as a step's
            F.conv2d(x, weight, bias, padding=conv.padding).backward(grad)

    step()
    best = math.inf
    for _ in range(repeats):
        synchronize(model.device)
        start = time.perf_counter()
        step()
        synchronize(model.device)
        best = min(best, time.perf_counter() - start)
    return best


def measure(
    seconds: float = 20.0,
    threads: int | None = None,
    compiled: bool = True,
    device: str = "cpu",
    bench: BenchConfig | None = None,
) -> dict:
    """The figures of the module docstring; ``threads`` sets torch's intra-op threads for the
    run (None keeps the current setting); ``compiled``: measure the compiled trainers too;
    ``device``: where every trainer, the reference and the GEMM peak run; ``bench``: the data
    and schedule (default ``BenchConfig()``)."""
    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise SimloopError(f"--device {device}: torch sees no CUDA device here")
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _measure(seconds, compiled, device, bench or BenchConfig())
    finally:
        torch.set_num_threads(previous_threads)


def _batched_trainer(
    model: SocialSTGCNN, batches: list[Scenes], dtype: torch.dtype, compiled: bool = False
):
    optimizer = torch.optim.SGD(model.parameters(), lr=LEARNING_RATE)
    loss_of = torch.compile(model.loss, dynamic=False) if compiled else model.loss

    def step(i: int) -> float:
        optimizer.zero_grad()
        with autocast(dtype, model.device):
            loss = loss_of(batches[i % len(batches)])
        loss.backward()
        optimizer.step()
        return loss.item()

    return _TimedTrainer(step)


def _reference_trainer(model: SocialSTGCNN, batches: list[Scenes], floor: float):
    stack = ReferenceStack(model).to(model.device)
    optimizer = torch.optim.SGD(stack.parameters(), lr=LEARNING_RATE)
    inputs = []
    for batch in batches:  # the reference's data loader: kernels made once, scene by scene
        items = []
        for s in range(len(batch)):
            scene = batch[s].trimmed()
            features, kernel = model_inputs(scene)
            items.append(
                (features.permute(3, 0, 1, 2), kernel[..., 0], future_displacements(scene))
            )
        inputs.append(items)

    def step(i: int) -> float:
        optimizer.zero_grad()
        total = torch.zeros((), device=model.device)
        for features, kernel, target in inputs[i % len(inputs)]:
            params = stack(features, kernel)
            total = total + reference_loss(params, target, floor)
        loss = total / BATCH_SIZE
        loss.backward()
        optimizer.step()
        return loss.item()

    return _TimedTrainer(step)


def validation_gap(
    config: ModelConfig, bench: BenchConfig, batches: list[Scenes], device: str = "cpu"
) -> float:
    """NLL_bf16 / NLL_fp32 - 1 on ``bench.validation_scenes`` held-out scenes after the same
    ``bench.validation_steps`` steps (Adam, from the same weights, on the same batches), each
    model evaluated in its precision."""
    held_out = replace(bench, n_scenes=bench.validation_scenes, seed=bench.seed + 1)
    held_out = synthetic_scenes(held_out, config)
    held_out = held_out.to(device)
    nll = {}
    for name, dtype in PRECISIONS.items():
        model = SocialSTGCNN(config, seed=bench.seed, device=device)
        optimizer = torch.optim.Adam(model.parameters(), lr=VALIDATION_LR)
        for i in range(bench.validation_steps):
            optimizer.zero_grad()
            with autocast(dtype, model.device):
                loss = model.loss(batches[i % len(batches)])
            loss.backward()
            optimizer.step()
        with torch.no_grad(), autocast(dtype, model.device):
            nll[name] = float(model.loss(held_out))
    return nll["bf16"] / nll["fp32"] - 1


def _measure(seconds: float, compiled: bool, device: str, bench: BenchConfig) -> dict:
    logging.getLogger("torch._dynamo").setLevel(logging.ERROR)  # graph-break notes, not faults
    load_before = os.getloadavg()[0]
    config = ModelConfig()
    peaks_before = {name: gemm_gflops(dtype, device=device) for name, dtype in PRECISIONS.items()}
    convs = SocialSTGCNN(config, seed=bench.seed, device=device)
    conv_before = {
        name: conv_seconds_per_step(convs, bench.n_agents, dtype)
        for name, dtype in PRECISIONS.items()
    }
    scenes = synthetic_scenes(bench, config).to(device)
    batches = list(scenes.minibatches(BATCH_SIZE, bench.seed, drop_last=True))
    flops = flops_per_scene(SocialSTGCNN(config, seed=bench.seed, device=device), batches[0])
    trainers = {
        f"{name}{suffix}": _batched_trainer(
            SocialSTGCNN(config, seed=bench.seed, device=device),
            batches,
            dtype,
            compiled=bool(suffix),
        )
        for suffix in (("", "_compiled") if compiled else ("",))
        for name, dtype in PRECISIONS.items()
    }
    reference = _reference_trainer(
        SocialSTGCNN(config, seed=bench.seed, device=device), batches, config.probability_floor
    )
    compile_started = time.perf_counter()
    for trainer in (reference, *trainers.values()):
        for _ in range(bench.warmup_steps):
            trainer.run(timed=False)
    warm_seconds = time.perf_counter() - compile_started
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        reference.run(timed=True)
        for trainer in trainers.values():
            while trainer.seconds < reference.seconds:
                trainer.run(timed=True)
    peaks_after = {name: gemm_gflops(dtype, device=device) for name, dtype in PRECISIONS.items()}
    conv_bound = {  # the machine at its best, as for the peaks
        name: min(conv_before[name], conv_seconds_per_step(convs, bench.n_agents, dtype))
        for name, dtype in PRECISIONS.items()
    }
    reference_rate = reference.samples_per_s()
    fp32 = trainers["fp32"]
    common = min(len(reference.losses), len(fp32.losses))
    diff = np.abs(np.subtract(fp32.losses[:common], reference.losses[:common]))
    figures: dict = {
        "flops_per_scene": round(flops),
        "reference_samples_per_s": round(reference_rate, 1),
        "loss_max_abs_diff": float(diff.max()),
        "compared_steps": common,
    }
    for name, trainer in trainers.items():
        rate = trainer.samples_per_s()
        achieved = flops * rate / 1e9
        precision = name.removesuffix("_compiled")
        peak = max(peaks_before[precision], peaks_after[precision])  # the machine at its best
        figures[name] = {
            "native": precision == "fp32" or native_bf16(device),
            "samples_per_s": round(rate, 1),
            "speedup_vs_reference": round(rate / reference_rate, 2),
            "achieved_gflops": round(achieved, 1),
            "gemm_peak_gflops": round(peak, 1),
            "fraction_of_peak": round(achieved / peak, 4),
            "conv_seconds_per_step": round(conv_bound[precision], 5),
            "conv_bound_speedup": round(BATCH_SIZE / conv_bound[precision] / reference_rate, 2),
            "fraction_of_conv_bound": round(rate * conv_bound[precision] / BATCH_SIZE, 4),
            "final_loss": round(trainer.losses[-1], 5),
        }
    both = min(len(trainers["bf16"].losses), len(fp32.losses)) - 1
    relative = abs(trainers["bf16"].losses[both] / fp32.losses[both] - 1)
    figures["bf16_loss_rel_diff"] = float(f"{relative:.3g}")
    if compiled:
        fused = trainers["fp32_compiled"]
        both = min(len(fused.losses), len(reference.losses))
        figures["compiled_loss_max_abs_diff"] = float(
            np.abs(np.subtract(fused.losses[:both], reference.losses[:both])).max()
        )
    figures["warm_up_seconds"] = round(warm_seconds, 1)
    gaps = []
    for seed in VALIDATION_SEEDS:
        seeded = replace(bench, seed=seed)
        data = synthetic_scenes(seeded, config).to(device)
        gaps.append(
            validation_gap(
                config, seeded, list(data.minibatches(BATCH_SIZE, seed, drop_last=True)), device
            )
        )
    figures["bf16_val_nll_rel_diff"] = float(f"{abs(sum(gaps) / len(gaps)):.3g}")
    figures["bf16_val_nll_rel_diffs"] = [float(f"{gap:.3g}") for gap in gaps]
    figures |= {
        "gemm_peak_gflops_before": {k: round(v, 1) for k, v in peaks_before.items()},
        "gemm_peak_gflops_after": {k: round(v, 1) for k, v in peaks_after.items()},
        "device": device,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": [load_before, os.getloadavg()[0]],
    }
    return figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--device``: where the trainers, the reference and the GEMM peak run."""
    parser.add_argument("--device", default="cpu", help="torch device: cpu or cuda (default cpu)")


def run(args: argparse.Namespace) -> dict:
    """``python -m bench train``: the figures of ``measure`` with the given time budget."""
    return measure(args.seconds if args.seconds is not None else 20.0, device=args.device)
