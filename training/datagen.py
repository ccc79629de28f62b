"""Prediction datasets from simulator rollouts: presets, episode rollouts, instance extraction,
crash-safe shards and the manifest.

Layout of a dataset folder::

    DIR/manifest.json              config, seeds, schema version, per split: shards, counts, hashes,
                                   the target selection's candidates and dropped targets, maneuver mix
    DIR/<split>/shard-00000.npz    episodes (tracks at 2 Hz, layout, signals) and their instances

Instances are selected as the nuScenes prediction challenge selects them unless the config says
otherwise (``DatasetConfig.target_selection``): a target standing over its whole window is dropped,
and generation runs as many episodes as the requested counts need.

Each shard holds whole episodes, so no episode feeds two splits. A shard is written under a
temporary name and renamed; the manifest is rewritten atomically after every finished shard, so an
interrupted run resumes (finished shards are kept, verified by their hash) and ends with the same
files as an uninterrupted one. Shard contents depend only on (seed, split, shard index).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from envs.config import PEDESTRIAN, ConfigBase, LayoutConfig, TrafficConfig, WorldConfig, _fail
from envs.geometry import world_to_target
from envs.instances import target_inputs
from envs.layout import sample_layout
from envs.world import World
from training.cores import usable_cores

__all__ = ["DatasetConfig", "PRESETS", "SPLITS", "SCHEMA_VERSION", "TARGET_SELECTIONS", "generate", "load_manifest",
           "ManifestError", "rollout_episode", "extract_instances", "maneuver_label"]

SCHEMA_VERSION = 2
#: what each schema version changed (named when an older dataset folder is refused)
SCHEMA_CHANGES = {
    2: "targets are selected by DatasetConfig.target_selection (the nuScenes challenge drops targets that stand "
       "over their whole window), the manifest records candidates and dropped targets per split, and maneuver "
       "labels come from the motion up to the last moving sample",
}
SPLITS = ("train", "val", "test", "test_unseen")
#: maneuver labels of an instance (from its ground-truth future)
MANEUVERS = ("left", "straight", "right", "stopped")
#: which agents with a full history and future become instances (``DatasetConfig.target_selection``)
TARGET_SELECTIONS = ("challenge", "all")


@dataclass(frozen=True)
class DatasetConfig(ConfigBase):
    """What a dataset holds and how it is generated."""

    preset: str = "custom"
    split_sizes: tuple[int, int, int, int] = (400, 100, 100, 100)
    """Instances in train, val, test and test_unseen."""
    seen_layouts: int = 3
    """Random layouts shared by train, val and test."""
    unseen_layouts: int = 2
    """Further layouts used only by test_unseen."""
    episode_s: float = 20.0
    """Simulated seconds recorded per episode (after the world's warm-up)."""
    episodes_per_shard: int = 4
    history_s: float = 2.0
    future_s: float = 6.0
    max_neighbours: int = 24
    include_pedestrians: bool = False
    """Pedestrians are targets too (they are always neighbours)."""
    target_selection: str = "challenge"
    """Which candidates (agents with a full history and future at a sample time) become instances.
    ``challenge``: as the nuScenes prediction challenge, drop a target that stands over its whole
    window (history and future, ``history_s + future_s``): one whose every sampled position lies within
    ``stationary_radius_m`` of its position at the window's start. Distance from the start, not path
    length, so the jitter of a vehicle held in a queue never adds up to motion; a vehicle that waits
    and then drives off, or brakes to a stop, leaves the radius and stays. ``all``: every candidate.
    Dropped targets still appear as neighbours and in the rasters."""
    stationary_radius_m: float = 1.0
    """m: the radius of ``challenge`` (only with that selection)."""
    world: WorldConfig = field(default_factory=lambda: WorldConfig(traffic=TrafficConfig(warmup_s=30.0)))
    seed: int = 0

    def __post_init__(self) -> None:
        cn = type(self).__name__
        s = self.split_sizes
        ok = isinstance(s, (tuple, list)) and len(s) == len(SPLITS)
        if not (ok and all(isinstance(x, int) and x >= 0 for x in s)):
            _fail(cn, "split_sizes", f"must be {len(SPLITS)} non-negative instance counts {SPLITS}, got {s!r}")
        object.__setattr__(self, "split_sizes", tuple(int(x) for x in s))
        self._int_range("seen_layouts", 1)
        self._int_range("unseen_layouts", 1)
        self._int_range("episodes_per_shard", 1)
        self._int_range("max_neighbours", 1, 512)
        self._int_range("seed", 0)
        self._positive("episode_s", "history_s", "future_s")
        if isinstance(self.world, dict):
            object.__setattr__(self, "world", WorldConfig.from_dict(self.world))
        elif not isinstance(self.world, WorldConfig):
            _fail(cn, "world", f"must be a WorldConfig or a dict, got {type(self.world).__name__}")
        if self.world.random_layout:
            _fail(cn, "world", "random_layout must be False: datasets draw their own layout pools")
        hz = self.world.history_hz
        for name in ("history_s", "future_s"):
            n = getattr(self, name) * hz
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                _fail(cn, name, f"must be a whole number (>= 1) of {1 / hz:g} s samples")
        if self.episode_s * hz < self.history_steps + self.future_steps + 1:
            _fail(cn, "episode_s", "is too short to hold one history and one future")
        if not isinstance(self.include_pedestrians, bool):
            _fail(cn, "include_pedestrians", f"must be a bool, got {self.include_pedestrians!r}")
        if self.target_selection not in TARGET_SELECTIONS:
            _fail(cn, "target_selection", f"{self.target_selection!r} is not one of {', '.join(TARGET_SELECTIONS)}")
        self._positive("stationary_radius_m")
        if self.target_selection != "challenge" and self.stationary_radius_m != 1.0:
            _fail(cn, "stationary_radius_m", f"applies to target_selection 'challenge' only "
                  f"(target_selection is {self.target_selection!r})")

    @property
    def history_steps(self) -> int:
        return int(round(self.history_s * self.world.history_hz))

    @property
    def future_steps(self) -> int:
        return int(round(self.future_s * self.world.history_hz))


DatasetConfig._nested = {"world": WorldConfig}

#: presets: the nuscenes one has the official prediction-challenge split sizes; all select their
#: targets by the challenge's rule (``target_selection`` "challenge", the DatasetConfig default)
PRESETS: dict[str, dict[str, Any]] = {
    "small": {"split_sizes": (400, 100, 100, 100), "seen_layouts": 3, "unseen_layouts": 2, "episodes_per_shard": 2,
              "target_selection": "challenge"},
    "default": {"split_sizes": (8000, 2000, 2000, 2000), "seen_layouts": 16, "unseen_layouts": 4,
                "target_selection": "challenge"},
    "nuscenes": {"split_sizes": (32186, 8560, 9041, 9041), "seen_layouts": 48, "unseen_layouts": 8,
                 "episodes_per_shard": 8, "target_selection": "challenge"},
}


def preset_config(name: str, **overrides: Any) -> DatasetConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return DatasetConfig.from_dict({**PRESETS[name], "preset": name, **overrides})


# ----------------------------------------------------------------------------------------------
# layouts and seeds
def layout_pools(cfg: DatasetConfig) -> tuple[list[LayoutConfig], list[LayoutConfig]]:
    """The seen and unseen layout pools (disjoint by construction and checked)."""
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(101,)))
    seen = [sample_layout(rng) for _ in range(cfg.seen_layouts)]
    rng_u = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(202,)))
    unseen = []
    while len(unseen) < cfg.unseen_layouts:
        lay = sample_layout(rng_u)
        if lay not in seen:
            unseen.append(lay)
    return seen, unseen


