import json
import shutil

import numpy as np
import pytest
import torch

from training import datagen
from training.datagen import (
    MANEUVERS,
    PRESETS,
    SPLITS,
    DatasetConfig,
    ManifestError,
    build_shard,
    extract_instances,
    generate,
    layout_pools,
    load_manifest,
    maneuver_label,
    preset_config,
)
from training.dataset import PredictionDataset, collate
from training.train import train_config

TINY = {"split_sizes": (120, 40, 40, 40), "episodes_per_shard": 1, "episode_s": 12.0,
        "world": {"traffic": {"warmup_s": 20.0}}}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "tiny"
    cfg = preset_config("small", **TINY)
    man = generate(cfg, root, workers=1, progress=False)
    return cfg, root, man


def test_small_preset_generates_exact_split_sizes(tiny):
    cfg, root, man = tiny
    assert man["complete"] and cfg.target_selection == "challenge"
    for s, n in zip(SPLITS, cfg.split_sizes, strict=True):
        sp = man["splits"][s]
        assert sp["instances"] == n
        ds = PredictionDataset(root, s, with_raster=False)
        assert len(ds) == n
        # the selection's record: candidates examined, of which `dropped` stood still; the maneuver mix
        assert sp["candidates"] - sp["dropped"] == n and sp["dropped"] > 0, sp
        assert sp["maneuver"] == dict(zip(MANEUVERS, np.bincount(ds.inst["maneuver"], minlength=4).tolist(),
                                          strict=True))
        # no instance stands over its whole window (history and future, 8 s): each leaves 1 m of its start
        path = np.concatenate((ds.inst["hist"][:, :, :2], ds.inst["future"]), 1)
        reach = np.hypot(*(path - path[:, :1]).transpose(2, 0, 1)).max(1)
        assert reach.min() >= 1.0 - 1e-4


def test_presets_keep_their_sizes_and_select_as_the_challenge():
    assert preset_config("nuscenes").split_sizes == (32186, 8560, 9041, 9041)
    assert preset_config("default").split_sizes == (8000, 2000, 2000, 2000)
    assert preset_config("small").split_sizes == (400, 100, 100, 100)
    for name in PRESETS:
        cfg = preset_config(name)
        assert cfg.target_selection == "challenge" and cfg.stationary_radius_m == 1.0, name
        assert PRESETS[name]["target_selection"] == "challenge"  # explicit: a new default changes no preset
    assert DatasetConfig().target_selection == "challenge"


def test_selection_settings_are_checked():
    with pytest.raises(ValueError, match="target_selection: 'moving' is not one of challenge, all"):
        DatasetConfig(target_selection="moving")
    with pytest.raises(ValueError, match="stationary_radius_m: must be a positive"):
        DatasetConfig(stationary_radius_m=0.0)
    with pytest.raises(ValueError, match="stationary_radius_m: applies to target_selection 'challenge' only"):
        DatasetConfig(target_selection="all", stationary_radius_m=2.0)
    with pytest.raises(ValueError, match="unknown config key.*'target_selction'"):
        preset_config("small", target_selction="all")


def _tracks(paths: list[np.ndarray], heading: float = 0.0) -> dict[str, np.ndarray]:
    """Tracks of cars along the given world paths [n, 2] (all present at every sample)."""
    pos = np.stack(paths, 1).astype(np.float64)  # [n, A, 2]
    n, A = pos.shape[:2]
    return {"pos": pos, "heading": np.full((n, A), heading, np.float32), "state": np.zeros((n, A, 3), np.float32),
            "id": np.tile(np.arange(A, dtype=np.int32), (n, 1)), "cls": np.zeros((n, A), np.int8),
            "length": np.full((n, A), 4.5, np.float32), "width": np.full((n, A), 1.8, np.float32)}


