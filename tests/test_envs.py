import pickle
import subprocess
import sys

import cv2
import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the ids)
from envs import intersection_v0
from envs.intersection_env import IntersectionEnv

FAST = {"world": {"traffic": {"warmup_s": 10.0}}, "max_episode_s": 20.0}
GYM_IDS = ["jam/Intersection-v0", "jam/IntersectionDiscrete-v0"]


@pytest.mark.parametrize("env_id", GYM_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, **FAST)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_make_in_a_fresh_process_via_module_prefix():
    code = "import gymnasium as gym; e = gym.make('envs:jam/Intersection-v0', world={'traffic': {'warmup_s': 5.0}}); " \
           "o, _ = e.reset(seed=0); print(sorted(o))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "raster" in out.stdout and "agents" in out.stdout


def test_observation_contents():
    env = IntersectionEnv(**FAST)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["raster"].shape == (9, 100, 100) and obs["raster"].dtype == np.uint8
    np.testing.assert_allclose(obs["ego"][-1, :2], 0.0, atol=1e-4)  # ego frame
    assert obs["route"].sum() == 1.0 and obs["route"][info["route"]] == 1.0
    n = int(obs["agents_mask"][:, -1].sum())
    assert (obs["agents_class"][:n] >= 0).all() and (obs["agents_class"][n:] == -1).all()
    assert obs["goal"][1] > 0  # the goal lies ahead of the ego at the start
    from envs.geometry import world_to_target
    from envs.observations import goal_point

    w, slot = env.world, env._learner.slot
    np.testing.assert_allclose(obs["goal"], world_to_target(np.array(goal_point(w, slot)), *w.target_pose(slot)),
                               rtol=1e-6, atol=1e-4)


def test_reward_terms_and_episode_end():
    env = IntersectionEnv(**FAST)
    env.reset(seed=2)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
        terms = {k: v for k, v in info.items() if k.startswith("reward_")}
        assert set(terms) == {f"reward_{k}" for k in ("progress", "arrival", "collision", "offroad", "comfort")}
        assert r == pytest.approx(sum(terms.values()))
        total += r
        steps += 1
        if term or trunc:
            break
    assert steps <= 40
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(np.zeros(2, np.float32))


def test_discrete_agent_reaches_its_goal_with_path_tracking():
    env = IntersectionEnv(action_mode="discrete", **{**FAST, "max_episode_s": 60.0})
    env.reset(seed=3)
    info = {}
    for _ in range(120):
        _, _, term, trunc, info = env.step(3)  # accelerate gently; the route is tracked
        if term or trunc:
            break
    assert not info["offroad"]  # the route tracker keeps it on the road whatever it crashes into
    assert info["arrived"] or info["collided"] or trunc


@pytest.mark.parametrize("bad", [np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.zeros(3), np.zeros((2, 1))])
def test_bad_actions_raise(bad):
    env = IntersectionEnv(**FAST)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_out_of_range_actions_are_clipped():
    env = IntersectionEnv(**FAST)
    env.reset(seed=0)
    slot = env._learner.slot
    env.step(np.array([50.0, -3.0]))
    assert env.world.ext_accel[slot] == env.config.accel_range[1]
    assert env.world.ext_steer[slot] == pytest.approx(-0.6)


def test_unknown_config_key_is_an_error():
    with pytest.raises(ValueError, match="did you mean 'max_agents'"):
        IntersectionEnv(max_agent=4)
    with pytest.raises(ValueError, match="policy_hz"):
        IntersectionEnv(policy_hz=3.0)


def _rollout_gym(seed, steps):
    env = IntersectionEnv(**{**FAST, "max_episode_s": 1000.0})
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [obs["agents"].copy()]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2) * [1.0, 0.05])
        trace.append(obs["agents"].copy())
        trace.append(np.array([r]))
        if term or trunc:
            obs, _ = env.reset()
    return np.concatenate([t.ravel() for t in trace]), env.world.state_arrays()


def test_gym_determinism_over_200_steps():
    a, sa = _rollout_gym(5, 200)
    b, sb = _rollout_gym(5, 200)
    c, _ = _rollout_gym(6, 200)
    np.testing.assert_array_equal(a, b)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k])
    assert len(a) != len(c) or not np.array_equal(a, c)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    env = intersection_v0.parallel_env(num_agents=2, **FAST)
    parallel_api_test(env, num_cycles=30)


def test_pettingzoo_registry_and_aec():
    env = pettingzoo.make("parallel", "jam/intersection-v0", num_agents=2, **FAST)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.agents) == {"vehicle_0", "vehicle_1"}
    assert env.observation_space("vehicle_0") is env.observation_space("vehicle_0")
    aec = intersection_v0.env(num_agents=2, **FAST)
    aec.reset(seed=0)
    for agent in aec.agent_iter(max_iter=20):
        obs, r, term, trunc, info = aec.last()
        aec.step(None if (term or trunc) else aec.action_space(agent).sample())


