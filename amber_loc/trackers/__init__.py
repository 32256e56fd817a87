"""Trackers: one protocol (``reset``, ``update(frame) -> Estimate``) and its implementations."""

from .base import UNKNOWN_VAR, Estimate, Tracker, sanitize
from .ekf import EKFOptions, EKFTracker, multilaterate
from .oracle import OracleTracker

__all__ = ["Estimate", "Tracker", "UNKNOWN_VAR", "sanitize", "OracleTracker", "EKFTracker",
           "EKFOptions", "multilaterate"]

from .pgo import PGOOptions, PGOTracker, associate_nearest, batch_factors  # noqa: E402

__all__ += ["PGOTracker", "PGOOptions", "associate_nearest", "batch_factors"]

from .anyamber import ABLATIONS, AnyAmberOptions, AnyAmberTracker  # noqa: E402
from .batch import update_many  # noqa: E402

__all__ += ["AnyAmberTracker", "AnyAmberOptions", "ABLATIONS", "update_many"]
