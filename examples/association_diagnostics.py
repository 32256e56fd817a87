"""Where the lab error comes from, and how good each bearing association is (README, Table II
baselines "Session 14", and Table X's likelihood paragraph).

Studies (``--study``):

* ``start``: PGO on a scene's test trajectory + ``count`` extra ones with the true association
  in the first ``truth_frames`` frames only (nearest neighbour after), and with the truth-chosen
  rotation/reflection of every single-tag view's initial layout (``oracle-start``): how much
  of the error the first frames decide;
* ``labels``: precision / recall of the range-consistent labels
  (:func:`~amber_loc.matching.ranges.associate_by_ranges`) on every third frame, and their ms
  per frame on cluttered scenes of ``robots`` robots;
* ``in-loop``: the associations the PGO tracker makes inside its own loop (each view's
  reference's detections), right / wrong / missed, per association spec;
* ``breakdown``: a matcher on the matching bench's scenes (Table X's prior): right, given
  another robot (of which the camera could not see), unmatched, clutter matched, F1;
  ``likelihood`` variants switch its terms off (``likelihood:robot_radius=0:planar=false``);
* ``loop-speed``: env + localization wrapper steps/s with PGO, ``--setting labels``: the
  range-consistent labels on and off over rounds; ``starts``: 6 start hypotheses against one,
  over whole episodes; the two interleaved in one process;
* ``reorient`` (tried, not kept): at frame ``truth_frames``, every single-tag view re-oriented
  by :func:`~amber_loc.trackers.view_rotation.rotation_score` summed over the frames so far
  (each frame's MDS layout aligned to the last one's by Procrustes, the reference's turn from
  odometry), restarted where that layout lies more than 1 m from its estimate.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import torch

from amber_env.atomic import write_json

STUDIES = ("start", "labels", "in-loop", "breakdown", "loop-speed", "reorient")


def _cases(scene: str, count: int, frames: int) -> tuple[list[Any], float]:
    """Test trajectory + ``count`` extra ones (``extra_trajectories.trajectories``, the
    sibling example) and the calibrated range bias."""
    import importlib.util

    from amber_loc.suite import calibrate, scene_case
    path = Path(__file__).resolve().parent / "extra_trajectories.py"
    spec = importlib.util.spec_from_file_location("extra_trajectories", path)
    extra = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(extra)  # type: ignore[union-attr]
    case = scene_case(scene, frames)
    return [case.test] + extra.trajectories(scene, count, frames), calibrate(case.finetune).bias


def _tracker(bias: float, truth_frames: int = 0, **opts: Any):
    """A PGO tracker that takes the true association in its first ``truth_frames`` frames and
    records every view reference's (label, truth) pairs in ``pairs``."""
    from amber_loc.trackers.pgo import REF_MAP, PGOOptions, PGOTracker

    class Probe(PGOTracker):
        def reset(self) -> None:
            super().reset()
            self.frames = 0
            self.pairs: list[tuple[np.ndarray, np.ndarray]] = []

        def update(self, frame, truth=None):
            self.frames += 1
            return super().update(frame, truth)

        def _association(self, frame, v, truth, ranged=None, nearest=None):
            if self.frames <= truth_frames and not self._warming(frame, v):
                return truth.bearing_robot
            out = super()._association(frame, v, truth, ranged, nearest)
            ref = int(self.refs[v])
            if out is not None and ref != REF_MAP:
                lab = np.where(frame.bearings.valid, truth.bearing_robot, -2)
                self.pairs.append((out[ref], lab[ref]))
            return out

    opts.setdefault("start_hypotheses", 1)  # one start: what the first frames decide alone
    tr = Probe(PGOOptions(bias=bias, **opts))
    tr.reset()
    return tr


def _run(tracker, seq) -> float:
    from amber_loc.evaluate import frame_errors
    est = [tracker.update(seq.frame(t), seq.truth(t)) for t in range(len(seq))]
    return frame_errors(est, seq).rmse


@contextmanager
def _oracle_start(current: dict):
    """Every single-tag view starts from the rotation/reflection of its MDS layout closest to
    the truth (``current["truth"]``, the frame's ground truth)."""
    import amber_loc.trackers.init as init

    def orient(poses, frame, ref, cos_match=0.98, soft=True, rank=0):
        g = current["truth"]
        c, s = np.cos(g.yaw[ref]), np.sin(g.yaw[ref])
        d = g.position[:, :2] - g.position[ref, :2]
        body = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
        cands = [init._transform_about_ref(poses, a, f, ref) for a in init._ANGLES
                 for f in (False, True)]
        return min(cands, key=lambda p: float(np.sum((p[:, :2] - body) ** 2)))

    with mock.patch.object(init, "_orient_about_ref", orient):
        yield


