"""The pretraining corpus: deterministic parallel shard writing and a windowed torch Dataset.

Layout of a corpus directory::

    DIR/manifest.json            written last, atomically: the corpus is complete iff it exists
    DIR/shards/shard-00000.npz   one Sequence.save file per trajectory, named by its index

Trajectory ``index = scene * trajectories_per_scene + trajectory``. Scene ``s`` is
``random_scene(scene_rng(seed, s), generator)`` and its trajectory ``j`` runs with env seed
``trajectory_seed(seed, s, j)`` (see :mod:`amber_loc.data.generator`): every shard depends only on
the config and its index, so any number of worker processes writes the same arrays (the npz zip
headers carry timestamps; the arrays and the manifest are identical).

Shards (precision and size)
    All :class:`~amber_loc.data.sequence.Sequence` arrays are kept (the Sequence contract needs
    them), with floats stored as float32 except ``time`` (float64, exact step times) and integer
    arrays (sensor ids, ``gt_bearing_robot``, ``gt_collisions``) in the smallest of
    int8/int16/int32 that holds them (``step`` stays int64); ``np.savez_compressed``
    compresses (invalid entries are zeros and compress well). float32 keeps positions to
    ~1e-5 m over a 200 m arena, far below any sensor noise. The default corpus (100,800
    frames) takes about 0.96 GB. Shard metadata
    carries the Sequence meta of :func:`~amber_loc.data.scenes.rollout` plus ``corpus``: the
    shard key (config hash + index) and its manifest entry.

Resuming and crashes
    A shard file exists only complete (``Sequence.save`` writes a temporary file and renames
    it). A re-run with the same config skips every shard whose key matches and makes only the
    missing ones; a run first removes the manifest (so that a manifest never lists missing
    shards) and temporary files left by a killed run. On an error, workers finish the shard in
    hand, start no new one, temporary files are removed and the error is re-raised; a
    directory that holds the manifest of another config raises ``ValueError``. One generator
    per directory at a time.

Manifest (JSON): ``format``, ``name``, ``config`` (the CorpusConfig as a dict), ``config_hash``,
``num_scenes``, ``num_shards``, ``total_frames``, ``total_bytes``, ``scenes`` (index,
fingerprint, signature and a summary per scene) and ``shards`` (file, index, scene index,
trajectory index, seed, frames, robots, tags, anchors, range and detection slots, trajectory
kind, fingerprint, bytes), sorted by index.

Dataset
    :class:`WindowDataset` yields windows of ``window`` consecutive frames of one trajectory
    (starts ``0, stride, 2 stride, ...``) as dicts of tensors: every frame and truth array
    (:data:`WINDOW_DIMS`), the layout, per-slot owners of the ranges, and counts.
    :func:`collate_windows` pads a batch of windows from different scenes to the largest
    robots / tags / anchors / range slots / detection slots and adds masks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch.utils.data import Dataset
from tqdm import tqdm

from amber_env.atomic import write_json
from amber_env.checked import Checked, check_int, flag, num
from amber_env.config import from_dict

from .generator import GeneratorConfig, describe, random_scene, scene_rng, trajectory_seed
from .scenes import SceneConfig, rollout, scene_fingerprint, scene_signature
from .sequence import Sequence

__all__ = ["CorpusConfig", "CORPUS_FORMAT", "DATA_CONFIG_DIR", "load_corpus_config",
           "corpus_scene", "generate_corpus", "corpus_main", "read_manifest", "WindowDataset",
           "collate_windows", "WINDOW_DIMS", "compact_sequence"]

CORPUS_FORMAT = "amber-corpus-v1"
DATA_CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "data"
MANIFEST = "manifest.json"
SHARD_DIR = "shards"


@dataclass(frozen=True)
class CorpusConfig(Checked):
    """What to generate: ``scenes`` random scenes, ``trajectories_per_scene`` trajectories of
    ``frames`` frames each, from ``seed``; ``float32`` stores floats in single precision."""

    name: str = "pretrain"
    seed: int = num(0, 0, 2**63 - 1, integer=True)
    scenes: int = num(120, 1, 100000, integer=True)
    trajectories_per_scene: int = num(2, 1, 1000, integer=True)
    frames: int = num(420, 2, 10**6, integer=True)
    float32: bool = flag(True)
    generator: GeneratorConfig = GeneratorConfig()

    def _check(self) -> None:
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"CorpusConfig.name={self.name!r} must be a non-empty string "
                             "without '/'")

    @property
    def num_shards(self) -> int:
        return self.scenes * self.trajectories_per_scene

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON types (lists, not tuples): what the manifest stores."""
        out: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(self)))
        return out

    @property
    def hash(self) -> str:
        text = json.dumps({"format": CORPUS_FORMAT, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_corpus_config(path_or_name: str | os.PathLike) -> CorpusConfig:
    """A :class:`CorpusConfig` from a YAML file or a name in ``configs/data/`` (strict keys)."""
    p = Path(path_or_name)
    if not (p.suffix in (".yaml", ".yml") and p.is_file()):
        cand = DATA_CONFIG_DIR / f"{path_or_name}.yaml"
        if not cand.is_file():
            names = sorted(q.stem for q in DATA_CONFIG_DIR.glob("*.yaml"))
            raise ValueError(f"corpus config={str(path_or_name)!r} is neither a YAML file nor "
                             f"one of {names}")
        p = cand
    with open(p) as fh:
        data = yaml.safe_load(fh) or {}
    try:
        return from_dict(CorpusConfig, data)
    except ValueError as err:
        raise ValueError(f"corpus config {p}: {err}") from err


def corpus_scene(config: CorpusConfig, scene_index: int) -> SceneConfig:
    """Scene ``scene_index`` of a corpus."""
    return random_scene(scene_rng(config.seed, scene_index), config.generator,
                        name=f"{config.name}-{scene_index:04d}")


# ---------------------------------------------------------------------------------------------
# Shards.

def compact_sequence(seq: Sequence) -> Sequence:
    """A copy with float32 floats (``time`` stays float64) and integers (except ``step``) in
    the smallest of int8/int16/int32 that holds their values."""
    out: dict[str, np.ndarray] = {}
    for key, arr in seq.arrays.items():
        if arr.dtype.kind == "f" and key != "time":
            out[key] = arr.astype(np.float32)
        elif arr.dtype.kind in "iu" and key not in ("step",):
            lo, hi = (int(arr.min()), int(arr.max())) if arr.size else (0, 0)
            for dt in (np.int8, np.int16, np.int32):
                if np.iinfo(dt).min <= lo and hi <= np.iinfo(dt).max:
                    out[key] = arr.astype(dt)
                    break
            else:
                out[key] = arr
        else:
            out[key] = arr
    return Sequence(seq.name, out, dict(seq.meta))


def _shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def _shard_key(config: CorpusConfig, index: int) -> str:
    return f"{config.hash}:{index}"


def _entry(config: CorpusConfig, index: int, scene: SceneConfig, seq: Sequence,
           seed: int) -> dict[str, Any]:
    a = seq.arrays
    si, ti = divmod(index, config.trajectories_per_scene)
    return {"file": f"{SHARD_DIR}/{_shard_name(index)}", "index": index, "scene_index": si,
            "trajectory_index": ti, "scene": scene.name, "seed": seed, "frames": len(seq),
            "num_robots": seq.num_robots, "tags_per_robot": int(a["tag_offsets"].shape[0]),
            "anchors": int(a["anchor_positions"].shape[0]),
            "range_slots": int(a["range_tx"].shape[0]),
            "detection_slots": int(a["bearing_valid"].shape[-1]),
            "trajectory_kind": scene.trajectory.label, "fingerprint": scene_fingerprint(scene)}


def _existing_entry(path: Path, key: str) -> dict[str, Any] | None:
    """The manifest entry of a complete shard with this key, else None."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
    except (OSError, ValueError, KeyError):
        return None
    info = meta.get("corpus", {})
    if info.get("key") != key:
        return None
    return {**info["entry"], "bytes": path.stat().st_size}


def _write_shard(seq: Sequence, path: Path) -> None:
    seq.save(path)


def _make_shard(config: CorpusConfig, out_dir: Path, index: int) -> dict[str, Any]:
    si, ti = divmod(index, config.trajectories_per_scene)
    scene = corpus_scene(config, si)
    seed = trajectory_seed(config.seed, si, ti)
    ro = rollout(scene, seed, config.frames, name=f"{scene.name}/{ti}",
                 meta={"split": "pretrain", "scene_index": si, "trajectory_index": ti})
    seq = compact_sequence(ro.sequence) if config.float32 else ro.sequence
    entry = _entry(config, index, scene, seq, seed)
    seq.meta["corpus"] = {"key": _shard_key(config, index), "entry": entry}
    path = out_dir / SHARD_DIR / _shard_name(index)
    _write_shard(seq, path)
    return {**entry, "bytes": path.stat().st_size}


_STOP: Any = None  # set in worker processes by _init_worker: the pool's stop event


def _init_worker(stop: Any) -> None:
    global _STOP
    _STOP = stop


def _worker(task: tuple[CorpusConfig, str, int]) -> dict[str, Any] | None:
    config, out_dir, index = task
    if _STOP is not None and _STOP.is_set():
        return None
    return _make_shard(config, Path(out_dir), index)


def _clean_temporaries(shard_dir: Path) -> None:
    for p in shard_dir.glob(".shard-*.npz.*.tmp"):
        p.unlink(missing_ok=True)


def _write_json_atomic(obj: Mapping[str, Any], path: Path) -> None:
    write_json(obj, path, indent=1)


def read_manifest(corpus_dir: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a complete corpus (``ValueError`` when there is none)."""
    path = Path(corpus_dir) / MANIFEST
    if not path.is_file():
        raise ValueError(f"{corpus_dir} holds no {MANIFEST}: not a complete corpus (run "
                         f"generate_corpus / `amber data generate` to finish it)")
    with open(path) as fh:
        manifest: dict[str, Any] = json.load(fh)
    return manifest


def _run_pool(config: CorpusConfig, out_dir: Path, pending: list[int], workers: int,
              bar: tqdm) -> list[dict[str, Any]]:
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    stop = ctx.Event()
    done: list[dict[str, Any]] = []
    pool = ctx.Pool(workers, initializer=_init_worker, initargs=(stop,))
    try:
        tasks = [(config, str(out_dir), i) for i in pending]
        for entry in pool.imap_unordered(_worker, tasks, chunksize=1):
            if entry is not None:
                done.append(entry)
            bar.update(1)
        pool.close()
    except KeyboardInterrupt:
        pool.terminate()
        raise
    except BaseException:
        stop.set()  # workers finish the shard in hand and start no new one
        pool.close()
        raise
    finally:
        pool.join()
    return done


def generate_corpus(config: CorpusConfig, out_dir: str | os.PathLike, workers: int = 2,
                    progress: bool = True) -> Path:
    """Write the corpus of ``config`` into ``out_dir`` (resumable; see the module docstring)
    with ``workers`` processes and a progress bar; returns the manifest path."""
    check_int("workers", workers, 1, what="processes that write the shards")
    out = Path(out_dir)
    shard_dir = out / SHARD_DIR
    shard_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST
    if manifest_path.is_file():
        old = read_manifest(out)
        if old.get("config_hash") != config.hash:
            raise ValueError(f"{out} holds a corpus of another config ({old.get('name')!r}, hash "
                             f"{old.get('config_hash')}); choose a new directory")
    _clean_temporaries(shard_dir)
    entries: dict[int, dict[str, Any]] = {}
    for i in range(config.num_shards):
        e = _existing_entry(shard_dir / _shard_name(i), _shard_key(config, i))
        if e is not None:
            entries[i] = e
    pending = [i for i in range(config.num_shards) if i not in entries]
    if pending:
        manifest_path.unlink(missing_ok=True)
    bar = tqdm(total=config.num_shards, initial=len(entries), disable=not progress,
               desc=f"corpus {config.name}", unit="traj", dynamic_ncols=True)
    try:
        if workers == 1 or len(pending) <= 1:
            for i in pending:
                entries[i] = _make_shard(config, out, i)
                bar.update(1)
        else:
            for e in _run_pool(config, out, pending, min(workers, len(pending)), bar):
                entries[e["index"]] = e
    finally:
        bar.close()
        _clean_temporaries(shard_dir)
    _write_json_atomic(_manifest(config, [entries[i] for i in range(config.num_shards)]),
                       manifest_path)
    return manifest_path


def _manifest(config: CorpusConfig, shards: list[dict[str, Any]]) -> dict[str, Any]:
    scenes = []
    for si in range(config.scenes):
        sc = corpus_scene(config, si)
        scenes.append({"index": si, "fingerprint": scene_fingerprint(sc),
                       "signature": list(scene_signature(sc)), **describe(sc)})
    return {"format": CORPUS_FORMAT, "name": config.name, "config": config.to_dict(),
            "config_hash": config.hash, "num_scenes": config.scenes,
            "num_shards": len(shards), "total_frames": int(sum(s["frames"] for s in shards)),
            "total_bytes": int(sum(s["bytes"] for s in shards)), "scenes": scenes,
            "shards": shards}


def corpus_main(config_path: str | os.PathLike, out_dir: str | os.PathLike,
                workers: int = 2, progress: bool = True) -> Path:
    """CLI entry (``amber data generate --config ... --out DIR [--workers W]``): load the
    corpus config (a YAML path or a name in ``configs/data/``) and generate; returns the
    manifest path."""
    return generate_corpus(load_corpus_config(config_path), out_dir, workers, progress)


# ---------------------------------------------------------------------------------------------
# Torch dataset of windows.

# Axes of every window array: W frames, N robots, T tags, A anchors, M range slots,
# K detection slots (ints are fixed sizes).
WINDOW_DIMS: dict[str, tuple[str | int, ...]] = {
    "step": ("W",), "time": ("W",),
    "range_value": ("W", "M"), "range_valid": ("W", "M"),
    "bearing_vectors": ("W", "N", "K", 3), "bearing_valid": ("W", "N", "K"),
    "bearing_measured": ("W", "N"),
    "odom_velocity": ("W", "N", 3), "odom_yaw_rate": ("W", "N"), "odom_valid": ("W", "N"),
    "gt_position": ("W", "N", 3), "gt_yaw": ("W", "N"), "gt_velocity": ("W", "N", 3),
    "gt_yaw_rate": ("W", "N"), "gt_tag_positions": ("W", "N", "T", 3),
    "gt_range_true": ("W", "M"), "gt_range_nlos": ("W", "M"), "gt_range_outlier": ("W", "M"),
    "gt_range_error": ("W", "M"), "gt_bearing_robot": ("W", "N", "K"),
    "gt_bearing_true": ("W", "N", "K", 3), "gt_visible": ("W", "N", "N"),
    "gt_collisions": ("W", "N"),
    "anchor_positions": ("A", 3), "tag_offsets": ("T", 3),
    "range_tx": ("M",), "range_rx": ("M",), "range_tx_robot": ("M",), "range_tx_tag": ("M",),
    "range_rx_robot": ("M",), "range_rx_slot": ("M",), "range_is_anchor": ("M",),
}
_PAD_VALUE = {"range_tx": -1, "range_rx": -1, "range_tx_robot": -1, "range_tx_tag": -1,
              "range_rx_robot": -1, "range_rx_slot": -1, "gt_bearing_robot": -2}
_COUNTS = {"N": "num_robots", "T": "num_tags", "A": "num_anchors", "M": "num_ranges",
           "K": "num_detections"}
_MASKS = {"N": "robot_mask", "T": "tag_mask", "A": "anchor_mask", "M": "range_mask",
          "K": "detection_mask"}
_SCALARS = ("num_robots", "num_tags", "num_anchors", "num_ranges", "num_detections", "shard",
            "start")


def _tensor(a: np.ndarray) -> torch.Tensor:
    if a.dtype == np.bool_:
        return torch.from_numpy(np.ascontiguousarray(a))
    if a.dtype.kind == "f":
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))


