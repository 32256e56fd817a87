"""Sequences of frames with ground truth: simulated scenes, the pretraining corpus and loaders
for real recordings. :class:`Sequence` is the one container all of them produce."""

from .sequence import Sequence

__all__ = ["Sequence"]