def study_start(scene: str, count: int, frames: int, truth_frames: str, ranges: bool
                ) -> list[dict]:
    seqs, bias = _cases(scene, count, frames)
    rows = []
    for f in [int(x) for x in truth_frames.split(",")]:
        rmse = [_run(_tracker(bias, f, range_association=ranges), s) for s in seqs]
        rows.append({"scene": scene, "variant": f"truth-first-{f}", "rmse_m": rmse})
    current: dict = {}
    with _oracle_start(current):
        rmse = []
        for s in seqs:
            tr = _tracker(bias, range_association=ranges)
            est = []
            for t in range(len(s)):
                current["truth"] = s.truth(t)
                est.append(tr.update(s.frame(t), s.truth(t)))
            from amber_loc.evaluate import frame_errors
            rmse.append(frame_errors(est, s).rmse)
    rows.append({"scene": scene, "variant": "oracle-start", "rmse_m": rmse})
    return rows


def _mds(frame, ref: int) -> np.ndarray:
    """(N, 4) classical MDS layout of the pair ranges with ``ref`` at the origin (as
    :func:`~amber_loc.trackers.init.init_relative_poses` before its orientation)."""
    import amber_loc.trackers.init as init
    n = frame.layout.num_robots
    d = init._fill_shortest_paths(init.pair_ranges(frame))
    j = np.eye(n) - 1.0 / n
    w, v = np.linalg.eigh(-0.5 * j @ (d ** 2) @ j)
    top = np.argsort(w)[::-1][:2]
    xy = v[:, top] * np.sqrt(np.maximum(w[top], 0.0))
    return np.column_stack([xy - xy[ref], np.zeros((n, 2))])


def _summed_orientation(frames: list, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """The last frame's layout and the (2, A) rotation score of its candidates summed over
    ``frames`` (see the module docstring)."""
    import amber_loc.trackers.init as init
    from amber_loc.trackers.view_rotation import rotation_score
    last = _mds(frames[-1], ref)
    acc = np.zeros((2, init._ANGLES.size))
    for t, fr in enumerate(frames):
        now = _mds(fr, ref)
        fits = []
        for g in (0, 1):  # Procrustes of the last layout onto this one, proper or mirrored
            x = np.delete(last[:, :2], ref, 0) * [1, -1 if g else 1]
            y = np.delete(now[:, :2], ref, 0)
            beta = np.arctan2(np.sum(x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]), np.sum(x * y))
            c, s = np.cos(beta), np.sin(beta)
            fits.append((float(np.sum((x @ np.array([[c, s], [-s, c]]) - y) ** 2)), g, beta))
        _, g, beta = min(fits)
        turn = sum(frames[k].odometry.yaw_rate[ref] * (frames[k + 1].time - frames[k].time)
                   for k in range(t, len(frames) - 1) if frames[k].odometry.valid[ref])
        s0 = rotation_score(now, fr, ref, turn + init._ANGLES - beta)[0]
        s1 = rotation_score(now, fr, ref, turn + init._ANGLES + beta)[1]
        for f in (0, 1):
            acc[f] += s0 if (f ^ g) == 0 else s1
    return last, acc


def study_reorient(scene: str, count: int, frames: int, at: int, ranges: bool,
                   jump: float = 1.0) -> list[dict]:
    import amber_loc.trackers.init as init
    from amber_loc.trackers.pgo import REF_MAP
    from amber_loc.trackers.view_rotation import plateau_middle
    seqs, bias = _cases(scene, count, frames)
    rmse, restarts = [], []
    for seq in seqs:
        tr, seen, n_re = _tracker(bias, range_association=ranges), [], 0
        est = []
        for t in range(len(seq)):
            frame = seq.frame(t)
            seen.append(frame)
            est.append(tr.update(frame, seq.truth(t)))
            if t != at or not tr._single_tag(frame) or not frame.bearings.valid.any():
                continue
            for v, ref in enumerate(tr.refs):
                if ref == REF_MAP:
                    continue
                last, acc = _summed_orientation(seen, int(ref))
                if np.ptp(acc) < 1e-9:
                    continue
                f = int(np.unravel_index(int(acc.argmax()), acc.shape)[0])
                k = plateau_middle(acc[f] >= acc[f].max() - 1e-9)
                cand = init._transform_about_ref(last, float(init._ANGLES[k]), bool(f), int(ref))
                others = np.arange(cand.shape[0]) != ref
                gap = np.sqrt(np.mean(np.sum((cand[others, :2] - tr.poses[v][others, :2]) ** 2,
                                             1)))
                if gap > jump:
                    n_re += 1
                    s_pos, s_yaw = tr.opt.init_sigma
                    tr.poses[v] = cand
                    tr.poses[v][ref] = 0.0
                    tr.cov[v] = np.zeros_like(tr.cov[v])
                    tr.cov[v][:, [0, 1, 2], [0, 1, 2]] = s_pos ** 2
                    tr.cov[v][:, 3, 3] = s_yaw ** 2
                    tr.cov[v][ref] = 1e-9 * np.eye(4)
                    tr._moved_view(v)
        from amber_loc.evaluate import frame_errors
        rmse.append(frame_errors(est, seq).rmse)
        restarts.append(n_re)
    return [{"scene": scene, "variant": f"reorient-at-{at}", "rmse_m": rmse,
             "restarts": restarts}]