def test_challenge_selection_drops_only_targets_standing_over_their_whole_window():
    cfg = DatasetConfig()  # 2 s history + 6 s future at 2 Hz: one sample time in 17 samples
    n = cfg.history_steps + cfg.future_steps + 1
    t = np.arange(n) * 0.5  # s
    k = cfg.history_steps  # t_pred = 2 s

    def along_x(x0, y0, x):
        return np.stack((x0 + x, np.full(n, y0)), 1)

    stand = along_x(0.0, 0.0, np.zeros(n))
    # waits 1 s past t_pred, then drives off at 1.5 m/s^2
    go = along_x(5.0, 8.0, 0.75 * np.clip(t - (t[k] + 1.0), 0.0, None) ** 2)
    # 6 m/s, brakes at 3 m/s^2 from t_pred: stands from 2 s later on
    tb = np.clip(t - t[k], 0.0, 2.0)
    stop = along_x(-12.0, -6.0, 6.0 * np.minimum(t, t[k]) + 6.0 * tb - 1.5 * tb ** 2)
    # held in a queue: 0.9 m back and forth every sample, 14 m of "path" but never 1 m from its start
    jitter = along_x(10.0, -3.0, np.where(np.arange(n) % 2 == 1, 0.9, 0.0))
    creep = along_x(0.0, 4.0, np.linspace(0.0, 1.2, n))  # creeps 1.2 m: it moves
    tr = _tracks([stand, go, stop, jitter, creep])
    ins, n_cand = extract_instances(tr, cfg)
    assert n_cand == 5
    assert ins["slot"].tolist() == [1, 2, 4] and ins["candidate"].tolist() == [1, 2, 4]
    assert (ins["k"] == k).all()
    # the dropped ones are still neighbours: the target that drives off sees all four others
    i = ins["slot"].tolist().index(1)
    assert (ins["nb_cls"][i] >= 0).sum() == 4
    everyone, n_all = extract_instances(tr, DatasetConfig(target_selection="all"))
    assert n_all == 5 and everyone["slot"].tolist() == [0, 1, 2, 3, 4]
    for key in ins:  # a selected instance is the same with either rule
        np.testing.assert_array_equal(ins[key], everyone[key][[1, 2, 4]], err_msg=key)
    wide, _ = extract_instances(tr, DatasetConfig(stationary_radius_m=1.5))  # the creeper stays inside 1.5 m
    assert wide["slot"].tolist() == [1, 2]


def test_selection_keeps_tracks_and_selects_the_moving_candidates_of_the_same_episodes(tiny):
    cfg, _, _ = tiny
    ch = build_shard(cfg, "train", 0)
    al = build_shard(cfg.replace(target_selection="all"), "train", 0)
    for key in al:
        if key.startswith(("trk_", "ep_")):  # the same episodes, tracks and signals (so the same rasters)
            np.testing.assert_array_equal(ch[key], al[key], err_msg=key)
    assert int(al["ep_candidates"].sum()) == len(al["inst_k"])  # 'all' keeps every candidate
    path = np.concatenate((al["inst_hist"][:, :, :2], al["inst_future"]), 1)
    reach = np.hypot(*(path - path[:, :1]).transpose(2, 0, 1)).max(1)
    moving = np.flatnonzero(reach >= 1.0)
    assert 0 < len(moving) < len(reach)
    np.testing.assert_array_equal(ch["inst_candidate"], al["inst_candidate"][moving])
    for key in ("k", "slot", "future", "nb_hist", "maneuver"):
        np.testing.assert_array_equal(ch[f"inst_{key}"], al[f"inst_{key}"][moving], err_msg=key)


def _turn(s_m: np.ndarray, radius: float, angle: float, side: float) -> np.ndarray:
    """Target-frame points after ``s_m`` m of travel from the origin (heading +y) along an arc of
    ``radius`` m turning ``angle`` rad left (side -1) or right (+1), then straight on: on the arc
    x = side * R (1 - cos th), y = R sin th, th = s / R; after it, along (side * sin, cos) of the angle."""
    th = np.minimum(s_m / radius, angle)
    p = np.stack((side * radius * (1 - np.cos(th)), radius * np.sin(th)), 1)
    extra = np.maximum(s_m - radius * angle, 0.0)
    return p + extra[:, None] * np.array([side * np.sin(angle), np.cos(angle)])


