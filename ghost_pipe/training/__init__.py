"""Training the demo model from scratch on synthetic clips (`ghost-pipe train-demo-model`).

One concept per module: config (the recipe), data (clips and their ground truth), losses, init, schedule,
checkpointing, evaluation (held-out metrics and baselines), model_card, device, loop (the run itself).
"""

from ghost_pipe.training.config import TrainConfig, TrainConfigError
from ghost_pipe.training.loop import WEIGHTS_FILE, TrainingError, TrainResult, train
from ghost_pipe.training.losses import LossWeights, clip_loss

__all__ = ["LossWeights", "TrainConfig", "TrainConfigError", "TrainResult", "TrainingError", "WEIGHTS_FILE",
           "clip_loss", "train"]
