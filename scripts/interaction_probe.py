"""How much the benchmark's futures depend on the other agents, measured in the simulator itself.

For every instance of the first episodes of a preset's split, the target's future as simulated (the
dataset's ground truth) is set against a counterfactual: the same world at the same instant,
copied, with every other agent (vehicles and pedestrians) taken out and no new arrivals, so the
target drives alone on the same road under the same signals. The world's step is deterministic
(its random draws only decide arrivals), so the distance between the two futures is what the other
agents did to the target: a queue it waited in, a leader it followed, a gap it yielded for. Every
copy is also replayed untouched, which must give back the ground truth: the floor of the probe.

    python scripts/interaction_probe.py OUT.md OUT.json [--preset nuscenes] [--split test] [--episodes 16]

The instances are each episode's extracted ones (``training.datagen.extract_instances``: the
challenge's selection of moving targets), before a split's cap on instances keeps a share of them.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.geometry import world_to_target  # noqa: E402
from envs.world import World  # noqa: E402
from training.datagen import (  # noqa: E402
    MANEUVERS,
    SPLITS,
    _atomic_write_bytes,
    episode_seed,
    extract_instances,
    layout_pools,
    preset_config,
    rollout_episode,
)

#: m: the fractions of instances whose futures differ by more than these at the horizon's end
THRESHOLDS_M = (0.5, 1.0, 2.0, 4.0, 8.0)


def _alone(world: World, slot: int) -> World:
    """``world`` with every agent but ``slot`` removed and the arrivals stopped."""
    for j in np.flatnonzero(world.active):
        if j != slot:
            world.remove(int(j))
    world._arrival_p = np.zeros_like(world._arrival_p)  # the draws still run; none arrives
    for q in world._waiting.values():
        q.clear()
    world._n_waiting = 0
    return world


def _future(world: World, slot: int, agent_id: int, steps: int, per_sample: int) -> np.ndarray:
    """The slot's world positions over the next ``steps`` samples [steps, 2]; NaN once it has left."""
    out = np.full((steps, 2), np.nan)
    for t in range(steps):
        world.step(per_sample)
        if world.agent_id[slot] != agent_id:
            break
        out[t] = world.pos[slot]
    return out