def episode_seed(cfg: DatasetConfig, split: str, episode: int) -> int:
    ss = np.random.SeedSequence(cfg.seed, spawn_key=(SPLITS.index(split), episode))
    return int(ss.generate_state(1)[0])


# ----------------------------------------------------------------------------------------------
# rollouts
def rollout_episode(world_cfg: WorldConfig, layout: LayoutConfig, seed: int, episode_s: float) -> dict[str, np.ndarray]:
    """Run one episode and return its tracks, sampled at ``history_hz`` (world frame)."""
    world = World(world_cfg.replace(layout=layout), seed=seed)
    n = int(round(episode_s * world_cfg.history_hz))
    A = world.A
    k_arms = layout.num_arms
    out = {
        "pos": np.zeros((n, A, 2), np.float64), "heading": np.zeros((n, A), np.float32),
        "state": np.zeros((n, A, 3), np.float32), "id": np.full((n, A), -1, np.int32),
        "cls": np.zeros((n, A), np.int8), "length": np.zeros((n, A), np.float32),
        "width": np.zeros((n, A), np.float32), "turn": np.full((n, A), -1, np.int8),
        "vsig": np.zeros((n, k_arms), np.uint8), "psig": np.zeros((n, k_arms), np.uint8),
    }
    L = world.layout
    for k in range(n):
        world.step(world_cfg.steps_per_sample)
        act = world.active
        out["pos"][k] = world.pos
        out["heading"][k] = world.heading
        out["state"][k] = np.stack((world.speed, world.accel, world.yaw_rate), 1)
        out["id"][k] = np.where(act, world.agent_id, -1)
        out["cls"][k] = world.cls
        out["length"][k] = world.length
        out["width"][k] = world.width
        veh = act[: world.V]
        out["turn"][k, : world.V] = np.where(veh, L.route_turn[world.path[: world.V]], -1)
        vs, ps = world.signals.state(world.time - 1e-9)
        out["vsig"][k], out["psig"][k] = vs, ps
    return out


