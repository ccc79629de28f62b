"""The predictor feature and the PPO ego policy (agents/)."""

import json
import math

import numpy as np
import pytest
import torch

from agents.feature import PredictionFeature, predictor_inputs, to_ego_frame
from agents.rl import RULE_BASED, RLConfig, RLRunError, evaluate, load_rl_checkpoint, make_env, train
from envs.config import LayoutConfig, RasterConfig, WorldConfig
from envs.geometry import target_to_world, world_to_target
from envs.intersection_env import IntersectionEnv
from envs.layout import cached_layout
from envs.observations import vehicle_inputs
from envs.raster import Rasterizer
from envs.world import World
from training.datagen import extract_instances, preset_config, rollout_episode
from training.dataset import render_from_tracks

#: a PPO run of seconds: two envs, 64-frame batches
TINY = {"frames": 128, "frames_per_batch": 64, "envs_per_collector": 2, "minibatch_size": 32, "ppo_epochs": 1,
        "width": 8, "env": {"max_episode_s": 10.0, "world": {"traffic": {"warmup_s": 10.0}}}}


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ------------------------------------------------------------------------------------------------
# served inputs = training inputs
def test_served_inputs_equal_the_datasets_instances():
    """A world replayed at a dataset episode's seed serves, for every instance at a sample time,
    exactly the history, neighbours and raster that the dataset code builds from the tracks."""
    cfg = preset_config("small", target_selection="all", world={"traffic": {"warmup_s": 10.0}})
    wc, layout, seed = cfg.world, LayoutConfig(), 5
    tracks = rollout_episode(wc, layout, seed, 20.0)
    inst, _ = extract_instances(tracks, cfg)
    world = World(wc.replace(layout=layout), seed=seed)
    r = Rasterizer(cached_layout(layout), wc.raster)
    T = wc.history_len
    checked = 0
    for k in range(tracks["id"].shape[0] - cfg.future_steps):
        world.step(wc.steps_per_sample)
        for i in np.flatnonzero(inst["k"] == k):
            slot = int(inst["slot"][i])
            got = vehicle_inputs(world, slot, cfg.max_neighbours)
            assert np.array_equal(got["history"], inst["hist"][i])
            assert np.array_equal(got["neighbours"], inst["nb_hist"][i])
            assert np.array_equal(got["neighbour_mask"], inst["nb_mask"][i])
            assert np.array_equal(got["neighbour_class"], inst["nb_cls"][i])
            assert np.allclose(got["origin"], inst["origin"][i]) and math.isclose(got["heading"], inst["heading"][i])
            ras = render_from_tracks(r, tracks, k, T, slot, inst["origin"][i], float(inst["heading"][i]),
                                     layout.num_arms)
            assert np.array_equal(got["raster"], ras)
            checked += 1
    assert checked > 50


# ------------------------------------------------------------------------------------------------
# the transform
def test_to_ego_frame_matches_the_geometry_of_envs():
    rng = np.random.default_rng(0)
    for _ in range(20):
        o_e, h_e = rng.normal(size=2) * 20, rng.uniform(-3, 3)
        o_n, h_n = rng.normal(size=2) * 20, rng.uniform(-3, 3)
        pts_n = rng.normal(size=(6, 2)) * 10  # in the neighbour's frame
        want = world_to_target(target_to_world(pts_n, o_n, h_n), o_e, h_e)
        xy = world_to_target(o_n[None], o_e, h_e)[0]
        pose = torch.tensor([[xy[0], xy[1], h_n - h_e]], dtype=torch.float64)
        got = to_ego_frame(torch.tensor(pts_n)[None], pose)[0].numpy()
        assert np.allclose(got, want, atol=1e-9)


def _feature_env(predictor, **kw):
    from torchrl.envs import GymWrapper, TransformedEnv

    base = GymWrapper(IntersectionEnv(action_mode="discrete", neighbour_inputs=4, **kw),
                      categorical_action_encoding=True)
    return TransformedEnv(base, PredictionFeature(predictor, top_m=2))


def test_feature_passes_check_env_specs_and_resets():
    from torchrl.envs.utils import check_env_specs

    env = _feature_env("cv")
    check_env_specs(env)
    td = env.reset()
    assert td["forecast", "traj"].shape == (4, 2, 12, 2) and td["forecast", "mask"].dtype == torch.bool
    # removing the transform removes the feature; the env itself knows no predictor
    assert "forecast" not in env.base_env.reset().keys()


