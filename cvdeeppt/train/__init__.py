"""Training of Deep-PT: ``python -m cvdeeppt.train``. Not imported by the library."""
from .loop import TrainConfig, train

__all__ = ["TrainConfig", "train"]