def extract_instances(tracks: dict[str, np.ndarray], cfg: DatasetConfig) -> tuple[dict[str, np.ndarray], int]:
    """The instances of one episode and its number of candidates.

    A candidate is an agent (a vehicle; a pedestrian too with ``include_pedestrians``) with a full
    history and future at a sample time; ``cfg.target_selection`` decides which candidates become
    instances (see :class:`DatasetConfig`). Every agent in the interaction space is a neighbour,
    selected or not. Instance arrays are ordered by (sample, slot); ``candidate`` is each instance's
    index among the episode's candidates in that order.
    """
    H, F, Nmax = cfg.history_steps, cfg.future_steps, cfg.max_neighbours
    rc = cfg.world.raster
    ids, pos = tracks["id"], tracks["pos"]
    n, A = ids.shape
    challenge = cfg.target_selection == "challenge"
    r2 = cfg.stationary_radius_m ** 2
    n_cand = 0
    rows: dict[str, list] = {k: [] for k in ("k", "slot", "hist", "future", "nb_hist", "nb_mask", "nb_cls",
                                              "origin", "heading", "maneuver", "cls", "agent_id", "candidate")}
    for k in range(H, n - F):
        win = ids[k - H : k + F + 1]
        full = (win == ids[k][None, :]).all(0) & (ids[k] >= 0)
        if not cfg.include_pedestrians:
            full &= tracks["cls"][k] != PEDESTRIAN
        cand = np.flatnonzero(full)
        cand_index = n_cand + np.arange(len(cand))
        n_cand += len(cand)
        if challenge and len(cand):
            w = pos[k - H : k + F + 1, cand]  # [H+1+F, n, 2]: the whole window of each candidate
            d = w - w[:1]
            moving = (d[..., 0] ** 2 + d[..., 1] ** 2).max(0) >= r2
            cand, cand_index = cand[moving], cand_index[moving]
        targets = cand
        if len(targets) == 0:
            continue
        valid_h = ids[k - H : k + 1] == ids[k][None, :]  # [H+1, A]: same agent in the slot
        valid_h &= (ids[k] >= 0)[None, :]
        for a, ci in zip(targets, cand_index, strict=True):
            o, h = pos[k, a], float(tracks["heading"][k, a])
            # the same builder serves the envs' predictor inputs (envs.instances), so both agree
            t_in = target_inputs(pos[k - H : k + 1], tracks["state"][k - H : k + 1], valid_h, tracks["cls"][k], int(a),
                                 o, h, (rc.ahead_m, rc.behind_m, rc.side_m), Nmax)
            fut = world_to_target(pos[k + 1 : k + F + 1, a], o, h).astype(np.float32)
            nb_hist, nb_mask, nb_cls = t_in["nb_hist"], t_in["nb_mask"], t_in["nb_cls"]
            rows["k"].append(k)
            rows["slot"].append(a)
            rows["hist"].append(t_in["hist"])
            rows["future"].append(fut)
            rows["nb_hist"].append(nb_hist)
            rows["nb_mask"].append(nb_mask)
            rows["nb_cls"].append(nb_cls)
            rows["origin"].append(o)
            rows["heading"].append(h)
            rows["maneuver"].append(maneuver_label(fut))
            rows["cls"].append(tracks["cls"][k, a])
            rows["agent_id"].append(ids[k, a])
            rows["candidate"].append(ci)
    dtypes = {"k": np.int32, "slot": np.int32, "hist": np.float32, "future": np.float32, "nb_hist": np.float32,
              "nb_mask": bool, "nb_cls": np.int8, "origin": np.float64, "heading": np.float64,
              "maneuver": np.int8, "cls": np.int8, "agent_id": np.int32, "candidate": np.int32}
    shapes = {"hist": (H + 1, 5), "future": (F, 2), "nb_hist": (Nmax, H + 1, 5), "nb_mask": (Nmax, H + 1),
              "nb_cls": (Nmax,), "origin": (2,)}
    out = {key: (np.asarray(v, dtypes[key]) if v else np.zeros((0, *shapes.get(key, ())), dtypes[key]))
           for key, v in rows.items()}
    return out, n_cand


