"""Soak test: many env steps with random actions on random layouts, plain resets, both APIs.

    python bench/soak.py [--steps 100000] [--api both|gym|pettingzoo] [--seed 0]

Each API (the Gymnasium ``IntersectionEnv`` and the PettingZoo ``parallel_env``) runs ``--steps``
steps of one env built with ``world={"random_layout": True}``: random actions, a plain ``reset()``
whenever the episode ends (a new world, and so a new layout, every ``episodes_per_world`` episodes
in the Gym env, at every reset in the PettingZoo one). Nothing stops the run: an exception is
caught, counted by type (the first traceback of each type is kept, with the step, the layout and
the last seed) and followed by a ``reset(seed=...)`` with a fresh seed, so that one run reports all
of them. Every observation, reward and info value is checked for non-finite values and every
observation against its space. Resident memory (VmRSS) is sampled through the run.

It passes (exit 0) only with zero exceptions, zero non-finite values, zero observations outside
their spaces and no memory growth: for each API, the peak RSS of the second half of its run may
exceed the peak of the first half by less than ``--max-growth-mb`` (50). (Peaks, not means: a
bounded cache that fills early, such as the 128 layouts of ``envs.layout.cached_layout``, is no
leak; a leak grows the second half's peak by half of all it leaks.) The last line printed is one
JSON object with the figures and ``"passed"``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import sys
import time
import traceback
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import envs  # noqa: E402,F401
from envs import intersection_v1  # noqa: E402
from envs.intersection_env import IntersectionEnv  # noqa: E402

WORLD = {"random_layout": True}


def rss_mb() -> float:
    """Resident set size now (MB), from /proc; where there is none, the peak from getrusage."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