def test_maneuver_labels_from_the_motion():
    t = np.arange(1, 13) * 0.5  # the 12 future samples, s
    assert maneuver_label(np.stack((np.zeros(12), 5.0 * t), 1)) == 1  # straight at 5 m/s
    # a 90 degree turn at 5 m/s on a 10 m radius, then straight on
    assert maneuver_label(_turn(5.0 * t, 10.0, np.pi / 2, -1.0)) == 0
    assert maneuver_label(_turn(5.0 * t, 10.0, np.pi / 2, 1.0)) == 2
    # turns left at 6 m/s, braking at 1.5 m/s^2 to a stop 4 s in (12 m, 86 degrees round an 8 m
    # radius); it stands for the last 2 s: the last second's displacement is zero
    tb = np.minimum(t, 4.0)
    stop_in_left = _turn(6.0 * tb - 0.75 * tb ** 2, 8.0, np.pi / 2, -1.0)
    assert np.abs(stop_in_left[-1] - stop_in_left[-3]).max() == 0.0
    assert maneuver_label(stop_in_left) == 0
    # stops 45 degrees into a right turn at 4 m/s and stands the last 3 s, with 5 cm of contact jitter
    stop_in_right = _turn(np.minimum(4.0 * t, 10.0 * np.pi / 4), 10.0, np.pi / 2, 1.0)
    stop_in_right[t > 3.0] += 0.05 * np.cos(7 * t[t > 3.0])[:, None]
    assert maneuver_label(stop_in_right) == 2
    # a 20 degree bend is straight, also when it stops in it
    assert maneuver_label(_turn(5.0 * t, 15.0, np.radians(20), -1.0)) == 1
    assert maneuver_label(_turn(np.minimum(5.0 * t, 15.0 * np.radians(20)), 15.0, np.pi / 2, -1.0)) == 1
    # stopped: stands, creeps under 2 m, or jitters in a queue
    assert maneuver_label(np.zeros((12, 2))) == 3
    assert maneuver_label(np.stack((np.zeros(12), np.linspace(0.1, 1.8, 12)), 1)) == 3
    assert maneuver_label(np.stack((0.6 * (np.arange(12) % 2), 0.6 * (np.arange(12) % 2)), 1)) == 3


def test_shards_round_trip_exactly(tiny):
    cfg, root, man = tiny
    sh = man["splits"]["val"]["shards"]["0"]
    expect = build_shard(cfg, "val", 0)
    with np.load(root / "val" / sh["file"]) as z:
        assert set(z.files) == set(expect)
        for k in expect:
            np.testing.assert_array_equal(z[k], expect[k], err_msg=k)


def test_splits_are_disjoint_by_episode_and_unseen_layouts_are_unseen(tiny):
    cfg, root, man = tiny
    seeds = {}
    for s in SPLITS:
        for sh in man["splits"][s]["shards"].values():
            with np.load(root / s / sh["file"]) as z:
                seeds.setdefault(s, set()).update(z["ep_seed"].tolist())
    for a in SPLITS:
        for b in SPLITS:
            if a < b:
                assert not seeds[a] & seeds[b], (a, b)
    seen, unseen = layout_pools(cfg)
    assert not set(seen) & set(unseen)
    ds = PredictionDataset(root, "test_unseen", with_raster=False)
    assert set(ds.layouts) <= set(unseen)
    for s in ("train", "val", "test"):
        assert set(PredictionDataset(root, s, with_raster=False).layouts) <= set(seen)


def test_frame_conventions(tiny):
    _, root, _ = tiny
    ds = PredictionDataset(root, "train")
    moving = 0
    for i in range(len(ds)):
        it = ds[i]
        h, f = it["history"].numpy(), it["future"].numpy()
        np.testing.assert_allclose(h[-1, :2], 0.0, atol=1e-4)  # the target at the origin at t_pred
        v = h[-1, 2]
        if v > 3.0:
            moving += 1
            assert f[0, 1] > 0.5 * v * 0.5  # heading +y: the next half second goes forward
            assert abs(f[0, 0]) < 0.5 * abs(f[0, 1]) + 0.2
            # the future continues the history smoothly: first future step ~ last history step
            last = h[-1, :2] - h[-2, :2]
            assert np.linalg.norm(f[0] - last) < 0.35 * np.linalg.norm(last) + 0.3
        nb, m, c = it["neighbours"].numpy(), it["neighbour_mask"].numpy(), it["neighbour_class"].numpy()
        assert (c[~m[:, -1]] == -1).all()
        cur = nb[m[:, -1], -1, :2]  # neighbours are in the interaction space at t_pred
        assert (np.abs(cur[:, 0]) <= 25.0).all() and (cur[:, 1] <= 40.0).all() and (cur[:, 1] >= -10.0).all()
        r = it["raster"].numpy()
        assert r.shape == (9, 100, 100) and r[6, 79:81, 49:51].max() == 255  # the target's own box
        assert it["distance"].numpy()[79:81, 49:51].max() < 0.5  # it stands on the road
    assert moving > 10


def test_loader_workers_and_determinism(tiny):
    _, root, _ = tiny
    ds = PredictionDataset(root, "train")

    def batches():
        g = torch.Generator().manual_seed(3)
        dl = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=2, collate_fn=collate,
                                         generator=g)
        return [b["future"] for b in dl]

    a, b = batches(), batches()
    assert len(a) == len(b) == (len(ds) + 15) // 16
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)