#: m: a future that never leaves this radius of the origin is "stopped"
STOPPED_RADIUS_M = 2.0
#: m: a future step (0.5 s at 2 Hz) at least this long is motion (0.5 m/s); shorter ones are standing
MOVING_STEP_M = 0.25
#: m: the final heading is the direction of this much travel, up to the end of the last moving step
HEADING_CHORD_M = 1.0
#: rad: a heading change beyond this is a turn
TURN_RAD = float(np.radians(30.0))


def maneuver_label(future: np.ndarray) -> int:
    """The maneuver of a target-frame future ``[F, 2]`` (m; +y ahead, +x right): 3 ``stopped`` if it
    never leaves ``STOPPED_RADIUS_M`` of the origin, else 0 ``left``, 1 ``straight`` or 2 ``right`` by
    the heading change (counter-clockwise positive, beyond +-``TURN_RAD`` a turn) from the target's
    heading at t_pred to its heading at the end of its motion: the direction of its last
    ``HEADING_CHORD_M`` of travel up to the end of its last moving step (>= ``MOVING_STEP_M``; the last
    step if it only creeps). So a vehicle that turns and then stops mid-turn keeps its turn, and the
    standing samples at the end of a future (or a held vehicle's jitter) do not decide its heading.
    """
    path = np.vstack((np.zeros((1, 2)), np.asarray(future, np.float64)))  # [F+1, 2]: from the origin
    if np.hypot(path[:, 0], path[:, 1]).max() < STOPPED_RADIUS_M:
        return 3
    step = np.hypot(*np.diff(path, axis=0).T)  # [F]
    moving = np.flatnonzero(step >= MOVING_STEP_M)
    end = int(moving[-1]) + 1 if len(moving) else len(step)  # path index where the last moving step ends
    # walk back from `end` until the travelled distance reaches the chord (or the origin)
    back = np.cumsum(step[:end][::-1])  # travel from `end` back to path[end - 1 - j]
    j = int(np.searchsorted(back, HEADING_CHORD_M))
    start = max(end - 1 - j, 0)
    d = path[end] - path[start]
    turn = np.arctan2(-d[0], d[1])  # heading change from +y, counter-clockwise positive (+x is right)
    if turn > TURN_RAD:
        return 0
    if turn < -TURN_RAD:
        return 2
    return 1


# ----------------------------------------------------------------------------------------------
# shards
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; the final file gets the usual mode
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def build_shard(cfg: DatasetConfig, split: str, shard: int) -> dict[str, np.ndarray]:
    """The arrays of one shard: its episodes' tracks and instances (deterministic)."""
    seen, unseen = layout_pools(cfg)
    pool = unseen if split == "test_unseen" else seen
    eps, inst_parts, track_parts, layouts = [], [], [], []
    offset = cand_offset = 0
    for j in range(cfg.episodes_per_shard):
        e = shard * cfg.episodes_per_shard + j
        seed = episode_seed(cfg, split, e)
        layout = pool[int(np.random.default_rng(seed).integers(len(pool)))]
        tr = rollout_episode(cfg.world, layout, seed, cfg.episode_s)
        ins, n_cand = extract_instances(tr, cfg)
        ins["episode"] = np.full(len(ins["k"]), j, np.int32)
        ins["k"] = ins["k"] + offset  # index into the shard's concatenated track samples
        ins["candidate"] = ins["candidate"] + cand_offset  # index among the shard's candidates
        offset += tr["id"].shape[0]
        cand_offset += n_cand
        track_parts.append(tr)
        inst_parts.append(ins)
        eps.append((e, seed, tr["id"].shape[0], n_cand))
        layouts.append(json.dumps(layout.to_dict()))
    arrays: dict[str, np.ndarray] = {}
    K = max(t["vsig"].shape[1] for t in track_parts)
    for key in track_parts[0]:
        parts = [t[key] for t in track_parts]
        if key in ("vsig", "psig"):
            parts = [np.pad(p, ((0, 0), (0, K - p.shape[1]))) for p in parts]
        arrays[f"trk_{key}"] = np.concatenate(parts)
    for key in inst_parts[0]:
        arrays[f"inst_{key}"] = np.concatenate([p[key] for p in inst_parts])
    arrays["ep_index"] = np.array([ep[0] for ep in eps], np.int64)
    arrays["ep_seed"] = np.array([ep[1] for ep in eps], np.int64)
    arrays["ep_samples"] = np.array([ep[2] for ep in eps], np.int64)
    arrays["ep_candidates"] = np.array([ep[3] for ep in eps], np.int64)
    arrays["ep_layout"] = np.array(layouts)
    arrays["schema_version"] = np.array(SCHEMA_VERSION)
    return arrays


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> str:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write_bytes(path, buf.getvalue())
    return _sha256(path)