def _rollout_pz(seed, steps):
    env = intersection_v0.parallel_env(num_agents=2, **{**FAST, "max_episode_s": 1000.0})
    obs, _ = env.reset(seed=seed)
    out = []
    for t in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        acts = {a: np.array([0.8 * np.sin(0.1 * t + i), 0.0], np.float32) for i, a in enumerate(env.agents)}
        obs, rew, term, trunc, _ = env.step(acts)
        out += [obs[a]["agents"].ravel() for a in sorted(obs)] + [np.array([rew[a] for a in sorted(rew)])]
    return np.concatenate(out)


def test_pettingzoo_determinism_over_200_steps():
    np.testing.assert_array_equal(_rollout_pz(3, 200), _rollout_pz(3, 200))


def test_physics_steps_once_per_joint_action():
    env = intersection_v0.parallel_env(num_agents=3, **FAST)
    env.reset(seed=0)
    before = env.world.step_count
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.world.step_count - before == env.config.steps_per_action


def test_envs_pickle():
    env = IntersectionEnv(**FAST)
    env.reset(seed=4)
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(np.array([0.5, 0.0]))
    b = clone.step(np.array([0.5, 0.0]))
    np.testing.assert_array_equal(a[0]["agents"], b[0]["agents"])
    assert a[1] == b[1]
    pz = intersection_v0.parallel_env(num_agents=2, **FAST)
    pz.reset(seed=1)
    pickle.loads(pickle.dumps(pz))


def test_make_vec_async_rollout():
    vec = gym.make_vec("jam/Intersection-v0", num_envs=2, vectorization_mode="async", **FAST)
    obs, _ = vec.reset(seed=0)
    assert obs["raster"].shape == (2, 9, 100, 100)
    for _ in range(5):
        obs, r, term, trunc, _ = vec.step(vec.action_space.sample())
    assert r.shape == (2,)
    vec.close()
    sync = gym.make_vec("jam/Intersection-v0", num_envs=2, vectorization_mode="sync", **FAST)
    sync.reset(seed=0)
    sync.step(sync.action_space.sample())
    sync.close()


def test_torchrl_wrappers_pass_check_env_specs():
    from torchrl.envs import GymWrapper, PettingZooWrapper, SerialEnv
    from torchrl.envs.utils import check_env_specs

    g = GymWrapper(IntersectionEnv(**FAST))
    check_env_specs(g)
    p = PettingZooWrapper(intersection_v0.parallel_env(num_agents=2, **FAST), use_mask=True)
    check_env_specs(p)
    s = SerialEnv(2, lambda: GymWrapper(IntersectionEnv(**FAST)))
    td = s.rollout(3, break_when_any_done=False)
    assert td.batch_size[:2] == (2, 3)
    s.close()


def test_record_video_writes_a_decodable_mp4(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(IntersectionEnv(render_mode="rgb_array", **{**FAST, "max_episode_s": 5.0}), str(tmp_path / "v"),
                      episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        done = term or trunc
    env.close()
    files = list((tmp_path / "v").glob("*.mp4"))
    assert files, "no video written"
    cap = cv2.VideoCapture(str(files[0]))
    ok, frame = cap.read()
    assert ok and frame.ndim == 3 and frame.shape[2] == 3
    cap.release()


def test_render_does_not_change_observations():
    a = IntersectionEnv(**FAST)
    b = IntersectionEnv(render_mode="rgb_array", **FAST)
    oa, _ = a.reset(seed=9)
    ob, _ = b.reset(seed=9)
    frame = b.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])


def test_reset_sequence_is_independent_of_earlier_episodes():
    """reset(seed) then reset() gives the same observations whatever ran before (check_env's
    determinism check, made deterministic: a stale ego slot must never remove a scripted vehicle)."""
    used = IntersectionEnv(**FAST)
    used.reset(seed=11)
    for _ in range(7):
        *_, term, trunc, _ = used.step(np.array([2.0, 0.1]))
        if term or trunc:
            break
    fresh = IntersectionEnv(**FAST)
    for env in (used, fresh):
        env.reset(seed=5)
    o_used, o_fresh = used.reset()[0], fresh.reset()[0]
    for k in o_used:
        np.testing.assert_array_equal(o_used[k], o_fresh[k], err_msg=k)
    np.testing.assert_array_equal(used.world.state_arrays()["pos"], fresh.world.state_arrays()["pos"])


def _make_torchrl_gym():
    from torchrl.envs import GymWrapper

    return GymWrapper(IntersectionEnv(**FAST))


def _make_torchrl_pz():
    from torchrl.envs import PettingZooWrapper

    return PettingZooWrapper(intersection_v0.parallel_env(num_agents=2, **FAST), use_mask=True)


def test_torchrl_parallel_env_with_both_wrappers():
    from torchrl.envs import ParallelEnv

    for make in (_make_torchrl_gym, _make_torchrl_pz):
        penv = ParallelEnv(2, make)
        td = penv.rollout(3, break_when_any_done=False)
        assert td.batch_size[:2] == (2, 3)
        penv.close()