@pytest.fixture(scope="module")
def mtp_run(tmp_path_factory):
    """A tiny trained MTP checkpoint (raster predictor) on a tiny dataset."""
    from training.datagen import generate
    from training.train import train as train_predictor
    from training.train import train_config

    root = tmp_path_factory.mktemp("rl") / "ds"
    generate(preset_config("small", split_sizes=(64, 16, 16, 8), episodes_per_shard=1, episode_s=12.0,
                           seen_layouts=1, unseen_layouts=1, world={"traffic": {"warmup_s": 20.0}}),
             root, workers=1, progress=False)
    run = root.parent / "mtp"
    train_predictor(root, "mtp", train_config("default", epochs=1, batch_size=16, max_train_batches=2,
                                              max_val_batches=1, num_workers=0, warmup_steps=1,
                                              model={"hidden": 16, "backbone": {"widths": [8, 8, 16]}}),
                    run, progress=False)
    return run


def test_feature_equals_the_predictors_direct_output(mtp_run):
    from training.checkpoint import load_predictor

    env = _feature_env(str(mtp_run))
    pred = load_predictor(str(mtp_run))
    td = env.reset(seed=3)
    for _ in range(60):  # until some vehicle is forecast
        if td["neighbour_inputs", "valid"].sum() >= 2:
            break
        td = env.rand_step(td)["next"]
        if td["done"]:
            td = env.reset()
    ni = td["neighbour_inputs"]
    assert ni["valid"].sum() >= 2
    rows = {k: ni[k][ni["valid"].bool()] for k in ("history", "neighbours", "neighbour_mask", "neighbour_class",
                                                   "raster", "pose")}
    batch = predictor_inputs(rows, RasterConfig.from_dict(pred.raster), (28, 28), with_raster=True)
    out = pred.predict(batch)
    top = out["logits"].argsort(-1, descending=True)[:, :2]
    want = to_ego_frame(out["traj"].gather(1, top[..., None, None].expand(-1, -1, 12, 2)), rows["pose"].float())
    f = td["forecast"]
    assert torch.allclose(f["traj"][f["mask"]], want, atol=1e-5)
    assert torch.allclose(f["probs"][f["mask"]], out["probs"].gather(1, top), atol=1e-6)
    assert (f["traj"][~f["mask"]] == 0).all() and (f["probs"][~f["mask"]] == 0).all()


def test_feature_after_partial_resets_equals_a_fresh_forecast():
    """In a batched env only the envs being reset are forecast on a reset; after a partial reset
    every env's forecast (reset or kept) equals the transform applied afresh to its observation."""
    cfg = RLConfig.from_dict({**TINY, "predictor": "cv", "neighbour_inputs": 4})
    env = make_env(cfg, None)
    feat = env.transform[[isinstance(t, PredictionFeature) for t in env.transform].index(True)]
    env.set_seed(0)
    torch.manual_seed(0)
    td = env.reset()
    checked = 0
    for t in range(30):
        nxt = env.rand_step(td)["next"]
        reset = nxt["done"].clone()  # [2, 1]: an env whose episode ended must be reset
        if t % 5 == 4 and not reset.any():
            reset[t % 2] = True  # and every 5 steps one is reset anyway
        if reset.all():
            td = env.reset()
        elif reset.any():
            keep = nxt.clone()
            out = env.reset(nxt.exclude("done", "terminated", "truncated").clone().set("_reset", reset))
            fresh = feat._call(out.exclude("forecast").clone())
            for k in ("traj", "probs", "mask"):
                assert torch.allclose(out["forecast", k].float(), fresh["forecast", k].float(), atol=1e-6), (t, k)
            kept = int(reset[0, 0])  # the env not reset keeps its entries
            assert torch.equal(out["forecast", "traj"][kept], keep["forecast", "traj"][kept])
            checked += int(out["neighbour_inputs", "valid"].any())
            td = out
        else:
            td = nxt
    assert checked >= 3