def _shard_job(args) -> tuple[str, int, int, int, str]:
    cfg_dict, root, split, shard = args
    cfg = DatasetConfig.from_dict(cfg_dict)
    arrays = build_shard(cfg, split, shard)
    path = Path(root) / split / f"shard-{shard:05d}.npz"
    n_cand = int(arrays["ep_candidates"].sum())
    return split, shard, int(len(arrays["inst_k"])), n_cand, write_shard(path, arrays)


# ----------------------------------------------------------------------------------------------
# manifest
class ManifestError(ValueError):
    """A dataset folder, manifest or shard that is missing, altered or of another kind."""


def _manifest_path(root: Path) -> Path:
    return Path(root) / "manifest.json"


def load_manifest(root: str | os.PathLike) -> dict[str, Any]:
    path = _manifest_path(Path(root))
    if not path.exists():
        raise ManifestError(f"{path}: no manifest (not a dataset folder, or its generation never finished a shard)")
    try:
        man = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ManifestError(f"{path}: not valid JSON ({e})") from e
    version = man.get("schema_version")
    if version != SCHEMA_VERSION:
        changes = "; ".join(f"version {v}: {c}" for v, c in sorted(SCHEMA_CHANGES.items())
                            if not isinstance(version, int) or version < v)
        raise ManifestError(f"{path}: schema version {version!r}, this code reads {SCHEMA_VERSION}"
                            + (f" ({changes})" if changes else "")
                            + "; regenerate the dataset with `jam generate` into a new folder")
    return man


def _write_manifest(root: Path, man: dict[str, Any]) -> None:
    _atomic_write_bytes(_manifest_path(root), (json.dumps(man, indent=1, sort_keys=True) + "\n").encode())


def generate(cfg: DatasetConfig, root: str | os.PathLike, workers: int | None = None, progress: bool = True,
             max_shards: int | None = None) -> dict[str, Any]:
    """Generate (or resume) the dataset ``cfg`` into ``root``; returns the manifest.

    ``max_shards`` stops after that many new shards (for tests of interrupted runs).
    """
    from tqdm import tqdm

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    cfg_dict = cfg.to_dict()
    if _manifest_path(root).exists():
        man = load_manifest(root)
        if man["config"] != json.loads(json.dumps(cfg_dict)):
            raise ManifestError(f"{root} holds another dataset (preset {man['config'].get('preset')!r}, "
                                f"seed {man['config'].get('seed')}); use another --out or the same settings")
    else:
        man = {"schema_version": SCHEMA_VERSION, "config": json.loads(json.dumps(cfg_dict)), "created": time.time(),
               "splits": {s: {"target": n, "shards": {}} for s, n in zip(SPLITS, cfg.split_sizes, strict=True)}}
        _write_manifest(root, man)
    # keep finished shards whose file still matches its hash; anything else is redone
    for s in SPLITS:
        for key, sh in list(man["splits"][s]["shards"].items()):
            p = root / s / sh["file"]
            if not p.exists() or _sha256(p) != sh["sha256"]:
                del man["splits"][s]["shards"][key]
    done_new = 0
    total = sum(cfg.split_sizes)
    bar = tqdm(total=total, desc="generate", unit="inst", disable=not progress)

    def show() -> None:
        bar.n = sum(min(_have(man, s), man["splits"][s]["target"]) for s in SPLITS)
        bar.refresh()

    show()
    workers = max(1, workers if workers is not None else usable_cores())
    pool = None
    try:
        while True:
            jobs = _next_jobs(man, workers)
            if not jobs:
                break
            if max_shards is not None:
                jobs = jobs[: max(0, max_shards - done_new)]
                if not jobs:
                    break
            args = [(cfg_dict, str(root), s, i) for s, i in jobs]
            if workers > 1 and len(args) > 1:
                if pool is None:
                    import multiprocessing as mp

                    # fork where there is one: workers need not re-import the caller's main module
                    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
                    pool = mp.get_context(method).Pool(workers)
                results = pool.map(_shard_job, args)
            else:
                results = [_shard_job(a) for a in args]
            for split, shard, n_inst, n_cand, sha in results:
                man["splits"][split]["shards"][str(shard)] = {"file": f"shard-{shard:05d}.npz", "instances": n_inst,
                                                             "candidates": n_cand, "sha256": sha}
                done_new += 1
            _write_manifest(root, man)
            show()
            _check_yield(man, cfg)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        bar.close()
    if all(_have(man, s) >= man["splits"][s]["target"] for s in SPLITS):
        _finalize(root, man)
    return man


