"""The demo's pretrained start loads into today's model and is not constant velocity."""

import numpy as np
import torch

from dgsm.data import Scenes
from dgsm.divergence import DivergenceConfig
from dgsm.metrics import constant_velocity
from dgsm.model import ModelConfig, SocialSTGCNN
from dgsm.predictor import load_model_weights
from simloop import demo
from simloop.cli import build_parser


def test_shipped_weights_load_into_the_cv_residual_model_and_moved_off_constant_velocity():
    model = SocialSTGCNN(ModelConfig(variant="cv-residual"))
    load_model_weights(demo.PRETRAINED, model)
    recipe = torch.load(demo.PRETRAINED, map_location="cpu", weights_only=False)["recipe"]
    assert recipe == "simloop " + " ".join(demo.PRETRAIN_ARGS)
    t = np.arange(60)[None, None, :, None] * 0.1
    heading = np.array([0.0, 0.5, 2.0])[None, :, None, None]
    direction = np.concatenate([np.cos(heading), np.sin(heading)], axis=-1)
    positions = (
        np.array([[0.0, 0.0], [20.0, 5.0], [-15.0, 30.0]])[None, :, None] + 8 * t * direction
    )
    scenes = Scenes.from_positions(positions.astype(np.float32), np.ones((1, 3), bool))
    mean = model.predict(scenes, k=0).mean
    assert (mean - constant_velocity(scenes.obs, scenes.fut_frames)).abs().max() > 0.05


def test_demo_defaults_come_from_the_demo_spec():
    args = build_parser().parse_args(["demo"])
    assert args.init_from == demo.PRETRAINED
    assert args.seconds_per_scenario == demo.SECONDS_PER_SCENARIO
    assert (args.optimizer, args.lr, args.train_every, args.memory_cl) == (
        demo.OPTIMIZER,
        demo.LEARNING_RATE,
        demo.TRAIN_EVERY,
        demo.MEMORY_CL,
    )
    divergence = DivergenceConfig()
    assert (args.mdn_epochs, args.divergence_repeats) == (divergence.epochs, divergence.repeats)
    assert args.min_cases == 6000
    run = build_parser().parse_args(["run", "--stream", "x:y", "--out", "o"])
    assert run.init_from is None and run.min_cases == 6000
    assert build_parser().parse_args(["demo", "--init-from", "none"]).init_from is None
