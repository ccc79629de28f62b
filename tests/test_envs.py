import pickle
import subprocess
import sys
import time

import cv2
import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the ids)
from envs import intersection_v1
from envs.intersection_env import REWARD_TERMS, IntersectionEnv
from envs.layout import TURN_NAMES

FAST = {"world": {"traffic": {"warmup_s": 10.0}}, "max_episode_s": 20.0}
# no other traffic: nothing but the ego's own driving can end its episode
CLEAR = {"traffic": {"warmup_s": 0.0, "vehicle_demand_vphpl": 0.0, "pedestrian_rate_per_arm": 0.0}}
GYM_IDS = ["jam/Intersection-v1", "jam/IntersectionDiscrete-v1"]


@pytest.mark.parametrize("env_id", GYM_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, **FAST)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_make_in_a_fresh_process_via_module_prefix():
    code = "import gymnasium as gym; e = gym.make('envs:jam/Intersection-v1', world={'traffic': {'warmup_s': 5.0}}); " \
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
        assert set(terms) == {f"reward_{k}" for k in ("progress", "arrival", "collision", "offroad", "comfort", "time")}
        assert r == pytest.approx(sum(terms.values()))
        assert terms["reward_time"] == 0.0  # off by default
        total += r
        steps += 1
        if term or trunc:
            break
    assert steps <= 40
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(np.zeros(2, np.float32))


def test_time_cost_is_charged_per_second():
    env = IntersectionEnv(**{**FAST, "reward_time_per_s": -0.05})
    env.reset(seed=2)
    _, _, _, _, info = env.step(np.array([0.0, 0.0], np.float32))
    assert info["reward_time"] == pytest.approx(-0.05 * env.config.steps_per_action * env.config.world.dt)
    with pytest.raises(ValueError, match="reward_time_per_s"):
        IntersectionEnv(reward_time_per_s=float("nan"))


def _drive_to_8_mps(env, max_steps=200):
    """A scripted driver for the discrete env (the route is tracked): +1.5 m/s^2 below 8 m/s, else
    coast. Returns the infos and terminated flags of the episode's steps."""
    v, infos, terms = env.config.ego_start_speed_mps, [], []
    for _ in range(max_steps):
        _, r, term, trunc, info = env.step(3 if v < 8.0 else 2)
        assert r == pytest.approx(sum(info[f"reward_{k}"] for k in REWARD_TERMS))
        v = info["speed_mps"]
        infos.append(info)
        terms.append(term)
        if term or trunc:
            return infos, terms, trunc
    raise AssertionError(f"the episode did not end in {max_steps} steps")


@pytest.mark.parametrize("route", ["left", "straight", "right"])
def test_scripted_driver_arrives_on_a_clear_junction(route):
    """Arrival (``arrival_distance_m`` past the junction exit along the route) ends the episode
    with the arrival reward, on every route, over seeded and plain resets of one env."""
    env = IntersectionEnv(action_mode="discrete", ego_route=route, max_episode_s=60.0, world=CLEAR)
    for k in range(4):
        _, info0 = env.reset(seed=k) if k % 2 == 0 else env.reset()
        assert TURN_NAMES[info0["route"]] == route
        ln = env._learner
        s_start = float(env.world.s[ln.slot])
        infos, terms, trunc = _drive_to_8_mps(env)
        last = infos[-1]
        assert last["arrived"] and terms[-1] and not trunc
        assert not any(i["collided"] or i["offroad"] for i in infos)
        assert not any(i["arrived"] for i in infos[:-1]) and not any(terms[:-1])
        assert last["reward_arrival"] == env.config.reward_arrival
        assert all(i["reward_arrival"] == 0.0 for i in infos[:-1])
        # it arrived where the env says arrival is: the route's exit mouth + arrival_distance_m
        s_end = float(env.world.s[ln.slot])
        assert s_end >= ln.s_arrive > s_end - last["progress_m"] - 1e-9
        assert sum(i["progress_m"] for i in infos) == pytest.approx(s_end - s_start)
        assert ln.s_arrive - s_start > env.config.ego_start_distance_m + env.config.arrival_distance_m


WEIGHTS = {"reward_progress_per_m": 0.1, "reward_arrival": 4.0, "reward_collision": -7.0, "reward_offroad": -9.0,
           "reward_comfort": -0.01}