def _counts(pairs) -> dict[str, int]:
    c = {"right": 0, "wrong": 0, "clutter_matched": 0, "unmatched": 0, "robot_detections": 0}
    for pred, lab in pairs:
        rob = lab >= 0
        c["right"] += int((rob & (pred == lab)).sum())
        c["wrong"] += int((rob & (pred >= 0) & (pred != lab)).sum())
        c["unmatched"] += int((rob & (pred < 0)).sum())
        c["clutter_matched"] += int(((lab == -1) & (pred >= 0)).sum())
        c["robot_detections"] += int(rob.sum())
    return c


def study_labels(scene: str, count: int, frames: int, robots: str) -> list[dict]:
    from amber_loc.matching.data import simulate_corpus
    from amber_loc.matching.ranges import associate_by_ranges
    seqs, bias = _cases(scene, count, frames)
    pairs = [(associate_by_ranges(s.frame(t), bias),
              np.where(s.frame(t).bearings.valid, s.truth(t).bearing_robot, -2))
             for s in seqs for t in range(0, len(s), 3)]
    c = _counts(pairs)
    done = c["right"] + c["wrong"] + c["clutter_matched"]
    rows = [{"scene": scene, **c, "precision": c["right"] / max(done, 1),
             "recall": c["right"] / max(c["robot_detections"], 1)}]
    for n in [int(x) for x in robots.split(",") if x]:
        seq = simulate_corpus([(n, 0.5, 77)], 40)[0]
        t0 = time.perf_counter()
        for t in range(len(seq)):
            associate_by_ranges(seq.frame(t))
        rows.append({"robots": n, "ms_per_frame": 1e3 * (time.perf_counter() - t0) / len(seq)})
    return rows


def study_in_loop(scene: str, frames: int, specs: str) -> list[dict]:
    from agents.evaluate import parse_tracker
    from amber_loc.suite import calibrate, scene_case
    case = scene_case(scene, frames)
    bias = calibrate(case.finetune).bias
    rows = []
    for spec in specs.split(";"):
        _, kw = parse_tracker(spec)
        tr = _tracker(bias, **kw)
        rmse = _run(tr, case.test)
        c = _counts(tr.pairs)
        done = c["right"] + c["wrong"] + c["clutter_matched"]
        rows.append({"scene": scene, "spec": spec, "rmse_m": rmse, **c,
                     "precision": c["right"] / max(done, 1),
                     "recall": c["right"] / max(c["right"] + c["wrong"] + c["unmatched"], 1)})
    return rows


def study_breakdown(specs: str, robots: str, frames: int) -> list[dict]:
    from agents.evaluate import parse_tracker
    from amber_loc.matching.bench import BENCH_SEEDS
    from amber_loc.matching.data import BENCH_NOISE, noisy_poses, simulate_corpus
    from amber_loc.matching.likelihood import CameraModel, LikelihoodMatcher
    from amber_loc.matching.matcher import Matcher, make_matcher
    noise = BENCH_NOISE
    rows = []
    for n in [int(x) for x in robots.split(",")]:
        seqs = simulate_corpus([(n, 1.0, s + n) for s in BENCH_SEEDS], frames)
        for spec in specs.split(";"):
            name, kw = parse_tracker(spec)
            m: Matcher
            if name == "likelihood":
                planar, refine = kw.pop("planar", True), kw.pop("refine", 2)
                m = LikelihoodMatcher(CameraModel(**kw), planar=planar, refine=refine)
            else:
                m = make_matcher(spec)
            pairs, hidden = [], 0
            for si, seq in enumerate(seqs):
                poses = noisy_poses(seq, noise, np.random.default_rng([0, si]))
                cov = np.tile(np.diag([noise.pos_sigma ** 2] * 3 + [noise.yaw_sigma ** 2]),
                              (n, 1, 1))
                m.reset()
                for t in range(len(seq)):
                    f, g = seq.frame(t), seq.truth(t)
                    pred = m.associate(f, poses[t], cov, g)
                    lab = np.where(f.bearings.valid, g.bearing_robot, -2)
                    pairs.append((pred, lab))
                    o, k = np.nonzero((lab >= 0) & (pred >= 0) & (pred != lab))
                    hidden += int((~g.visible[o, pred[o, k]]).sum())
            c = _counts(pairs)
            p = c["right"] / max(c["right"] + c["wrong"] + c["clutter_matched"], 1)
            r = c["right"] / max(c["robot_detections"], 1)
            rows.append({"spec": spec, "robots": n, **c, "wrong_not_visible": hidden,
                         "f1": 2 * p * r / max(p + r, 1e-12)})
    return rows