def test_flip_augmentation_is_removed_with_a_reason(tiny):
    _, root, _ = tiny
    with pytest.raises(ValueError, match="augment_flip was removed: mirroring a keep-right world gives keep-left"):
        PredictionDataset(root, "train", augment_flip=True)
    with pytest.raises(ValueError, match="augment_flip was removed"):
        PredictionDataset(root, "train", augment_flip=False)  # the keyword itself is gone
    with pytest.raises(TypeError, match="flip_lr"):
        PredictionDataset(root, "train", flip_lr=True)
    with pytest.raises(ValueError, match="TrainConfig.augment_flip: augment_flip was removed"):
        train_config("default", augment_flip=False)
    ds = PredictionDataset(root, "train", with_raster=False)
    x0 = ds.__getitems__(list(range(len(ds))))["future"]
    assert x0.equal(torch.from_numpy(ds.inst["future"]))  # as stored: nothing mirrored


def test_bad_inputs_name_the_thing_at_fault(tiny, tmp_path):
    cfg, root, man = tiny
    with pytest.raises(ValueError, match="split 'tset' does not exist"):
        PredictionDataset(root, "tset")
    with pytest.raises(ManifestError, match="no manifest"):
        PredictionDataset(tmp_path, "train")
    bad = tmp_path / "copy"
    shutil.copytree(root, bad)
    shard = bad / "train" / man["splits"]["train"]["shards"]["0"]["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ManifestError, match="shard-00000.npz: contents do not match"):
        PredictionDataset(bad, "train")
    shard.write_bytes(bytes(data[: len(data) // 3]))  # truncated
    with pytest.raises(ManifestError, match="shard-00000.npz"):
        PredictionDataset(bad, "train")
    shard.unlink()
    with pytest.raises(ManifestError, match="missing"):
        PredictionDataset(bad, "train")
    m = json.loads((bad / "manifest.json").read_text())
    m["schema_version"] = 99
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ManifestError, match="schema version 99, this code reads 2; regenerate"):
        load_manifest(bad)
    with pytest.raises(ManifestError, match="holds another dataset"):
        generate(preset_config("small", **{**TINY, "seed": 5}), root, workers=1, progress=False)
    with pytest.raises(ValueError, match="unknown preset"):
        preset_config("huge")


def test_a_dataset_of_the_old_schema_is_refused_naming_the_change(tiny, tmp_path):
    _, root, _ = tiny
    old = tmp_path / "old"
    old.mkdir()
    m = json.loads((root / "manifest.json").read_text())
    m["schema_version"] = 1  # as written before target selection: no candidates or dropped counts
    for sp in m["splits"].values():
        for key in ("candidates", "dropped", "maneuver"):
            del sp[key]
    (old / "manifest.json").write_text(json.dumps(m))
    msg = r"schema version 1, this code reads 2 \(version 2: targets are selected by DatasetConfig.target_selection"
    with pytest.raises(ManifestError, match=msg):
        PredictionDataset(old, "train")
    with pytest.raises(ManifestError, match=msg):
        generate(preset_config("small", **TINY), old, workers=1, progress=False)
    from training.cli import main

    assert main(["dataset", "stats", str(old)]) == 2


def test_a_selection_that_keeps_nothing_is_an_error_not_an_endless_run(tmp_path, monkeypatch):
    monkeypatch.setattr(datagen, "NO_YIELD_SHARDS", 2)
    cfg = preset_config("small", **{**TINY, "split_sizes": (10, 0, 0, 0), "stationary_radius_m": 500.0})
    with pytest.raises(ValueError, match=r"split 'train': 2 shards gave no instance \(\d+ candidates; "
                       r"target_selection 'challenge', stationary_radius_m 500"):
        generate(cfg, tmp_path / "none", workers=1, progress=False)


def test_report_shows_the_selection_and_maneuver_mix_per_split(tiny):
    from training.evaluate import KS, OFFROAD_K, TABLE1_METRICS, _markdown, _report

    _, root, man = tiny
    ds = PredictionDataset(root, "test", with_raster=False)
    n = len(ds)
    per = {"cv": {m: np.ones(n) for m in TABLE1_METRICS if m != "offroad_rate"}
           | {f"offroad_{k}": np.zeros(n) for k in (*KS, OFFROAD_K)}}
    rep = _report(ds, "test", n, ["cv"], per, ds.inst["maneuver"])
    for s in SPLITS:
        sp = man["splits"][s]
        assert rep["splits"][s] == {"rule": "challenge", "stationary_radius_m": 1.0, "instances": sp["instances"],
                                    "candidates": sp["candidates"], "dropped": sp["dropped"],
                                    "maneuver": sp["maneuver"]}
    md = _markdown(rep)
    assert "stays within 1 m of its start over its whole history and future is dropped" in md
    sp = man["splits"]["val"]
    mix = " | ".join(f"{sp['maneuver'][m]} ({sp['maneuver'][m] / sp['instances']:.0%})" for m in MANEUVERS)
    assert (f"| val | challenge | {sp['instances']} | {sp['candidates']} | {sp['dropped']} "
            f"({sp['dropped'] / sp['candidates']:.0%}) | {mix} |") in md


def test_interrupted_generation_resumes_to_the_same_result(tmp_path):
    cfg = preset_config("small", **{**TINY, "split_sizes": (60, 20, 20, 20)})
    a, b = tmp_path / "a", tmp_path / "b"
    generate(cfg, a, workers=1, progress=False, max_shards=2)  # "interrupted" after two shards
    assert not load_manifest(a).get("complete")
    with pytest.raises(ManifestError, match="not finished"):
        PredictionDataset(a, "train")
    (a / "val").mkdir(exist_ok=True)  # (two shards may all be train shards)
    (a / "val" / ".shard-00009.npz.x.tmp").write_bytes(b"half-written")  # debris of a killed writer
    ma = generate(cfg, a, workers=2, progress=False)
    mb = generate(cfg, b, workers=1, progress=False)
    for s in SPLITS:
        assert ma["splits"][s] == mb["splits"][s]
    files_a = sorted(p.relative_to(a).as_posix() for p in a.rglob("*.npz"))
    files_b = sorted(p.relative_to(b).as_posix() for p in b.rglob("*.npz"))
    assert files_a == files_b


def test_batched_fetch_matches_single_items(tiny):
    _, root, _ = tiny
    ds = PredictionDataset(root, "val")
    idx = [0, 5, 9, 17]
    batch = ds.__getitems__(idx)
    ref = collate([ds[i] for i in idx])
    assert set(batch) == set(ref)
    for k in ref:
        assert batch[k].equal(ref[k]), k
    assert collate(batch) is batch


def test_cli_generate_and_stats(tiny, tmp_path, capsys):
    from training.cli import main

    _, root, _ = tiny
    fig = tmp_path / "stats.png"
    assert main(["dataset", "stats", str(root), "--figure", str(fig), "--json"]) == 0
    out = capsys.readouterr().out
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["train"]["instances"] == 120 and sum(stats["val"]["maneuver"].values()) == 40
    sel = stats["train"]["selection"]
    assert sel["rule"] == "challenge" and sel["candidates"] - sel["dropped"] == 120 and sel["dropped"] > 0
    assert out.startswith("target selection: challenge (as the nuScenes prediction challenge")
    assert (f"selection challenge: {sel['candidates']} candidates, {sel['dropped']} dropped "
            f"({sel['dropped'] / sel['candidates']:.0%})") in out
    assert fig.stat().st_size > 1000
    assert main(["generate", "--preset", "nuscenes", "--out", str(root), "--quiet"]) == 2
    assert "holds another dataset" in capsys.readouterr().err
    assert main(["generate", "--preset", "galaxy", "--out", str(tmp_path / "x"), "--quiet"]) == 2


def test_generate_defaults_to_one_worker_per_usable_core_and_does_not_load_torch(tmp_path, monkeypatch):
    import multiprocessing as mp
    import os
    import subprocess
    import sys

    from training.cores import usable_cores

    if hasattr(os, "sched_getaffinity"):
        assert usable_cores() == len(os.sched_getaffinity(0))  # the affinity mask, not cpu_count
    def no_pool(*a):
        pytest.fail("generate started a worker pool with one usable core")

    monkeypatch.setattr(mp, "get_context", no_pool)
    monkeypatch.setattr(datagen, "usable_cores", lambda: 1)  # e.g. `taskset -c 0 jam generate`
    cfg = preset_config("small", **{**TINY, "split_sizes": (8, 4, 4, 4)})
    man = generate(cfg, tmp_path / "one", progress=False)
    for split, want in zip(datagen.SPLITS, cfg.split_sizes, strict=True):  # generated in-process, every split
        assert sum(sh["instances"] for sh in man["splits"][split]["shards"].values()) >= want, split
    code = "import sys, training.datagen; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"  # generation stays free of torch's import time in every worker