def _clear_env(**kw):
    env = IntersectionEnv(ego_route="straight", world=CLEAR, **WEIGHTS, **kw)
    env.reset(seed=0)
    assert env.world.active.sum() == 1  # only the ego
    return env


def _only(info, **nonzero):
    """The reward terms not named are exactly 0."""
    for k in REWARD_TERMS:
        if k not in nonzero:
            assert info[f"reward_{k}"] == 0.0, k
    for k, v in nonzero.items():
        assert info[f"reward_{k}"] == pytest.approx(v), k


def test_reward_progress_and_comfort_terms():
    env = _clear_env()
    w, slot, cfg = env.world, env._learner.slot, env.config
    dt = 1.0 / cfg.policy_hz
    v0, s0 = float(w.speed[slot]), float(w.s[slot])
    assert v0 == pytest.approx(cfg.ego_start_speed_mps)
    _, r, term, trunc, info = env.step(np.array([0.0, 0.0]))  # coast straight on
    assert info["progress_m"] == pytest.approx(float(w.s[slot]) - s0)
    assert info["progress_m"] == pytest.approx(v0 * dt, rel=0.02)  # 3 m at 6 m/s over 0.5 s
    _only(info, progress=0.1 * info["progress_m"])  # no acceleration: no comfort cost
    assert r == pytest.approx(0.1 * v0 * dt, rel=0.02) and r > 0 and not (term or trunc)
    _, r, term, trunc, info = env.step(np.array([2.0, 0.0]))  # speed up: 2 m/s^2 for 0.5 s
    assert info["progress_m"] == pytest.approx(v0 * dt + 0.5 * 2.0 * dt**2, rel=0.02)
    _only(info, progress=0.1 * info["progress_m"], comfort=-0.01 * 2.0**2 * dt)
    assert info["reward_comfort"] < 0
    for _ in range(3):  # brake to a stand: no progress, a comfort cost
        _, r, term, trunc, info = env.step(np.array([-6.0, 0.0]))
    assert info["speed_mps"] == 0.0 and info["progress_m"] == pytest.approx(0.0, abs=1e-6)
    assert info["reward_progress"] == pytest.approx(0.0, abs=1e-7) and info["reward_comfort"] <= 0.0


def test_reward_collision_term():
    env = _clear_env()
    w, ln = env.world, env._learner
    # a vehicle standing 15 m ahead on the ego's route (external: it holds still when not commanded)
    other = w.spawn_vehicle(int(w.path[ln.slot]), s=float(w.s[ln.slot]) + 15.0, speed=0.0, external=True)
    assert other >= 0
    infos = []
    for _ in range(20):
        _, r, term, trunc, info = env.step(np.array([3.0, 0.0]))
        infos.append(info)
        if term or trunc:
            break
    last = infos[-1]
    assert term and not trunc and last["collided"] and not last["offroad"] and not last["arrived"]
    _only(last, progress=0.1 * last["progress_m"], comfort=last["reward_comfort"], collision=-7.0)
    assert r == pytest.approx(-7.0 + 0.1 * last["progress_m"] + last["reward_comfort"])
    assert all(i["reward_collision"] == 0.0 and not i["collided"] for i in infos[:-1])
    assert len(infos) >= 2  # it drove into the other vehicle, it did not start inside it


def test_reward_offroad_term():
    env = _clear_env()
    infos = []
    for _ in range(10):  # full right lock at 6 m/s: over the kerb within a few steps
        _, r, term, trunc, info = env.step(np.array([0.0, -0.6]))
        infos.append(info)
        if term or trunc:
            break
    last = infos[-1]
    assert term and not trunc and last["offroad"] and not last["collided"] and not last["arrived"]
    _only(last, progress=0.1 * last["progress_m"], comfort=last["reward_comfort"], offroad=-9.0)
    assert last["reward_comfort"] < 0  # a tight turn: lateral acceleration
    assert all(i["reward_offroad"] == 0.0 for i in infos[:-1])
    assert env.world.offroad_distance(env._learner.slot) > env.config.offroad_tolerance_m