LOOP_SETTINGS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "labels": ("range_association", (True, False)), "starts": ("start_hypotheses", (6, 1))}


def study_loop_speed(robots: str, seconds: float, repeats: int,
                     setting: str = "labels") -> list[dict]:
    """The PGO-wrapped env's steps/s with ``setting`` on and off, interleaved: ``labels``
    (the range-consistent labels) over rounds of ``seconds``; ``starts`` (6 start hypotheses
    against 1) over whole episodes (they cost only an episode's first frames)."""
    from agents.bench import _rate
    from amber_env import swarm_v0
    from amber_loc.wrappers import LocalizationWrapper
    field, values = LOOP_SETTINGS[setting]
    rows = []
    for n in [int(x) for x in robots.split(",")]:
        envs = {on: LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=n),
                                        "pgo", seed=0, **{field: on})
                for on in values}
        dim = envs[values[0]].action_space(envs[values[0]].possible_agents[0]).shape[0]
        actions = np.random.default_rng(0).uniform(-1, 1, (256, n, dim)).astype(np.float32)
        rates: dict[Any, list[float]] = {on: [] for on in values}
        for r in range(repeats):
            for on in values:
                rates[on].append(_rate([envs[on]], actions,
                                       seconds if setting == "labels" else None, r)[0])
        on, off = values
        rows.append({"robots": n, "setting": f"{field}={on} vs {off}",
                     f"{setting}_on_steps_per_s": float(np.median(rates[on])),
                     f"{setting}_off_steps_per_s": float(np.median(rates[off])),
                     "rounds": {str(k): v for k, v in rates.items()}})
    return rows


def main(study: str = "start", scene: str = "lab-los", count: int = 12, frames: int = 300,
         truth_frames: str = "10,30", robots: str = "4,8,16",
         specs: str = ("pgo:range_association=false;"
                       "pgo:association=likelihood:range_association=false"),
         seconds: float = 3.0, repeats: int = 3, ranges: bool = False,
         json_path: str | None = None, setting: str = "labels") -> list[dict]:
    """Run one study (module docstring) and print / write its rows; ``ranges``: the PGO
    tracker of ``start`` and ``reorient`` with the range-consistent labels (off: session 13's
    tracker, the README's diagnostics); ``setting``: what ``loop-speed`` switches."""
    if study not in STUDIES:
        raise ValueError(f"study={study!r} is not allowed; allowed: {list(STUDIES)}")
    if setting not in LOOP_SETTINGS:
        raise ValueError(f"setting={setting!r} is not allowed; allowed: {list(LOOP_SETTINGS)}")
    torch.set_num_threads(1)
    if study == "start":
        rows = study_start(scene, count, frames, truth_frames, ranges)
    elif study == "labels":
        rows = study_labels(scene, count, frames, robots)
    elif study == "in-loop":
        rows = study_in_loop(scene, frames, specs)
    elif study == "breakdown":
        rows = study_breakdown(specs, robots, frames)
    elif study == "reorient":
        rows = study_reorient(scene, count, frames, int(truth_frames.split(",")[0]), ranges)
    else:
        rows = study_loop_speed(robots, seconds, repeats, setting)
    for row in rows:
        if "rmse_m" in row and isinstance(row["rmse_m"], list):
            row["mean_rmse_m"] = float(np.mean(row["rmse_m"]))
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()
               if not isinstance(v, list)})
    if json_path:  # atomically, as the CLI writes its JSON
        write_json({"study": study, "results": rows}, json_path, indent=1)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--study", default="start", choices=STUDIES)
    ap.add_argument("--scene", default="lab-los")
    ap.add_argument("--trajectories", type=int, default=12, dest="count")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--truth-frames", default="10,30")
    ap.add_argument("--robots", default="4,8,16")
    ap.add_argument("--specs", default="pgo:range_association=false;"
                    "pgo:association=likelihood:range_association=false")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ranges", action="store_true",
                    help="start / reorient: PGO with the range-consistent labels")
    ap.add_argument("--json", default=None, dest="json_path")
    ap.add_argument("--setting", default="labels", choices=tuple(LOOP_SETTINGS),
                    help="loop-speed: the range-consistent labels or the start hypotheses")
    main(**vars(ap.parse_args()))