def test_pool_raster_max_pools_and_declares_its_spec():
    from torchrl.envs.utils import check_env_specs

    from agents.policy import PoolRaster

    x = torch.randint(0, 256, (2, 9, 100, 100), dtype=torch.uint8)
    got = PoolRaster(4)._apply_transform(x)
    want = torch.nn.functional.max_pool2d(x.float(), 4).to(torch.uint8)
    assert got.dtype == torch.uint8 and torch.equal(got, want)
    env = make_env(RLConfig.from_dict(TINY), None)
    check_env_specs(env)
    assert env.observation_spec["raster"].shape == (2, 9, 25, 25)
    assert make_env(RLConfig.from_dict({**TINY, "raster_pool": 1}), None).observation_spec["raster"].shape[-1] == 100
    with pytest.raises(ValueError, match="raster_pool 3 does not divide the env's 100x100 raster"):
        make_env(RLConfig.from_dict({**TINY, "raster_pool": 3}), None)
    with pytest.raises(ValueError, match="raster_pool"):
        RLConfig(raster_pool=0)
    from agents.marl import make_marl_env  # the PettingZoo group's rasters too

    menv = make_marl_env(2, 0, observe_raster=True)
    check_env_specs(menv)
    assert menv.observation_spec["vehicle", "observation", "raster"].shape == (2, 9, 25, 25)


def test_feature_refuses_an_env_with_other_rasters(mtp_run):
    from torchrl.envs import GymWrapper, TransformedEnv

    base = GymWrapper(IntersectionEnv(action_mode="discrete", neighbour_inputs=2,
                                      world={"raster": {"meters_per_pixel": 1.0}}), categorical_action_encoding=True)
    env = TransformedEnv(base, PredictionFeature(str(mtp_run)))
    with pytest.raises(ValueError, match="trained on 100x100"):
        env.reset()
    with pytest.raises(ValueError, match="trained on 100x100"):
        _ = env.observation_spec


def test_feature_without_inputs_names_the_missing_option():
    from torchrl.envs import GymWrapper, TransformedEnv

    base = GymWrapper(IntersectionEnv(action_mode="discrete"), categorical_action_encoding=True)
    with pytest.raises(KeyError, match="neighbour_inputs"):
        _ = TransformedEnv(base, PredictionFeature("cv")).observation_spec