def test_reward_arrival_term():
    env = IntersectionEnv(action_mode="discrete", ego_route="straight", world=CLEAR, max_episode_s=60.0, **WEIGHTS)
    env.reset(seed=0)
    infos, terms, trunc = _drive_to_8_mps(env)
    last = infos[-1]
    assert terms[-1] and last["arrived"] and not trunc
    _only(last, progress=0.1 * last["progress_m"], comfort=last["reward_comfort"], arrival=4.0)
    assert all(i["reward_progress"] > 0 for i in infos)  # it always moved forward
    total_progress = sum(i["reward_progress"] for i in infos)
    assert total_progress == pytest.approx(0.1 * sum(i["progress_m"] for i in infos))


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

    env = intersection_v1.parallel_env(num_agents=2, **FAST)
    parallel_api_test(env, num_cycles=30)


def test_pettingzoo_registry_and_aec():
    env = pettingzoo.make("parallel", "jam/intersection-v1", num_agents=2, **FAST)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.agents) == {"vehicle_0", "vehicle_1"}
    assert env.observation_space("vehicle_0") is env.observation_space("vehicle_0")
    # the AEC version (parallel_to_aec) plays exactly as the native ParallelEnv under the same actions
    cfg = {**FAST, "max_episode_s": 8.0}
    par = intersection_v1.parallel_env(num_agents=2, **cfg)
    obs, _ = par.reset(seed=0)
    seen = {a: [(obs[a], 0.0, False, False)] for a in obs}
    t = 0
    while par.agents:
        obs, rew, term, trunc, _ = par.step({a: _act(a, t) for a in par.agents})
        for a in obs:
            seen[a].append((obs[a], rew[a], term[a], trunc[a]))
        t += 1
    aec = intersection_v1.env(num_agents=2, **cfg)
    aec.reset(seed=0)
    got = {a: [] for a in aec.possible_agents}
    for agent in aec.agent_iter(max_iter=1000):
        o, r, term, trunc, _ = aec.last()
        got[agent].append((o, r, term, trunc))
        assert aec.observation_space(agent).contains(o)
        aec.step(None if (term or trunc) else _act(agent, len(got[agent]) - 1))
    assert not aec.agents  # the loop ran to the end of the episode
    for a in seen:
        assert len(got[a]) == len(seen[a]) >= 3, a
        for k, ((o1, r1, te1, tr1), (o2, r2, te2, tr2)) in enumerate(zip(seen[a], got[a], strict=True)):
            assert (r1, te1, tr1) == (r2, te2, tr2), (a, k)
            for key in o1:
                np.testing.assert_array_equal(o1[key], o2[key], err_msg=f"{a} step {k} {key}")
        assert seen[a][-1][2] or seen[a][-1][3]  # each agent's episode ended


def _act(agent, t):
    """A deterministic action for ``agent`` at its ``t``-th step."""
    i = int(agent.rsplit("_", 1)[1])
    return np.array([1.2 * np.sin(0.3 * t + i), 0.03 * np.cos(0.2 * t)], np.float32)


def _rollout_pz(seed, steps):
    env = intersection_v1.parallel_env(num_agents=2, **{**FAST, "max_episode_s": 1000.0})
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
    env = intersection_v1.parallel_env(num_agents=3, **FAST)
    env.reset(seed=0)
    before = env.world.step_count
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.world.step_count - before == env.config.steps_per_action


def _assert_same_obs(a, b, what):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}: {k}")


def test_gym_env_pickled_mid_episode_continues_identically():
    """A pickled copy replays the original through steps, episode ends, plain resets and a fresh
    world (episodes_per_world=2), so the copy carries the world, the ego and the generators."""
    env = IntersectionEnv(**{**FAST, "episodes_per_world": 2})
    env.reset(seed=4)
    for _ in range(3):
        env.step(np.array([0.5, 0.0]))
    clone = pickle.loads(pickle.dumps(env))
    rng = np.random.default_rng(0)
    resets = 0
    for t in range(60):
        act = rng.uniform([-6.0, -0.6], [3.0, 0.6])
        a, b = env.step(act), clone.step(act)
        _assert_same_obs(a[0], b[0], f"step {t}")
        assert a[1:] == b[1:], t
        if a[2] or a[3]:
            (oa, ia), (ob, ib) = env.reset(), clone.reset()
            _assert_same_obs(oa, ob, f"reset at {t}")
            assert ia == ib
            resets += 1
    assert resets >= 3
    for k, v in env.world.state_arrays().items():
        np.testing.assert_array_equal(v, clone.world.state_arrays()[k], err_msg=k)


