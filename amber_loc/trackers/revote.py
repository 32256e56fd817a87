"""Heading re-votes that must repeat before they count (:class:`PendingRevotes`).

A single-tag robot-frame view re-votes a robot's heading from that robot's own anonymous
detections (:meth:`~.pgo.PGOTracker._vote_uncertain_yaws`). Two clutter detections that happen
to line up with two robots under some other heading propose a confident wrong turn, and every
view applies it in the same frame (lab-nlos, test trajectory, frame 83: robot 2's heading
turned by -136 deg in four of five views, then the detection-count consensus copied that into
the fifth, whose reference robot 2 is: 8 m off for 25 frames). Clutter is drawn afresh every
camera frame, the robots are not: a wrong heading keeps proposing the same turn frame after
frame, clutter almost never twice. So a proposal is applied only once ``frames`` proposals
within ``window`` frames of each other agree within ``agree`` rad (the turn is kept relative
to the robot's current heading estimate, which odometry and the solves move with the robot).
"""

from __future__ import annotations

import numpy as np

from amber_env.geometry import wrap_angle

__all__ = ["PendingRevotes"]


class PendingRevotes:
    """Per view and robot, the last proposed heading change and how often it repeated.

    Args:
        views: number of views V.
        robots: robots per view N.
        frames: agreeing proposals needed (1: every proposal is applied at once).
        agree: rad within which two proposed turns count as the same.
        window: frames after which an unconfirmed proposal is forgotten.
    """

    def __init__(self, views: int, robots: int, frames: int = 2,
                 agree: float = float(np.radians(10.0)), window: int = 10) -> None:
        self.frames, self.agree, self.window = int(frames), float(agree), int(window)
        self.turn = np.zeros((views, robots))
        self.count = np.zeros((views, robots), np.int64)
        self.seen = np.zeros((views, robots), np.int64)  # frame of the last proposal
        self.now = 0

    def adopt(self, other: PendingRevotes, v: int) -> None:
        """View ``v``'s pending proposals taken from ``other`` (same views, robots, frames)."""
        self.turn[v], self.count[v], self.seen[v] = other.turn[v], other.count[v], other.seen[v]

    def tick(self) -> None:
        """A new frame."""
        self.now += 1

    def propose(self, v: int, j: int, turn: float) -> bool:
        """Robot ``j`` of view ``v``: a re-vote proposes turning its heading by ``turn`` rad.
        True when this is the ``frames``-th agreeing proposal (the pending one is cleared)."""
        fresh = self.now - self.seen[v, j] > self.window
        same = abs(float(wrap_angle(turn - self.turn[v, j]))) < self.agree
        pending = self.count[v, j] > 0 and same and not fresh
        self.count[v, j] = self.count[v, j] + 1 if pending else 1
        self.turn[v, j], self.seen[v, j] = turn, self.now
        if self.count[v, j] < self.frames:
            return False
        self.clear(v, j)
        return True

    def clear(self, v: int, j: int | slice = slice(None)) -> None:
        """Forget the pending proposals of robot ``j`` (default: every robot) of view ``v``
        (a view this table does not size yet has none; a zero count is no proposal)."""
        if v < self.count.shape[0]:
            self.count[v, j] = 0