class Tally:
    """Everything one API's run found."""

    def __init__(self, api: str):
        self.api = api
        self.exceptions: collections.Counter[str] = collections.Counter()
        self.first_tracebacks: dict[str, dict] = {}
        self.nonfinite = 0
        self.first_nonfinite: dict | None = None
        self.outside_space = 0
        self.first_outside: dict | None = None
        self.episodes = 0
        self.ends: collections.Counter[str] = collections.Counter()
        self.layouts: set = set()
        self.rss: list[tuple[int, float]] = []
        self.steps = 0
        self.last_seed: int | None = None

    def context(self, env) -> dict:
        world = getattr(env, "world", None)
        return {"step": self.steps, "episode": self.episodes, "last_seed": self.last_seed,
                "layout": repr(world.layout.config) if world is not None else None}

    def exception(self, env, where: str, exc: BaseException) -> None:
        name = type(exc).__name__
        self.exceptions[name] += 1
        if name not in self.first_tracebacks:
            self.first_tracebacks[name] = {"where": where, **self.context(env),
                                           "traceback": "".join(traceback.format_exception(exc))}

    def check(self, env, space, obs: dict, reward: float, info: dict, where: str) -> None:
        bad = [k for k, v in obs.items() if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all()]
        if not np.isfinite(reward):
            bad.append("reward")
        bad += [f"info.{k}" for k, v in info.items() if isinstance(v, float) and not np.isfinite(v)]
        if bad:
            self.nonfinite += 1
            if self.first_nonfinite is None:
                self.first_nonfinite = {"where": where, "keys": bad, **self.context(env)}
        if not space.contains(obs):
            self.outside_space += 1
            if self.first_outside is None:
                self.first_outside = {"where": where, **self.context(env),
                                      "keys": [k for k in obs if not space[k].contains(obs[k])]}

    def summary(self, max_growth_mb: float) -> dict:
        mem = [m for _, m in self.rss] or [rss_mb()]
        half = max(1, len(mem) // 2)
        first, second = max(mem[:half]), max(mem[half:] or mem[-1:])
        growth = second - first
        passed = (not self.exceptions and self.nonfinite == 0 and self.outside_space == 0
                  and growth < max_growth_mb)
        return {"steps": self.steps, "episodes": self.episodes, "episode_ends": dict(self.ends),
                "layouts": len(self.layouts), "exceptions": sum(self.exceptions.values()),
                "exceptions_by_type": dict(self.exceptions), "first_tracebacks": self.first_tracebacks,
                "nonfinite": self.nonfinite, "first_nonfinite": self.first_nonfinite,
                "outside_space": self.outside_space, "first_outside_space": self.first_outside,
                "rss_mb_first_half_peak": round(first, 1), "rss_mb_second_half_peak": round(second, 1),
                "rss_growth_mb": round(growth, 1), "rss_mb_peak": round(max(mem), 1),
                "rss_mb_samples": [(s, round(m, 1)) for s, m in self.rss], "passed": passed}


def end_kind(info: dict, trunc: bool) -> str:
    for k in ("arrived", "collided", "offroad"):
        if info.get(k):
            return k
    return "truncated" if trunc else "other"


def soak_gym(steps: int, seed: int, bar: tqdm, rss_every: int) -> Tally:
    t = Tally("gym")
    rng = np.random.default_rng(seed)

    def fresh(env):
        for _ in range(1000):  # a reset that fails is counted, and another seed tried
            t.last_seed = int(rng.integers(2**31 - 1))
            try:
                obs, _ = env.reset(seed=t.last_seed)
                return obs
            except Exception as e:  # noqa: BLE001  (the soak counts everything)
                t.exception(env, "reset(seed)", e)
        raise RuntimeError("1000 seeded resets failed in a row")

    env = IntersectionEnv(world=WORLD)
    env.action_space.seed(seed)
    obs = fresh(env)
    t.layouts.add(env.world.layout.config)
    t.check(env, env.observation_space, obs, 0.0, {}, "reset(seed)")
    while t.steps < steps:
        try:
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            t.steps += 1
            t.check(env, env.observation_space, obs, r, info, "step")
            if term or trunc:
                t.episodes += 1
                t.ends[end_kind(info, trunc)] += 1
                obs, info = env.reset()
                t.layouts.add(env.world.layout.config)
                t.check(env, env.observation_space, obs, 0.0, info, "reset()")
        except Exception as e:  # noqa: BLE001
            t.steps += 1
            t.exception(env, "step/reset()", e)
            obs = fresh(env)
        bar.update(1)
        if t.steps % rss_every == 0:
            t.rss.append((t.steps, rss_mb()))
            bar.set_postfix(api="gym", exc=sum(t.exceptions.values()), nonfinite=t.nonfinite,
                            rss_mb=f"{t.rss[-1][1]:.0f}")
    env.close()
    return t


def soak_pettingzoo(steps: int, seed: int, bar: tqdm, rss_every: int, num_agents: int) -> Tally:
    t = Tally("pettingzoo")
    rng = np.random.default_rng(seed)

    def fresh(env):
        for _ in range(1000):
            t.last_seed = int(rng.integers(2**31 - 1))
            try:
                obs, _ = env.reset(seed=t.last_seed)
                return obs
            except Exception as e:  # noqa: BLE001
                t.exception(env, "reset(seed)", e)
        raise RuntimeError("1000 seeded resets failed in a row")

    env = intersection_v1.parallel_env(num_agents=num_agents, world=WORLD)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(seed + i)
    obs = fresh(env)
    while t.steps < steps:
        try:
            if not env.agents:
                obs, infos = env.reset()
                for a in obs:
                    t.check(env, env.observation_space(a), obs[a], 0.0, infos[a], "reset()")
            t.layouts.add(env.world.layout.config)
            obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
            t.steps += 1
            for a in obs:
                t.check(env, env.observation_space(a), obs[a], rew[a], infos[a], "step")
                if term[a] or trunc[a]:
                    t.ends[end_kind(infos[a], trunc[a])] += 1
            if not env.agents:
                t.episodes += 1
        except Exception as e:  # noqa: BLE001
            t.steps += 1
            t.exception(env, "step/reset()", e)
            obs = fresh(env)
        bar.update(1)
        if t.steps % rss_every == 0:
            t.rss.append((t.steps, rss_mb()))
            bar.set_postfix(api="pettingzoo", exc=sum(t.exceptions.values()), nonfinite=t.nonfinite,
                            rss_mb=f"{t.rss[-1][1]:.0f}")
    env.close()
    return t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per API (default 100000)")
    p.add_argument("--api", choices=("both", "gym", "pettingzoo"), default="both")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-agents", type=int, default=2, help="learning vehicles in the PettingZoo env")
    p.add_argument("--max-growth-mb", type=float, default=50.0)
    p.add_argument("--rss-samples", type=int, default=100, help="RSS samples per API")
    args = p.parse_args(argv)
    if args.steps < 2:
        p.error("--steps must be at least 2")
    warnings.filterwarnings("ignore", module="gymnasium")
    apis = ("gym", "pettingzoo") if args.api == "both" else (args.api,)
    rss_every = max(1, args.steps // args.rss_samples)
    t0 = time.perf_counter()
    rss_start = rss_mb()
    results = {}
    with tqdm(total=args.steps * len(apis), unit="step", smoothing=0.05, mininterval=1.0, file=sys.stderr) as bar:
        for api in apis:
            if api == "gym":
                tally = soak_gym(args.steps, args.seed, bar, rss_every)
            else:
                tally = soak_pettingzoo(args.steps, args.seed, bar, rss_every, args.num_agents)
            results[api] = tally.summary(args.max_growth_mb)
    for api, r in results.items():
        print(f"{api}: {r['steps']} steps, {r['episodes']} episodes ({r['episode_ends']}), {r['layouts']} layouts; "
              f"exceptions {r['exceptions']} {r['exceptions_by_type']}, non-finite {r['nonfinite']}, "
              f"outside space {r['outside_space']}; RSS peaks {r['rss_mb_first_half_peak']} -> "
              f"{r['rss_mb_second_half_peak']} MB "
              f"(growth {r['rss_growth_mb']} MB, peak {r['rss_mb_peak']} MB)")
        for name, tb in r["first_tracebacks"].items():
            print(f"--- first {name} ({api}, {tb['where']}, step {tb['step']}, last seed {tb['last_seed']}, "
                  f"layout {tb['layout']}):\n{tb['traceback']}")
    out = {"steps_per_api": args.steps, "seed": args.seed, "apis": results,
           "exceptions": sum(r["exceptions"] for r in results.values()),
           "nonfinite": sum(r["nonfinite"] for r in results.values()),
           "outside_space": sum(r["outside_space"] for r in results.values()),
           "rss_growth_mb": max(r["rss_growth_mb"] for r in results.values()),
           "rss_mb_start": round(rss_start, 1), "rss_mb_end": round(rss_mb(), 1),
           "wall_s": round(time.perf_counter() - t0, 1),
           "passed": all(r["passed"] for r in results.values())}
    print(json.dumps(out))
    return 0 if out["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
