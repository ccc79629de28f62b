"""Property-based fuzzing of both envs over the layout and traffic config space (hypothesis).

Every config drawn is valid by the config rules (``LayoutConfig``: 3 or 4 arms, adjacent arms 60 to
190 degrees apart, 1-3 lanes per arm, widths in range, signalized with a signal plan or priority
rules with major arms; ``TrafficConfig``: demand, pedestrians, mixes). Each must build, run 100
physics steps under random actions, and take 20 resets (seeded and plain) on the same env, with
finite observations inside their spaces and finite rewards throughout.

Profiles (``HYPOTHESIS_PROFILE``): ``ci`` (the default: a few derandomized examples, so the suite
stays within its budget and CI is repeatable) and ``deep`` (hundreds of random examples, for runs
outside CI: ``HYPOTHESIS_PROFILE=deep python -m pytest tests/test_fuzz.py``).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st

from envs import LayoutConfig, TrafficConfig, intersection_v1
from envs.intersection_env import IntersectionEnv

# ci: no shrink phase (shrinking a failure here took over 5 minutes); the unshrunk failing example is printed
settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True, database=None, print_blob=True,
                          phases=(Phase.explicit, Phase.reuse, Phase.generate),
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("deep", max_examples=300, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

PHYSICS_STEPS = 100
RESETS = 20
MARGIN = 1e-6  # keeps drawn gaps clear of the limits' float rounding


@st.composite
def arm_angles(draw, n: int) -> tuple[float, ...] | None:
    """None (the default directions) or n directions whose adjacent gaps lie in [60, 190] degrees:
    gap i = 60 + share i of the 360 - 60 n degrees left over (a zero share: exactly 60)."""
    if draw(st.booleans()):
        return None
    start = draw(st.floats(0.0, 360.0, exclude_max=True))
    spare = 360.0 - 60.0 * n
    w = np.array(draw(st.tuples(*[st.floats(0.0, 1.0)] * n)))
    w = w if w.sum() > 0 else np.ones(n)
    extra = spare * w / w.sum()
    assume(extra.max() <= 130.0 - MARGIN)  # (3 arms only) no gap above 190 degrees
    gaps = 60.0 + extra
    return tuple(float(a) for a in start + np.concatenate(([0.0], np.cumsum(gaps[:-1]))))


@st.composite
def layouts(draw) -> LayoutConfig:
    n = draw(st.sampled_from([3, 4]))
    lanes = draw(st.integers(1, 3) | st.tuples(*[st.integers(1, 3)] * n))
    kw = {
        "num_arms": n,
        "arm_angles_deg": draw(arm_angles(n)),
        "lanes_per_direction": lanes,
        "lane_width_m": draw(st.floats(3.0, 5.0)),
        "arm_length_m": draw(st.floats(30.0, 150.0)),
        "sidewalk_width_m": draw(st.floats(1.5, 10.0)),
        "crosswalk_width_m": draw(st.floats(2.0, 10.0)),
        "speed_limit_mps": draw(st.floats(2.0, 40.0)),
        "signalized": draw(st.booleans()),
    }
    if kw["signalized"]:
        kw |= {"green_s": draw(st.floats(1.0, 40.0)), "yellow_s": draw(st.floats(1.0, 6.0)),
               "all_red_s": draw(st.floats(0.0, 4.0)), "ped_walk_s": draw(st.floats(1.0, 15.0)),
               "ped_clearance_speed_mps": draw(st.floats(0.5, 2.0))}
        plan = draw(st.sampled_from(["auto", "split", "two_phase"]))
        if plan == "two_phase" and not LayoutConfig(**kw).opposite_pairs:
            plan = "auto"  # two_phase needs a pair of opposite arms (a config rule)
        kw["signal_plan"] = plan
    else:
        kw["major_arms"] = draw(st.none() | st.lists(st.integers(0, n - 1), min_size=2, max_size=2, unique=True)
                                .map(tuple))
    return LayoutConfig(**kw)


# class, turn and style weights: non-negative with a positive sum (zeros and tiny sums included)
weights = st.tuples(*[st.floats(0.0, 1.0)] * 3).map(lambda w: w if sum(w) > 0 else (1.0, 0.0, 0.0))


@st.composite
def traffics(draw) -> TrafficConfig:
    lo = draw(st.floats(0.3, 2.0))
    h = draw(st.floats(0.0, 3.0))
    return TrafficConfig(
        max_vehicles=draw(st.integers(3, 48)),
        max_pedestrians=draw(st.integers(0, 24)),
        vehicle_demand_vphpl=draw(st.floats(0.0, 900.0)),
        pedestrian_rate_per_arm=draw(st.floats(0.0, 0.4)),
        class_mix=draw(weights),
        turn_weights=draw(weights),
        style_weights=draw(weights),
        speed_noise=draw(st.floats(0.0, 0.3)),
        pedestrian_speed_range_mps=(lo, lo + draw(st.floats(0.0, 1.0))),
        hesitation_range_s=(h, h + draw(st.floats(0.0, 3.0))),
        jaywalk_probability=draw(st.floats(0.0, 1.0)),
        warmup_s=draw(st.floats(0.0, 20.0)),
    )


env_options = st.fixed_dictionaries({
    "action_mode": st.sampled_from(["continuous", "discrete"]),
    "max_agents": st.integers(1, 16),
    "max_episode_s": st.floats(2.0, 20.0),
    "episodes_per_world": st.integers(1, 4),
    "ego_start_distance_m": st.floats(5.0, 40.0),
})
seeds = st.integers(0, 2**31 - 2)


def build(make, **kw):
    """``make(**kw)``, the draw rejected only where the ego's start does not fit on this layout's arms
    (a config rule: IntersectionConfig.ego_start_distance_m says so by name)."""
    try:
        return make(**kw)
    except ValueError as e:
        # (IntersectionConfig or, for the PettingZoo env, MultiIntersectionConfig)
        assume(not str(e).split(":")[0].endswith("IntersectionConfig.ego_start_distance_m"))
        raise


def check_obs(space: spaces.Dict, obs: dict, what: str) -> None:
    for k, v in obs.items():
        if np.issubdtype(v.dtype, np.floating):
            assert np.isfinite(v).all(), f"{what}: non-finite values in {k}"
    assert space.contains(obs), f"{what}: observation outside its space: " + ", ".join(
        k for k in obs if not space[k].contains(obs[k]))


@given(layout=layouts(), traffic=traffics(), options=env_options, seed=seeds, reset_seeds=st.lists(seeds, min_size=10,
                                                                                                    max_size=10))
def test_gym_env_over_the_config_space(layout, traffic, options, seed, reset_seeds):
    env = build(IntersectionEnv, world={"layout": layout, "traffic": traffic}, **options)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    check_obs(env.observation_space, obs, "reset")
    for _ in range(-(-PHYSICS_STEPS // env.config.steps_per_action)):  # (a fresh world restarts step_count)
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        check_obs(env.observation_space, obs, "step")
        assert np.isfinite(r) and all(np.isfinite(v) for v in info.values())
        if term or trunc:
            check_obs(env.observation_space, env.reset()[0], "plain reset after an episode")
    for k in range(RESETS):  # seeded (a fresh world) and plain (a new ego in the running traffic), alternately
        obs, _ = env.reset(seed=reset_seeds[k // 2]) if k % 2 == 0 else env.reset()
        check_obs(env.observation_space, obs, f"reset {k}")
        obs, r, *_ = env.step(env.action_space.sample())
        check_obs(env.observation_space, obs, f"step after reset {k}")
        assert np.isfinite(r)
    env.close()


@given(layout=layouts(), traffic=traffics(), options=env_options, seed=seeds, reset_seeds=st.lists(seeds, min_size=10,
                                                                                                    max_size=10),
       num_agents=st.integers(1, 3))
def test_pettingzoo_env_over_the_config_space(layout, traffic, options, seed, reset_seeds, num_agents):
    del options["episodes_per_world"]  # every ParallelEnv reset builds a fresh world
    env = build(intersection_v1.parallel_env, world={"layout": layout, "traffic": traffic}, num_agents=num_agents,
                **options)
    rng = np.random.default_rng(seed)

    def acts():
        return {a: env.action_space(a).sample() for a in env.agents}

    for a in env.possible_agents:
        env.action_space(a).seed(int(rng.integers(2**31)))

    def check_all(obs, what):
        assert set(obs) == set(env.agents) or what.startswith("step")
        for a, o in obs.items():
            check_obs(env.observation_space(a), o, f"{what}, {a}")

    obs, _ = env.reset(seed=seed)
    check_all(obs, "reset")
    for _ in range(-(-PHYSICS_STEPS // env.config.steps_per_action)):
        if not env.agents:
            check_all(env.reset()[0], "plain reset after the episode")
        obs, rew, *_ = env.step(acts())
        check_all(obs, "step")
        assert all(np.isfinite(r) for r in rew.values())
    for k in range(RESETS):
        obs, _ = env.reset(seed=reset_seeds[k // 2]) if k % 2 == 0 else env.reset()
        assert env.agents == env.possible_agents
        check_all(obs, f"reset {k}")
        obs, rew, *_ = env.step(acts())
        check_all(obs, f"step after reset {k}")
        assert all(np.isfinite(r) for r in rew.values())
    env.close()


@pytest.mark.parametrize("n", [3, 4])
def test_angle_strategy_reaches_the_limits_of_the_rule(n):
    """The drawn angles obey LayoutConfig's rule and come near its limits (60 and 190 degrees)."""
    gaps = []

    @settings(max_examples=300, derandomize=True, database=None)
    @given(arm_angles(n))
    def collect(a):
        if a is not None:
            srt = sorted(x % 360.0 for x in a)
            g = np.diff(srt + [srt[0] + 360.0])
            LayoutConfig(num_arms=n, arm_angles_deg=a)  # valid
            gaps.append((g.min(), g.max()))

    collect()
    assert min(g[0] for g in gaps) < 60.5
    assert max(g[1] for g in gaps) > (185.0 if n == 3 else 170.0)  # 4 arms: at most 180 (60 + 60 + 60 + 180)