def probe(preset: str = "nuscenes", split: str = "test", episodes: int = 16, progress: bool = True) -> dict:
    from tqdm import tqdm

    if split not in SPLITS:
        raise ValueError(f"--split {split!r} does not exist; splits: {', '.join(SPLITS)}")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    cfg = preset_config(preset)
    seen, unseen = layout_pools(cfg)
    pool = unseen if split == "test_unseen" else seen
    F, per_sample = cfg.future_steps, cfg.world.steps_per_sample
    alone_fde, alone_ade, replay_fde, maneuver, neighbours, left = [], [], [], [], [], []
    for e in tqdm(range(episodes), desc=f"interaction probe, {preset} {split}", unit="episode", disable=not progress):
        seed = episode_seed(cfg, split, e)
        layout = pool[int(np.random.default_rng(seed).integers(len(pool)))]
        tracks = rollout_episode(cfg.world, layout, seed, cfg.episode_s)
        ins, _ = extract_instances(tracks, cfg)
        world = World(cfg.world.replace(layout=layout), seed=seed)
        at = -1  # the sample the world has recorded last (sample k is taken after k + 1 samples' steps)
        for k in np.unique(ins["k"]):
            world.step(per_sample * (int(k) - at))
            at = int(k)
            snap = pickle.dumps(world)
            for i in np.flatnonzero(ins["k"] == k):
                a, aid = int(ins["slot"][i]), int(ins["agent_id"][i])
                o, h = ins["origin"][i], float(ins["heading"][i])
                gt = ins["future"][i].astype(np.float64)
                rep = world_to_target(_future(pickle.loads(snap), a, aid, F, per_sample), o, h)
                alo = world_to_target(_future(_alone(pickle.loads(snap), a), a, aid, F, per_sample), o, h)
                replay_fde.append(float(np.linalg.norm(rep[-1] - gt[-1])))
                d = np.linalg.norm(alo - gt, axis=1)
                stay = ~np.isnan(d)  # alone, a target can reach its exit and leave before the horizon
                left.append(not stay.all())
                alone_fde.append(float(d[stay][-1]) if stay.any() else 0.0)  # at its last sample: a lower bound
                alone_ade.append(float(np.mean(d[stay])) if stay.any() else 0.0)
                maneuver.append(int(ins["maneuver"][i]))
                neighbours.append(int((ins["nb_cls"][i] >= 0).sum()))
    fde, ade, rfde = np.array(alone_fde), np.array(alone_ade), np.array(replay_fde)
    man, gone = np.array(maneuver), np.array(left, bool)
    if np.isnan(rfde).any() or rfde.max() > 1e-3:
        # the untouched copy must give back the ground truth, or the counterfactual means nothing
        raise RuntimeError(f"interaction_probe: a world copy replayed {np.nanmax(rfde):.3g} m off its ground truth "
                           "(the world step or its pickling is not deterministic)")

    def summary(sel: np.ndarray) -> dict:
        return {"instances": int(sel.sum()),
                "fde_m": {"median": float(np.median(fde[sel])), "mean": float(fde[sel].mean()),
                          "p90": float(np.quantile(fde[sel], 0.9))},
                "ade_m": {"median": float(np.median(ade[sel])), "mean": float(ade[sel].mean())},
                "fraction_fde_above_m": {str(t): float((fde[sel] > t).mean()) for t in THRESHOLDS_M},
                "fraction_left_early": float(gone[sel].mean())}

    every = np.ones(len(fde), bool)
    return {"preset": preset, "split": split, "episodes": episodes, "horizon_s": cfg.future_s,
            "replay_max_fde_m": float(rfde.max()), "all": summary(every),
            "with_a_neighbour": summary(np.array(neighbours) > 0),
            "by_maneuver": {m: summary(man == j) for j, m in enumerate(MANEUVERS) if (man == j).any()}}


def markdown(rep: dict) -> str:
    th = THRESHOLDS_M
    lines = [f"# Interaction probe: {rep['preset']} {rep['split']}, {rep['episodes']} episodes, "
             f"{rep['all']['instances']} instances", "",
             f"Distance between each target's simulated {rep['horizon_s']:g} s future and its future with every "
             "other agent removed from the world at the prediction instant (m). The untouched replay of every "
             f"copy gives back the ground truth to {rep['replay_max_fde_m']:.1e} m. \"left early\": alone, the "
             "target reached its exit and left the world before the horizon; its FDE is then taken at its last "
             "sample (a lower bound).", "",
             "| instances | n | FDE median | FDE mean | FDE p90 | ADE median | "
             + " | ".join(f"FDE > {t:g} m" for t in th) + " | left early |",
             "|---|---:|---:|---:|---:|---:|" + "---:|" * (len(th) + 1)]
    rows = [("all", rep["all"]), ("with a neighbour", rep["with_a_neighbour"])]
    rows += [(f"maneuver: {m}", s) for m, s in rep["by_maneuver"].items()]
    for name, s in rows:
        lines.append(f"| {name} | {s['instances']} | {s['fde_m']['median']:.2f} | {s['fde_m']['mean']:.2f} | "
                     f"{s['fde_m']['p90']:.2f} | {s['ade_m']['median']:.2f} | "
                     + " | ".join(f"{100 * s['fraction_fde_above_m'][str(t)]:.1f}%" for t in th)
                     + f" | {100 * s['fraction_left_early']:.1f}% |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("md", type=Path)
    ap.add_argument("json", type=Path)
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--split", default="test")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    try:
        rep = probe(args.preset, args.split, args.episodes, progress=not args.quiet)
    except ValueError as e:
        raise SystemExit(f"interaction_probe: {e}") from e
    md = markdown(rep)
    _atomic_write_bytes(args.json, (json.dumps(rep, indent=2) + "\n").encode())
    _atomic_write_bytes(args.md, md.encode())
    print(md, end="")


if __name__ == "__main__":
    main()