def test_pettingzoo_env_pickled_mid_episode_continues_identically():
    pz = intersection_v1.parallel_env(num_agents=2, **{**FAST, "max_episode_s": 6.0})
    pz.reset(seed=1)
    pz.step({a: _act(a, 0) for a in pz.agents})
    clone = pickle.loads(pickle.dumps(pz))
    resets = 0
    for t in range(40):
        if not pz.agents:
            (oa, _), (ob, _) = pz.reset(), clone.reset()
            for a in oa:
                _assert_same_obs(oa[a], ob[a], f"reset at {t}, {a}")
            resets += 1
        assert pz.agents == clone.agents
        acts = {a: _act(a, t) for a in pz.agents}
        ra, rb = pz.step(acts), clone.step(acts)
        for a in ra[0]:
            _assert_same_obs(ra[0][a], rb[0][a], f"step {t}, {a}")
        assert ra[1:] == rb[1:], t
    assert resets >= 2


def test_make_vec_async_rollout():
    vec = gym.make_vec("jam/Intersection-v1", num_envs=2, vectorization_mode="async", **FAST)
    obs, _ = vec.reset(seed=0)
    assert obs["raster"].shape == (2, 9, 100, 100)
    for _ in range(5):
        obs, r, term, trunc, _ = vec.step(vec.action_space.sample())
    assert r.shape == (2,)
    vec.close()
    sync = gym.make_vec("jam/Intersection-v1", num_envs=2, vectorization_mode="sync", **FAST)
    sync.reset(seed=0)
    sync.step(sync.action_space.sample())
    sync.close()


def test_torchrl_wrappers_pass_check_env_specs():
    from torchrl.envs import GymWrapper, PettingZooWrapper, SerialEnv
    from torchrl.envs.utils import check_env_specs

    g = GymWrapper(IntersectionEnv(**FAST))
    check_env_specs(g)
    p = PettingZooWrapper(intersection_v1.parallel_env(num_agents=2, **FAST), use_mask=True)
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

    return PettingZooWrapper(intersection_v1.parallel_env(num_agents=2, **FAST), use_mask=True)


def test_torchrl_parallel_env_with_both_wrappers():
    from torchrl.envs import ParallelEnv

    for make in (_make_torchrl_gym, _make_torchrl_pz):
        penv = ParallelEnv(2, make)
        td = penv.rollout(3, break_when_any_done=False)
        assert td.batch_size[:2] == (2, 3)
        penv.close()


def test_one_env_survives_many_seeded_resets_on_random_layouts():
    """The long path: one env of each API reused over many reset(seed) onto new random layouts,
    with plain resets between (a slot left sized or pointed for the previous layout crashed here)."""
    cfg = {"world": {"random_layout": True, "traffic": {"warmup_s": 5.0}}, "max_episode_s": 4.0,
           "episodes_per_world": 2}
    g = IntersectionEnv(**cfg)
    p = intersection_v1.parallel_env(num_agents=2, **cfg)
    g.action_space.seed(0)
    layouts = set()
    for s in range(6):
        obs, _ = g.reset(seed=s)
        layouts.add(g.world.layout.config)
        assert g.observation_space.contains(obs)
        for _ in range(12):
            obs, r, term, trunc, _ = g.step(g.action_space.sample())
            assert g.observation_space.contains(obs) and np.isfinite(r)
            if term or trunc:
                obs, _ = g.reset()
                assert g.observation_space.contains(obs)
        obs, _ = p.reset(seed=100 + s)
        layouts.add(p.world.layout.config)
        for _ in range(12):
            if not p.agents:
                obs, _ = p.reset()
            obs, rew, *_ = p.step({a: p.action_space(a).sample() for a in p.agents})
            for a in obs:
                assert p.observation_space(a).contains(obs[a]) and np.isfinite(rew[a])
    assert len(layouts) >= 10  # it did go through many layouts


# ---------------------------------------------------------------------------------------------
# render_mode="human": a pygame window drawing the rgb_array frames

HUMAN_MAKERS = {"gym": IntersectionEnv, "pettingzoo": lambda **k: intersection_v1.parallel_env(num_agents=2, **k)}


def test_render_metadata():
    for make in HUMAN_MAKERS.values():
        env = make(**FAST)
        assert env.metadata["render_modes"] == ["rgb_array", "human"]
        assert env.metadata["render_fps"] == 2 and isinstance(env.metadata["render_fps"], int)  # one frame per action
        assert make(policy_hz=5.0, **FAST).metadata["render_fps"] == 5
        assert make(policy_hz=2.5, **FAST).metadata["render_fps"] == 2.5
        with pytest.raises(ValueError, match="render_mode"):
            make(render_mode="ansi", **FAST)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the DISPLAY check applies to X11/Wayland systems")