class WindowDataset(Dataset):
    """Windows of ``window`` consecutive frames of one trajectory of a corpus.

    Args:
        corpus_dir: a complete corpus (with its manifest).
        window: frames per window W (a trajectory shorter than W gives no window).
        stride: frames between window starts (default: ``window``, no overlap).
        cache: shards kept decompressed in memory (per process; shards are read lazily).
    """

    def __init__(self, corpus_dir: str | os.PathLike, window: int, stride: int | None = None,
                 cache: int = 4) -> None:
        stride = window if stride is None else stride
        for name, v in (("window", window), ("stride", stride), ("cache", cache)):
            check_int(f"WindowDataset {name}", v, 1)
        self.dir = Path(corpus_dir)
        self.manifest = read_manifest(self.dir)
        self.window, self.stride, self.cache_size = window, stride, cache
        self.shards: list[dict[str, Any]] = self.manifest["shards"]
        self.index: list[tuple[int, int]] = [
            (k, s) for k, e in enumerate(self.shards)
            for s in range(0, int(e["frames"]) - window + 1, stride)]
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    def __len__(self) -> int:
        return len(self.index)

    def _arrays(self, k: int) -> dict[str, np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        seq = Sequence.load(self.dir / self.shards[k]["file"])
        a = dict(seq.arrays)
        lay = seq.layout
        owner, slot = lay.sensor_owner, lay.sensor_slot
        tx, rx = a["range_tx"].astype(np.int64), a["range_rx"].astype(np.int64)
        a["range_tx_robot"], a["range_tx_tag"] = owner[tx], slot[tx]
        a["range_rx_robot"], a["range_rx_slot"] = owner[rx], slot[rx]
        a["range_is_anchor"] = rx < lay.num_anchors
        self._cache[k] = a
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return a

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        k, s = self.index[i]
        a = self._arrays(k)
        item: dict[str, torch.Tensor] = {}
        for key, dims in WINDOW_DIMS.items():
            arr = a[key][s:s + self.window] if dims[0] == "W" else a[key]
            item[key] = _tensor(arr)
        n, m = a["gt_position"].shape[1], a["range_tx"].shape[0]
        counts = {"num_robots": n, "num_tags": a["tag_offsets"].shape[0],
                  "num_anchors": a["anchor_positions"].shape[0], "num_ranges": m,
                  "num_detections": a["bearing_valid"].shape[-1], "shard": k, "start": s}
        for key, v in counts.items():
            item[key] = torch.tensor(int(v), dtype=torch.int64)
        return item


def collate_windows(batch: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack windows, padding robots / tags / anchors / range slots / detection slots to the
    batch maximum (pad 0 / False; ids and owners -1; ``gt_bearing_robot`` -2), and add
    ``robot_mask`` (B, N), ``tag_mask`` (B, T), ``anchor_mask`` (B, A), ``range_mask`` (B, M)
    and ``detection_mask`` (B, K): True where the entry exists. Windows must share W."""
    items = list(batch)
    if not items:
        raise ValueError("collate_windows needs at least one window")
    widths = {int(it["step"].shape[0]) for it in items}
    if len(widths) != 1:
        raise ValueError(f"windows of different lengths {sorted(widths)} cannot be batched")
    size = {"W": widths.pop()}
    for sym, count in _COUNTS.items():
        size[sym] = max(int(it[count]) for it in items)
    out: dict[str, torch.Tensor] = {}
    for key, dims in WINDOW_DIMS.items():
        shape = tuple(size[d] if isinstance(d, str) else d for d in dims)
        first = items[0][key]
        buf = torch.full((len(items), *shape), _PAD_VALUE.get(key, 0), dtype=first.dtype)
        for b, it in enumerate(items):
            t = it[key]
            index: tuple[int | slice, ...] = (b, *(slice(0, n) for n in t.shape))
            buf[index] = t
        out[key] = buf
    for sym, mask in _MASKS.items():
        counts = torch.stack([it[_COUNTS[sym]] for it in items])
        out[mask] = torch.arange(size[sym])[None, :] < counts[:, None]
    for key in _SCALARS:
        out[key] = torch.stack([it[key] for it in items])
    return out