#: finished shards of a split that may yield no instance at all before generation gives up
NO_YIELD_SHARDS = 16


def _check_yield(man: dict, cfg: DatasetConfig) -> None:
    """Refuse to generate forever: a split that still wants instances after ``NO_YIELD_SHARDS`` shards
    without one is an error naming the settings that decide what becomes an instance."""
    for s in SPLITS:
        sp = man["splits"][s]
        if sp["target"] > 0 and len(sp["shards"]) >= NO_YIELD_SHARDS and _have(man, s) == 0:
            cand = sum(sh["candidates"] for sh in sp["shards"].values())
            raise ValueError(f"split {s!r}: {len(sp['shards'])} shards gave no instance ({cand} candidates; "
                             f"target_selection {cfg.target_selection!r}, stationary_radius_m "
                             f"{cfg.stationary_radius_m:g}, episode_s {cfg.episode_s:g}, include_pedestrians "
                             f"{cfg.include_pedestrians}): these settings select nothing")


def _have(man: dict, split: str) -> int:
    """Instances available in the contiguous run of finished shards 0, 1, 2, ..."""
    shards = man["splits"][split]["shards"]
    n, i = 0, 0
    while str(i) in shards:
        n += shards[str(i)]["instances"]
        i += 1
    return n


def _next_jobs(man: dict, workers: int) -> list[tuple[str, int]]:
    """The next wave of shards still needed (lowest indices first), at most ``workers`` of them.
    Missing shards count as the mean size of the finished ones, so a wave seldom overshoots; a
    shard past a split's target is dropped at the end, and the result does not depend on waves."""
    known = [sh["instances"] for sp in man["splits"].values() for sh in sp["shards"].values()]
    guess = max(1.0, float(np.mean(known))) if known else 1.0
    per_split = []
    for s in SPLITS:
        target = man["splits"][s]["target"]
        shards = man["splits"][s]["shards"]
        have, i, todo = 0.0, 0, []
        while have < target:
            if str(i) in shards:
                have += shards[str(i)]["instances"]
            else:
                todo.append((s, i))
                have += guess
            i += 1
        per_split.append(todo)
    jobs = []
    while any(per_split) and len(jobs) < workers:  # interleave the splits
        for todo in per_split:
            if todo and len(jobs) < workers:
                jobs.append(todo.pop(0))
    return jobs


def _finalize(root: Path, man: dict) -> None:
    """Record how many instances of each shard the split uses; drop shards past the target. Per split,
    record the selection: ``candidates`` (examined in order until the target was reached: every
    candidate of a wholly used shard, those up to the last used instance of a partly used one),
    ``dropped`` (candidates that did not become instances) and the ``maneuver`` mix of the instances."""
    for s in SPLITS:
        sp = man["splits"][s]
        target, have, i, cand = sp["target"], 0, 0, 0
        mix = np.zeros(len(MANEUVERS), np.int64)
        keep = {}
        while have < target:
            sh = sp["shards"][str(i)]
            use = min(sh["instances"], target - have)
            keep[str(i)] = {**sh, "used": use}
            with np.load(root / s / sh["file"], allow_pickle=False) as z:
                mix += np.bincount(z["inst_maneuver"][:use], minlength=len(MANEUVERS))
                cand += sh["candidates"] if use == sh["instances"] else int(z["inst_candidate"][use - 1]) + 1
            have += use
            i += 1
        for key, sh in sp["shards"].items():
            if key not in keep:
                (root / s / sh["file"]).unlink(missing_ok=True)
        sp["shards"] = keep
        sp["instances"] = have
        sp["candidates"] = cand
        sp["dropped"] = cand - have
        sp["maneuver"] = dict(zip(MANEUVERS, mix.tolist(), strict=True))
    man["complete"] = True
    _write_manifest(root, man)
