"""The predictor plug-in point: the shipped predictors, a user's class, and the projection
that GSM and D-GSM give a user's torch model through ``Constraints.backward``."""

import numpy as np
import pytest
import torch

from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.model import Prediction
from dgsm.online import OnlineConfig, OnlineLearner
from dgsm.predictor import (
    PREDICTORS,
    ConstantVelocityPredictor,
    Predictor,
    PredictorSetup,
    make_predictor,
)
from dgsm.trainer import TrainConfig
from tests.dgsm.user_predictor import DriftPredictor


def drifting_windows(n: int, drift_y: float, seed: int) -> list[np.ndarray]:
    """``n`` windows [3, 60, 2]: 6 m/s along x, accelerating sideways at ``drift_y`` m/s^2."""
    rng = np.random.default_rng(seed)
    t = np.arange(60) * 0.1
    windows = []
    for _ in range(n):
        start = rng.uniform(-20, 20, (3, 1, 2))
        path = start + np.stack([6.0 * t, 0.5 * drift_y * t**2], axis=-1)[None]
        windows.append(path.astype(np.float32))
    return windows


def setup(**train) -> PredictorSetup:
    return PredictorSetup(20, 40, 0, "cpu", TrainConfig(**train))


def test_the_shipped_predictors_are_predictors():
    for cls in PREDICTORS.values():
        assert isinstance(cls(setup()), Predictor)


def test_constant_velocity_predicts_the_last_displacement_and_never_learns():
    obs = torch.zeros(1, 2, 20, 2)
    obs[0, 0, :, 0] = torch.arange(20) * 0.5  # 0.5 m a step along x
    scenes = Scenes(obs, torch.zeros(1, 2, 40, 2), torch.tensor([[True, False]]))
    cv = ConstantVelocityPredictor(setup())
    prediction = cv.predict(scenes)
    assert torch.allclose(prediction.mean[0, 0, :, 0], 9.5 + 0.5 * torch.arange(1, 41))
    assert torch.equal(prediction.mean[0, 1], torch.zeros(40, 2))  # padding holds zeros
    assert prediction.samples.shape == (1, 1, 2, 40, 2) and not prediction.sigma.any()
    assert cv.update(scenes, None) is None


def test_a_point_prediction_of_the_wrong_shape_is_refused():
    mask = torch.ones(2, 3, dtype=bool)
    scenes = Scenes(torch.zeros(2, 3, 20, 2), torch.zeros(2, 3, 40, 2), mask)
    with pytest.raises(ValueError, match=r"mean of shape \(2, 40, 2\), want \[2, 3, Tf, 2\]"):
        Prediction.of_paths(torch.zeros(2, 40, 2), scenes)


def test_only_the_social_stgcnn_loads_init_from_weights(tmp_path):
    with pytest.raises(DgsmError, match="only the social-stgcnn predictor loads weights, not cv"):
        make_predictor("cv", setup(init_from=str(tmp_path / "checkpoint.pt")))


def test_a_class_without_update_is_refused_naming_what_is_missing():
    with pytest.raises(DgsmError, match="PredictOnly has no update method"):
        make_predictor("tests.dgsm.user_predictor:PredictOnly", setup())


@pytest.mark.parametrize("strategy", ["gsm", "dgsm"])
def test_a_users_torch_predictor_steps_only_where_no_past_memory_loss_rises(strategy):
    """Scenario a drifts left, b right: b's gradient g on the drift conflicts with a's memory
    gradient g_a, so every step of b is projected; the step's gradient g~ keeps GEM's
    constraint <g~, g_a> >= 0 up to the regulariser (eps = 1e-3 of the conflict)."""
    DriftPredictor.steps.clear()
    train = TrainConfig(strategy=strategy, memory=1000, memory_cl=200, learning_rate=0.05)
    online = OnlineConfig(warmup_windows=2, recent_windows=100, holdout_windows=4)
    learner = OnlineLearner(train, online, predictor=DriftPredictor(setup()))
    for name, drift, seed in (("a", 2.0, 0), ("b", -2.0, 1)):
        learner.begin_scenario(name)
        for window in drifting_windows(30, drift, seed):
            learner.add_window(window, np.ones(3, dtype=bool), holdout=False)
            learner.train_step()
    constrained = [(g, step, past[0]) for g, step, past in DriftPredictor.steps if past]
    assert len(constrained) >= 20 and learner.counters.projections >= 20
    for g, step, g_a in constrained:
        conflict = float(g @ g_a)
        assert conflict < 0
        assert float(step @ g_a) >= 1.001 * train.eps * conflict
    assert learner.train_steps == len(DriftPredictor.steps)


def test_the_learner_predicts_and_checkpoints_with_the_predictor_it_was_given():
    predictor = DriftPredictor(setup())
    predictor.net.drift.data = torch.tensor([0.0, 3.0])
    learner = OnlineLearner(TrainConfig(strategy="vanilla"), OnlineConfig(), predictor=predictor)
    obs = np.zeros((2, 20, 2), dtype=np.float32)
    mean = learner.predict(obs).mean[0]
    assert torch.allclose(mean[:, -1], torch.tensor([0.0, 12.0]))  # 3 m/s for 4 s
    assert torch.equal(learner.state_dict()["model"]["drift"], torch.tensor([0.0, 3.0]))
