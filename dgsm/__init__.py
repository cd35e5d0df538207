"""dgsm: the continual learner (Social-STGCNN, scenario memory, divergence, GEM-style projection).

Its public names load on first use (``dgsm.NAME``), so importing one submodule stays light.
"""

import importlib

__all__ = [
    "ConstantVelocityPredictor",
    "Constraints",
    "ContinualRunner",
    "DgsmError",
    "DivergenceConfig",
    "MODEL_VARIANTS",
    "ModelConfig",
    "ONLINE_TRAINING",
    "OfflineMetrics",
    "OnlineConfig",
    "PREDICTORS",
    "Prediction",
    "Predictor",
    "PredictorSetup",
    "STRATEGIES",
    "ScenarioData",
    "SocialSTGCNN",
    "StgcnnPredictor",
    "Strategy",
    "TrainConfig",
    "make_predictor",
    "make_strategy",
    "measure_divergence",
]
_HOMES = {
    "DgsmError": "dgsm.errors",
    "ModelConfig": "dgsm.model",
    "SocialSTGCNN": "dgsm.model",
    "Prediction": "dgsm.model",
    "MODEL_VARIANTS": "dgsm.model",
    "TrainConfig": "dgsm.trainer",
    "ContinualRunner": "dgsm.trainer",
    "ScenarioData": "dgsm.trainer",
    "OfflineMetrics": "dgsm.trainer",
    "Strategy": "dgsm.strategies",
    "STRATEGIES": "dgsm.strategies",
    "make_strategy": "dgsm.strategies",
    "DivergenceConfig": "dgsm.divergence",
    "measure_divergence": "dgsm.divergence",
    "OnlineConfig": "dgsm.online",
    "Constraints": "dgsm.predictor",
    "ConstantVelocityPredictor": "dgsm.predictor",
    "PREDICTORS": "dgsm.predictor",
    "Predictor": "dgsm.predictor",
    "PredictorSetup": "dgsm.predictor",
    "StgcnnPredictor": "dgsm.predictor",
    "make_predictor": "dgsm.predictor",
    "ONLINE_TRAINING": "dgsm.online",
}
"""Each public name and the module that defines it."""


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
