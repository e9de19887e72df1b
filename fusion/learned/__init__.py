"""Learned tactile estimators: RSE-LSTM with a variance head, the paper's baselines, training,
evaluation, checkpoints, and the network as a measurement (batch and streaming)."""

from fusion.learned.checkpoint import CheckpointError, default_model_path, import_paper, load, save
from fusion.learned.config import ModelConfig, ModelKind, Outputs, Preset, preset
from fusion.learned.evaluate import evaluate
from fusion.learned.models import Estimator, build
from fusion.learned.sensor import StreamingSensor, predict
from fusion.learned.train import TrainConfig, VarianceLoss, train

__all__ = [
    "CheckpointError", "Estimator", "ModelConfig", "ModelKind", "Outputs", "Preset",
    "StreamingSensor", "TrainConfig", "VarianceLoss", "build", "default_model_path", "evaluate",
    "import_paper", "load", "predict", "preset", "save", "train",
]
