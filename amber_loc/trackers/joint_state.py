"""The PGO tracker's joint covariance per view (``PGOOptions.joint_prior``).

The tracker's state is poses and 4x4 marginal covariances per robot; a solve's marginals fed
back as the next frame's independent pose priors drop the correlations between robots, so a
weakly observed mode of the whole view (its rotation about the reference, seen only through the
reference's few bearings or a short tag baseline) has its information counted once per robot,
every frame, and freezes. :class:`ViewJointCovariance` keeps each view's whole covariance
(4N x 4N, pose major): written from the solve's :math:`H^{-1}`
(:attr:`~amber_loc.pgo.PGOResult.joint_covariance`), predicted by odometry with
:func:`~.init.propagate_joint`, and handed to the next solve as a
:class:`~amber_loc.pgo.JointPrior`.

Everything else the tracker does to a view (re-initialization, heading votes, mirror flips,
consensus copies, recovered robots) edits poses and marginal blocks only. Before each solve
:meth:`ViewJointCovariance.sync` compares every robot's marginal with the one the prediction
produced: an edited robot loses its correlations (its block becomes the edited marginal), an
untouched one hands its joint block back to the marginal state, so the two never disagree.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

from .init import propagate_joint

__all__ = ["ViewJointCovariance"]


class ViewJointCovariance:
    """Joint covariances of V views of N robots, ``cov`` (V, 4N, 4N)."""

    def __init__(self, views: int, robots: int) -> None:
        self.cov = np.zeros((views, 4 * robots, 4 * robots))
        self.expected: dict[int, np.ndarray] = {}  # per view: the marginals last written here

    def adopt(self, other: ViewJointCovariance, v: int) -> None:
        """View ``v``'s joint covariance and last-written marginals taken from ``other``."""
        self.cov[v] = other.cov[v]
        self.expected.pop(v, None)
        if v in other.expected:
            self.expected[v] = other.expected[v]

    def blocks(self, v: int) -> np.ndarray:
        """View ``v``'s covariance as (N, 4, N, 4) (a view of the state)."""
        n = self.cov.shape[1] // 4
        return self.cov[v].reshape(n, 4, n, 4)

    def propagate(self, v: int, poses_before: np.ndarray, marginals_before: np.ndarray,
                  marginals: np.ndarray, frame: MeasurementFrame, dt: float, ref: int,
                  q: tuple[float, ...]) -> None:
        """Predict view ``v`` over ``dt`` (:func:`~.init.propagate_joint`): first reconciled
        with the marginals the prediction started from (``marginals_before``, N x 4 x 4:
        steps before it, the map-frame heading check say, may have edited them), then
        ``marginals`` are what the tracker's own prediction wrote."""
        self.sync(v, marginals_before.copy())
        self.cov[v] = propagate_joint(self.cov[v], poses_before, frame, dt, ref, *q)
        self.expected[v] = marginals.copy()

    def sync(self, v: int, marginals: np.ndarray) -> None:
        """Reconcile view ``v`` with the tracker's marginals (N, 4, 4), in place on both (see
        module doc)."""
        exp = self.expected.get(v)
        b = self.blocks(v)
        same = np.zeros(marginals.shape[0], bool) if exp is None else \
            (exp == marginals).all((1, 2))
        keep = np.flatnonzero(same)
        marginals[keep] = b[keep, :, keep, :]
        self._decorrelate(b, np.flatnonzero(~same), marginals)
        self.expected[v] = marginals.copy()

    @staticmethod
    def _decorrelate(b: np.ndarray, robots: np.ndarray, marginals: np.ndarray) -> None:
        """Zero the correlations of ``robots`` in the (N, 4, N, 4) blocks ``b``, their own
        blocks set to their ``marginals``."""
        if robots.size:
            b[robots] = 0.0
            b[:, :, robots] = 0.0
            b[robots, :, robots, :] = marginals[robots]

    def information(self, v: int, robots: np.ndarray) -> np.ndarray | None:
        """(4K, 4K) information of view ``v``'s ``robots`` (K,) jointly, None if their
        covariance is not positive definite."""
        idx = (4 * np.asarray(robots)[:, None] + np.arange(4)).ravel()
        c = self.cov[v][np.ix_(idx, idx)]
        c = 0.5 * (c + c.T) + 1e-9 * np.eye(idx.size)
        try:
            np.linalg.cholesky(c)  # positive definite, else the per-robot priors
        except np.linalg.LinAlgError:
            return None
        info = np.linalg.inv(c)
        return 0.5 * (info + info.T)

    def absorb(self, v: int, robots: np.ndarray, joint: np.ndarray,
               marginals: np.ndarray) -> None:
        """Write a solve of view ``v``: ``joint`` (4K, 4K) for its ``robots`` (K,), whose
        correlations with robots outside the solve are dropped; ``marginals`` (N, 4, 4), the
        tracker's state after the solve, takes the joint blocks of those robots (equal up to
        the symmetrization) and any other robot whose marginal differs loses its correlations."""
        idx = (4 * np.asarray(robots)[:, None] + np.arange(4)).ravel()
        b = self.blocks(v)
        if np.isfinite(joint).all():
            self.cov[v][idx, :] = 0.0
            self.cov[v][:, idx] = 0.0
            self.cov[v][np.ix_(idx, idx)] = 0.5 * (joint + joint.T)
            marginals[robots] = b[robots, :, robots, :]
        n = marginals.shape[0]
        own = b[np.arange(n), :, np.arange(n), :]
        self._decorrelate(b, np.flatnonzero(~(own == marginals).all((1, 2))), marginals)
        self.expected[v] = marginals.copy()