@pytest.mark.parametrize("api", HUMAN_MAKERS)
def test_human_mode_without_a_display_names_what_to_set(monkeypatch, api):
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(RuntimeError, match=r"needs a display: neither DISPLAY nor WAYLAND_DISPLAY.*"
                                           r"SDL_VIDEODRIVER=dummy.*rgb_array"):
        HUMAN_MAKERS[api](render_mode="human", **FAST)
    # a DISPLAY that leads nowhere: SDL falls back to a headless driver, which is no window either
    monkeypatch.setenv("DISPLAY", ":97531")
    with pytest.raises(RuntimeError, match=r"needs a display: SDL .*SDL_VIDEODRIVER=dummy"):
        HUMAN_MAKERS[api](render_mode="human", **FAST)


@pytest.mark.parametrize("api", HUMAN_MAKERS)
def test_human_mode_without_pygame_names_the_extra(monkeypatch, api):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame now fails
    with pytest.raises(gym.error.DependencyNotInstalled, match=r"pygame-ce.*pip install -e \"\.\[human\]\""):
        HUMAN_MAKERS[api](render_mode="human", **FAST)
    env = HUMAN_MAKERS[api](render_mode="rgb_array", **FAST)  # the other modes do not need it
    env.reset(seed=0)
    assert env.render().ndim == 3


@pytest.mark.parametrize("api", HUMAN_MAKERS)
def test_human_window_shows_the_rgb_array_frames(monkeypatch, api):
    import pygame

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    human = HUMAN_MAKERS[api](render_mode="human", **FAST)
    rgb = HUMAN_MAKERS[api](render_mode="rgb_array", **FAST)
    human.metadata["render_fps"] = 0  # no pacing here (tested below)
    act = (lambda t, env: np.array([1.0, 0.0], np.float32)) if api == "gym" else \
        (lambda t, env: {a: _act(a, t) for a in env.agents})

    def window():
        return pygame.surfarray.array3d(pygame.display.get_surface()).swapaxes(0, 1)

    human.reset(seed=3)  # reset and step draw by themselves
    rgb.reset(seed=3)
    frame = rgb.render()
    assert pygame.display.get_surface().get_size() == (frame.shape[1], frame.shape[0])
    np.testing.assert_array_equal(window(), frame)
    for t in range(3):
        human.step(act(t, human))
        rgb.step(act(t, rgb))
        frame = rgb.render()
        np.testing.assert_array_equal(window(), frame)
        assert human.render() is None
    assert frame.std() > 10  # a picture, not a blank
    human.close()
    assert not pygame.display.get_init()
    human.close()  # closing twice is harmless


def test_human_window_paces_frames_at_render_fps(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = IntersectionEnv(render_mode="human", **FAST)
    env.metadata["render_fps"] = 10
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(3):
        env.step(np.zeros(2, np.float32))
    assert time.perf_counter() - t0 >= 0.28  # three more frames at 10 per second
    env.close()


def test_pettingzoo_render_test(monkeypatch):
    from pettingzoo.test import render_test

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    made = []

    def make(render_mode=None):
        aec = intersection_v1.env(render_mode=render_mode, num_agents=2, **FAST)
        aec.unwrapped.metadata["render_fps"] = 0  # render_test draws ~20 frames
        made.append(render_mode)
        return aec

    render_test(make)
    assert made == ["human", "rgb_array", "human"]


def test_gymnasium_play_drives_the_env(monkeypatch):
    """gymnasium.utils.play (rgb_array frames in its own pygame window) runs on the discrete env with
    the default fps, which it takes from metadata["render_fps"] and requires to be an int."""
    import pygame
    from gymnasium.utils.play import play

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make("jam/IntersectionDiscrete-v1", render_mode="rgb_array", **FAST)
    steps = []

    def callback(obs_t, obs_tp1, action, rew, terminated, truncated, info):
        steps.append((action, rew))
        if len(steps) == 2:
            pygame.event.post(pygame.event.Event(pygame.QUIT))

    play(env, keys_to_action={"w": 3}, noop=2, callback=callback)
    assert [a for a, _ in steps] == [2, 2] and all(np.isfinite(r) for _, r in steps)