def test_missing_or_incompatible_predictor_is_a_clear_error(tmp_path):
    with pytest.raises(RLRunError, match="no run folder"):
        train(RLConfig(**TINY, predictor=str(tmp_path / "nothing")), tmp_path / "rl", progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "best.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RLRunError, match="not a readable checkpoint"):
        train(RLConfig(**TINY, predictor=str(bad)), tmp_path / "rl2", progress=False)
    assert not (tmp_path / "rl").exists() and not (tmp_path / "rl2").exists()


# ------------------------------------------------------------------------------------------------
# PPO
@pytest.mark.parametrize("predictor", ["none", "mtp"])
def test_tiny_ppo_trains_checkpoints_and_resumes_exactly(predictor, mtp_run, tmp_path):
    pred = str(mtp_run) if predictor == "mtp" else "none"
    cfg = RLConfig(**TINY, predictor=pred)
    full = train(cfg, tmp_path / "full", progress=False)
    assert full["frames"] == 128 and full["iteration"] == 1
    lines = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [0, 1]
    assert any((tmp_path / "full" / "tb").iterdir())
    # half the frames, then resumed to the full budget: the same weights as the uninterrupted run
    train(cfg.replace(frames=64), tmp_path / "cut", progress=False)
    assert load_rl_checkpoint(tmp_path / "cut")["frames"] == 64
    train(cfg, tmp_path / "cut", resume=True, progress=False)
    a, b = load_rl_checkpoint(tmp_path / "full"), load_rl_checkpoint(tmp_path / "cut")
    _same(a["actor"], b["actor"])
    _same(a["value"], b["value"])
    with pytest.raises(RLRunError, match="already holds a run"):
        train(cfg, tmp_path / "full", progress=False)
    with pytest.raises(RLRunError, match="differs from the checkpoint's in lr"):
        train(cfg.replace(lr=1e-3), tmp_path / "full", resume=True, progress=False)


def test_evaluation_is_deterministic_for_fixed_seeds(tmp_path):
    cfg = RLConfig(**{**TINY, "frames": 64})
    train(cfg, tmp_path / "run", progress=False)
    a = evaluate(tmp_path / "run", 3, progress=False)
    b = evaluate(tmp_path / "run", 3, progress=False)
    assert a["per_episode"] == b["per_episode"] and a["episodes"] == 3
    assert set(a) >= {"success", "collision", "collision_vehicle", "collision_pedestrian", "offroad", "time_to_goal_s"}
    lo, hi = a["success_ci95"]
    assert 0 <= lo <= a["success"] <= hi <= 1


def test_rule_based_ego_drives_itself_and_reaches_its_goal():
    rep = evaluate(RULE_BASED, 4, task="unprotected-left", progress=False)
    assert rep["episodes"] == 4 and rep["success"] > 0  # the scripted driver model completes left turns
    assert rep["collision"] == 0


def test_rate_difference_is_newcombes_interval():
    from agents.rl import rate_difference

    d, lo, hi = rate_difference(56, 70, 48, 80)  # Newcombe (1998), Stat. Med. 17, example (method 10)
    assert d == pytest.approx(0.2) and lo == pytest.approx(0.0524, abs=5e-4) and hi == pytest.approx(0.3339, abs=5e-4)


def test_rl_config_errors_name_the_field():
    with pytest.raises(ValueError, match="RLConfig.task"):
        RLConfig(task="nowhere")
    with pytest.raises(ValueError, match="frames_per_batch"):
        RLConfig(frames_per_batch=100, envs_per_collector=3)
    with pytest.raises(ValueError, match="unknown"):
        RLConfig.from_dict({"lrr": 1e-3})
    with pytest.raises(ValueError, match="discrete"):
        RLConfig(env={"action_mode": "continuous"})


def test_unprotected_left_task_starts_on_a_minor_arm_turning_left():
    env = make_env(RLConfig(**TINY), n_envs=1)
    gym_env = env.base_env._env
    for s in range(3):
        env.set_seed(s)
        env.reset()
        w, slot = gym_env.world, gym_env._learner.slot
        L = w.layout
        assert not L.config.signalized
        assert L.route_turn[w.path[slot]] == 0  # left
        assert L.route_entry_arm[w.path[slot]] not in L.major_arms


def test_ego_config_fields_are_validated():
    with pytest.raises(ValueError, match="ego_arm"):
        IntersectionEnv(ego_arm="sideways")
    with pytest.raises(ValueError, match="ego_arm"):
        IntersectionEnv(ego_arm=7)
    with pytest.raises(ValueError, match="ego_driver"):
        IntersectionEnv(ego_driver="robot")
    with pytest.raises(ValueError, match="neighbour_inputs"):
        IntersectionEnv(neighbour_inputs=-1)


def test_gymnasium_check_env_with_neighbour_inputs():
    from gymnasium.utils.env_checker import check_env

    env = IntersectionEnv(action_mode="discrete", neighbour_inputs=3, world=WorldConfig().to_dict())
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    ni = obs["neighbour_inputs"]
    assert ni["raster"].shape == (3, 9, 100, 100) and set(np.unique(ni["valid"])) <= {0, 1}
    # rows point at vehicles of ``agents``; their poses are those agents' current positions
    for k in np.flatnonzero(ni["valid"]):
        j = ni["agent"][k]
        assert obs["agents_class"][j] != 3
        assert np.allclose(ni["pose"][k, :2], obs["agents"][j, -1, :2])


def test_multi_process_collection_trains(tmp_path):
    cfg = RLConfig(**{**TINY, "frames": 64, "envs_per_collector": 1, "collectors": 2})
    assert cfg.resolved_backend == "process"
    last = train(cfg, tmp_path / "mp", progress=False)
    assert last["frames"] == 64 and load_rl_checkpoint(tmp_path / "mp")["iteration"] == 1


def test_ray_collection_on_a_local_ray_instance(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    # torchrl's weight-sync handshake with the remote collector waits 60 s (a private constant of
    # torchrl.weight_update._ray); on 2 loaded cores the actor, still busy collecting, answered later
    # than that once (DistStoreError). Give it 5 minutes, as the collection itself would.
    import datetime
    import importlib

    try:
        ray_sync = importlib.import_module("torchrl.weight_update._ray")
    except ImportError:  # another torchrl version, another handshake
        ray_sync = None
    if hasattr(ray_sync, "_DIST_TIMEOUT"):
        monkeypatch.setattr(ray_sync, "_DIST_TIMEOUT", datetime.timedelta(seconds=300))
    cfg = RLConfig(**{**TINY, "frames": 64, "envs_per_collector": 2, "collectors": 1, "backend": "ray"})
    try:
        last = train(cfg, tmp_path / "ray", progress=False)
    finally:
        ray.shutdown()
    assert last["frames"] == 64 and load_rl_checkpoint(tmp_path / "ray")["iteration"] == 1


def test_pettingzoo_env_trains_shared_parameter_ippo_through_torchrl(tmp_path):
    from agents.marl import make_marl_env, train_ippo

    env = make_marl_env(2)
    assert env.group_map == {"vehicle": ["vehicle_0", "vehicle_1"]}
    rows = train_ippo(frames=128, frames_per_batch=64, num_agents=2, minibatch_size=32, ppo_epochs=1, width=8,
                      out=tmp_path, log=lambda *_: None)
    assert [r["frames"] for r in rows] == [64, 128]
    ck = torch.load(tmp_path / "ippo.pt", weights_only=True)
    assert ck["num_agents"] == 2 and ck["actor"]


def test_experiment_trains_the_arms_and_writes_the_report(tmp_path, monkeypatch):
    from agents.experiment import run_experiment

    over = {k: v for k, v in TINY.items() if k != "frames"}
    rep = run_experiment(tmp_path / "runs", predictor="cv", frames=64, seeds=(0,), episodes=2, overrides=over,
                         results=tmp_path / "res", progress=False)
    assert set(rep["arms"]) == {"rule-based", "ppo", "ppo+feature"}
    assert all(rep["arms"][a]["episodes"] == 2 for a in rep["arms"])
    for f in ("rl.md", "rl.json", "rl_curves.png"):
        assert (tmp_path / "res" / f).stat().st_size > 0
    md = (tmp_path / "res" / "rl.md").read_text()
    assert "| ppo+feature |" in md and "Feature minus no feature" in md and "Plateau check, ppo:" in md
    assert "95% intervals over iterations" in md and isinstance(rep["plateau"]["ppo"]["improving"], bool)
    assert {"collision", "success"} <= set(rep["feature_minus_ppo"]) and set(rep["plateau"]) == {"ppo", "ppo+feature"}
    # a second call keeps the finished runs (no retraining) and their evaluations (not run again)
    run = tmp_path / "runs" / "ppo-s0"
    mtime = (run / "last.pt").stat().st_mtime
    cached = run / "evaluation-2.json"
    first = json.loads(cached.read_text())
    assert first["evaluation"]["episodes"] == 2
    import agents.experiment as experiment

    real = experiment.evaluate

    def no_run_evaluation(policy, *a, **k):
        if str(policy) != experiment.RULE_BASED:
            raise AssertionError(f"the cached evaluation of {policy} was run again")
        return real(policy, *a, **k)

    monkeypatch.setattr(experiment, "evaluate", no_run_evaluation)
    rep2 = run_experiment(tmp_path / "runs", predictor="cv", frames=64, seeds=(0,), episodes=2, overrides=over,
                          results=tmp_path / "res", progress=False)
    assert (run / "last.pt").stat().st_mtime == mtime
    assert rep2["arms"] == rep["arms"]
    # training further changes the checkpoint, so its evaluation runs again
    monkeypatch.undo()
    run_experiment(tmp_path / "runs", predictor="cv", frames=128, seeds=(0,), episodes=2, overrides=over,
                   results=tmp_path / "res", progress=False)
    assert (run / "last.pt").stat().st_mtime != mtime
    assert json.loads(cached.read_text())["checkpoint_sha256"] != first["checkpoint_sha256"]
    assert not list(run.glob(".*.tmp"))


def test_plateau_check_tells_a_rising_curve_from_a_flat_one(tmp_path):
    from agents.experiment import plateau

    rng = np.random.default_rng(0)
    for arm, slope in (("flat", 0.0), ("rising", 0.05)):
        for seed in (0, 1):
            run = tmp_path / f"{arm}-s{seed}"
            run.mkdir()
            rows = [{"iteration": i, "frames": 64 * (i + 1), "episodes": 10,
                     "episode_return": -3.0 + slope * i + float(rng.normal(0, 0.3)),
                     "arrived": 0.1, "collided": 0.2} for i in range(80)]
            rows.insert(3, {"iteration": 3, "frames": 0, "episodes": 0})  # an iteration that ended no episode
            (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    flat, rising = plateau(tmp_path, "flat", (0, 1)), plateau(tmp_path, "rising", (0, 1))
    assert not flat["improving"] and rising["improving"]
    lo, hi = flat["change_ci95"]["episode_return"]
    assert lo < 0 < hi and hi - lo < 0.5
    # the last 20 iterations against the 20 before: a rise of 20 x 0.05 = 1.0
    assert rising["change"]["episode_return"] == pytest.approx(1.0, abs=0.2)
    assert flat["change_ci95"]["arrived"] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_pettingzoo_env_with_neighbour_inputs_passes_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    from envs.intersection_v1 import parallel_env

    parallel_api_test(parallel_env(num_agents=2, neighbour_inputs=2, action_mode="discrete"), num_cycles=8)
