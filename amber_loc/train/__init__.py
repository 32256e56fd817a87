"""Training of the AnyAmber networks: range filter, EGAT, and the pretraining driver."""

from .egat_train import EGATSample, PriorNoise, egat_refine, pose_loss
from .range_train import finetune_range_filter, range_windows, train_range_epoch

__all__ = ["EGATSample", "PriorNoise", "egat_refine", "pose_loss", "finetune_range_filter",
           "range_windows", "train_range_epoch"]
