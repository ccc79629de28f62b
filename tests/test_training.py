import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import load_file

from predictor.registry import build_model
from training.cli import main as jam
from training.datagen import generate, preset_config
from training.evaluate import KS, TABLE1_METRICS, evaluate
from training.train import (
    CheckpointError,
    TrainConfig,
    dataset_fingerprint,
    load_checkpoint,
    load_optimizer_state,
    load_run,
    make_optimizer,
    train,
    train_config,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = {"split_sizes": (96, 32, 32, 16), "episodes_per_shard": 1, "episode_s": 12.0, "seen_layouts": 2,
        "unseen_layouts": 1, "world": {"traffic": {"warmup_s": 20.0}}}
#: seconds per run: tiny CNN, few batches, no worker processes
TINY = {"epochs": 2, "batch_size": 16, "max_train_batches": 4, "max_val_batches": 2, "warmup_steps": 2,
        "num_workers": 0, "model": {"hidden": 16, "backbone": {"widths": [8, 8, 16]}}}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "ds"
    generate(preset_config("small", **DATA), root, workers=1, progress=False)
    return root


def _cfg(**kw):
    return train_config("default", **{**TINY, **kw})


def _same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_mtp_trains_checkpoints_and_resumes_exactly(data, tmp_path, monkeypatch):
    full = train(data, "mtp", _cfg(), tmp_path / "full", progress=False)
    assert full["epochs"] == 2
    ck_full = load_checkpoint(tmp_path / "full" / "last.pt", "mtp")
    # the checkpoint is plain tensors and containers, with the configs, data identity and versions
    raw = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    assert raw["train_config"]["batch_size"] == 16 and raw["model_config"]["hidden"] == 16
    assert raw["versions"]["torch"] and raw["data"]["future_steps"] == 12
    assert raw["optimizer_state"]["param_groups"][0]["fused"] is True  # make_optimizer's fused Adam on the CPU
    lines = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    assert any((tmp_path / "full" / "tb").iterdir())

    # interrupt a second run during epoch 2, after epoch 1's checkpoint, then resume it
    import training.train as T

    real, calls = T._validate, []

    def interrupting(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(T, "_validate", interrupting)
    with pytest.raises(KeyboardInterrupt):
        train(data, "mtp", _cfg(), tmp_path / "cut", progress=False)
    monkeypatch.setattr(T, "_validate", real)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["state"]["epoch"] == 1
    # loader processes and the logging interval cannot change the weights: a resume may change them
    train(data, "mtp", _cfg(num_workers=1, log_every=1), tmp_path / "cut", resume=True, progress=False)
    ck_cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    _same_state(ck_full["model_state"], ck_cut["model_state"])
    assert ck_full["state"]["history"][-1]["minADE_5"] == ck_cut["state"]["history"][-1]["minADE_5"]
    assert ck_full["optimizer_state"]["state"][0]["step"] == ck_cut["optimizer_state"]["state"][0]["step"]

    # the run's model loads and predicts
    model, ck = load_run(tmp_path / "cut")
    assert ck["model_name"] == "mtp" and not model.training


def test_a_fused_adam_state_resumes_on_the_kernel_chosen_for_this_device():
    """A checkpoint saved with the fused Adam loads into a non-fused optimizer (a device or torch
    without the fused kernel) without bringing the fused flag along, and steps as the fused one."""
    torch.manual_seed(0)
    model = build_model("mtp", {"hidden": 16, "backbone": {"widths": [8, 8, 16]}})
    params = list(model.parameters())
    fused = make_optimizer(model, TrainConfig())
    assert fused.param_groups[0]["fused"] is True
    for _ in range(2):
        fused.zero_grad()
        sum((p * p).sum() for p in params).backward()
        fused.step()
    buf = io.BytesIO()  # through a file, as a checkpoint: state_dict() shares the live step tensors
    torch.save(fused.state_dict(), buf)
    buf.seek(0)
    saved = torch.load(buf)
    twin = [p.detach().clone().requires_grad_() for p in params]
    plain = torch.optim.Adam(twin, lr=1.0, foreach=True)  # lr and moments must come from the checkpoint
    load_optimizer_state(plain, saved)
    g = plain.param_groups[0]
    assert not g["fused"] and g["foreach"] is True and g["lr"] == fused.param_groups[0]["lr"]
    assert saved["param_groups"][0]["fused"] is True  # the checkpoint itself is left as it was
    for opt, ps in ((fused, params), (plain, twin)):
        opt.zero_grad()
        sum((p * p).sum() for p in ps).backward()
        opt.step()
    for a, b in zip(params, twin, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    with pytest.raises(CheckpointError, match="param_groups"):
        load_optimizer_state(plain, {"state": {}})
    with pytest.raises(CheckpointError, match="2 parameter groups"):
        load_optimizer_state(plain, dict(saved, param_groups=saved["param_groups"] * 2))


def test_resume_refuses_wrong_model_or_config(data, tmp_path):
    train(data, "mtp", _cfg(epochs=1), tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match="holds a run already"):
        train(data, "mtp", _cfg(epochs=1), tmp_path / "r", progress=False)
    with pytest.raises(CheckpointError, match="model 'mtp', not 'multipath'"):
        train(data, "multipath", _cfg(epochs=2), tmp_path / "r", resume=True, progress=False)
    with pytest.raises(CheckpointError, match="lr"):
        train(data, "mtp", _cfg(epochs=2, lr=0.01), tmp_path / "r", resume=True, progress=False)
    with pytest.raises(CheckpointError, match="hidden"):
        train(data, "mtp", _cfg(epochs=2, model={"hidden": 32}), tmp_path / "r", resume=True, progress=False)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
    # extending the epoch budget is allowed; the schedule keeps the horizon the run started with; settings
    # that cannot change the weights may change too
    s = train(data, "mtp", _cfg(epochs=2, max_val_batches=1, log_every=3), tmp_path / "r", resume=True,
              progress=False)
    assert s["epochs"] == 2
    ck = load_checkpoint(tmp_path / "r" / "last.pt")
    assert ck["state"]["schedule_epochs"] == 1
    lines = (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]


def test_resume_follows_a_moved_dataset_and_refuses_another(data, tmp_path):
    import shutil

    shutil.copytree(data, tmp_path / "here")
    train(tmp_path / "here", "mtp", _cfg(epochs=1), tmp_path / "r", progress=False)
    (tmp_path / "here").rename(tmp_path / "there")  # the folder moves: the data are the same
    s = train(tmp_path / "there", "mtp", _cfg(epochs=2), tmp_path / "r", resume=True, progress=False)
    assert s["epochs"] == 2
    ck = load_checkpoint(tmp_path / "r" / "last.pt")
    assert ck["data"]["fingerprint"] == dataset_fingerprint(json.loads((data / "manifest.json").read_text()))
    # another dataset: the same files under another generation config (here: another seed in the manifest)
    man = json.loads((tmp_path / "there" / "manifest.json").read_text())
    man["config"]["seed"] += 1
    (tmp_path / "there" / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match=r"contents \(config and shard hashes\).*do not match"):
        train(tmp_path / "there", "mtp", _cfg(epochs=3), tmp_path / "r", resume=True, progress=False)


def test_schedule_warms_up_then_decays_and_holds_past_its_horizon():
    from training.train import _lr_factor

    cfg = _cfg(warmup_steps=10)
    f = [_lr_factor(cfg, s, 100, 2) for s in range(0, 400, 5)]
    assert f[0] == pytest.approx(0.1) and max(f) <= 1.0
    assert f[-1] == pytest.approx(0.01) and f[40] == pytest.approx(0.01)  # step 200 = the 2-epoch horizon
    assert all(a >= b for a, b in zip(f[2:], f[3:], strict=False))


def test_data_decides_the_horizon_but_a_conflicting_setting_is_an_error(data, tmp_path):
    with pytest.raises(ValueError, match="model.future_steps is 6"):
        train(data, "mtp", _cfg(epochs=1, model={**TINY["model"], "future_steps": 6}), tmp_path / "f",
              progress=False)


def _record_dtypes(monkeypatch) -> list[torch.dtype]:
    """Make train() build models whose first linear layer records the dtype of its output."""
    import training.train as T

    seen: list[torch.dtype] = []
    real = T.build_model

    def build(*a, **k):
        m = real(*a, **k)
        m.fc[0].register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
        return m

    monkeypatch.setattr(T, "build_model", build)
    return seen


def test_bf16_autocast_engages_inside_the_forward_pass(data, tmp_path, monkeypatch):
    seen = _record_dtypes(monkeypatch)
    s = train(data, "covernet", _cfg(epochs=1, bf16=True), tmp_path / "bf16", progress=False)
    assert np.isfinite(s["minADE_5"])
    assert seen and set(seen) == {torch.bfloat16}  # training and validation batches alike
    seen.clear()
    # bf16=false, not the default "auto": on a CPU with avx512_bf16 or AMX, auto chooses bf16
    train(data, "covernet", _cfg(epochs=1, bf16=False), tmp_path / "fp32", progress=False)
    assert seen and set(seen) == {torch.float32}


def test_nested_overrides_merge_into_the_preset():
    from training.cli import _parse_sets

    # the paper's 0.1 m/px survives a --set of another raster field
    cfg = train_config("paper", **_parse_sets(["raster.fade_history=false"]))
    assert cfg.raster == {"meters_per_pixel": 0.1, "fade_history": False}
    assert cfg.model == {"backbone": {"kind": "resnet50"}}
    cfg = train_config("paper", **_parse_sets(["model.backbone.pretrained=w.pt", "model.modes=8"]))
    assert cfg.model == {"backbone": {"kind": "resnet50", "pretrained": "w.pt"}, "modes": 8}
    cfg = train_config("tiny", model={"backbone": {"widths": [8, 8, 8]}})
    assert cfg.model == {"hidden": 32, "backbone": {"widths": [8, 8, 8]}}
    # a JSON object given to --set merges with the pairs before it, in either order
    assert _parse_sets(["model.modes=8", 'model={"hidden": 4}']) == {"model": {"modes": 8, "hidden": 4}}
    assert _parse_sets(['model={"hidden": 4}', "model.modes=8"]) == {"model": {"modes": 8, "hidden": 4}}
    with pytest.raises(ValueError, match="'model' is set twice, as a group and as a value"):
        _parse_sets(["model.modes=8", "model=3"])
    with pytest.raises(ValueError, match="empty part"):
        _parse_sets(["model..modes=8"])


def test_a_json_config_file_merges_with_set_overrides(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"raster": {"meters_per_pixel": 0.25, "side_m": 20.0}, "epochs": 3}))
    cfg = train_config(str(f), raster={"fade_history": False}, epochs=4)
    assert cfg.raster == {"meters_per_pixel": 0.25, "side_m": 20.0, "fade_history": False} and cfg.epochs == 4


def test_raster_override_merges_into_the_datasets_raster(data, monkeypatch):
    import training.train as T

    man = json.loads((data / "manifest.json").read_text())
    man["config"]["world"]["raster"] = {**man["config"]["world"]["raster"], "side_m": 20.0, "image_size": [100, 80]}
    monkeypatch.setattr(T, "load_manifest", lambda root: man)
    r = T._raster_config(data, {"meters_per_pixel": 0.25})
    # the dataset's extents are kept, its image-size check (of the old resolution) is dropped
    assert (r.meters_per_pixel, r.side_m, r.ahead_m, r.image_size) == (0.25, 20.0, 40.0, None)
    assert T._raster_config(data, {}) is None  # no override: the dataset's own config
    with pytest.raises(ValueError, match="TrainConfig.raster.*whole number"):
        T._raster_config(data, {"meters_per_pixel": 0.3})


# ------------------------------------------------------------------------------------------------
# model targets on hand-made cases
F_STEPS = 4
SMALL = {"hidden": 8, "future_steps": F_STEPS, "backbone": {"widths": [8]}}


def _lines(*lateral: float) -> torch.Tensor:
    """Trajectories [len(lateral), F, 2] at constant lateral offsets, 1 m per step ahead."""
    y = torch.arange(1, F_STEPS + 1, dtype=torch.float32)
    return torch.stack([torch.stack((torch.full_like(y, x), y), 1) for x in lateral])


def test_mtp_regresses_and_classifies_the_mode_of_lowest_average_displacement():
    m = build_model("mtp", {**SMALL, "modes": 3})
    gt = _lines(0.0)
    a = _lines(0.6)[0]  # 0.6 m off everywhere: ADE 0.6, FDE 0.6
    b = _lines(0.0)[0].clone()
    b[-1, 0] = 2.0  # on the gt but its last point 2 m off: ADE 0.5, FDE 2 -> the best by ADE
    c = _lines(5.0)[0]
    traj = torch.stack((a, b, c))[None]
    logits = torch.tensor([[0.3, -1.2, 2.0]])
    terms = m.loss({"traj": traj, "logits": logits}, {"future": gt})
    torch.testing.assert_close(terms["classification"], F.cross_entropy(logits, torch.tensor([1])))
    torch.testing.assert_close(terms["regression"], F.smooth_l1_loss(b, gt[0]))
    # only the best mode receives the regression gradient
    traj.requires_grad_(True)
    m.loss({"traj": traj, "logits": logits}, {"future": gt})["regression"].backward()
    assert traj.grad[0, 1].abs().sum() > 0 and traj.grad[0, [0, 2]].abs().sum() == 0


def test_multipath_regresses_the_residual_to_the_nearest_anchor():
    m = build_model("multipath", {**SMALL, "modes": 3})
    anchors = _lines(-4.0, 0.0, 4.0)
    m.trajectory_set.copy_(anchors)
    m.fitted.fill_(True)
    gt = _lines(3.0)  # nearest anchor: 2 (1 m off), although mode 1's prediction below hits it exactly
    residual = torch.zeros(1, 3, F_STEPS, 2)
    residual[0, 1, :, 0] = 3.0
    logits = torch.tensor([[1.0, 0.5, -0.5]])
    out = {"traj": anchors + residual, "residual": residual, "logits": logits}
    terms = m.loss(out, {"future": gt})
    torch.testing.assert_close(terms["classification"], F.cross_entropy(logits, torch.tensor([2])))
    # target gt - anchor_2 = -1 m in x at every step: 0.5 * mean over steps of |r - target|^2 = 0.5
    torch.testing.assert_close(terms["regression"], torch.tensor(0.5))
    residual[0, 2, :, 0] = -1.0  # the exact residual: no regression loss left
    assert float(m.loss(out, {"future": gt})["regression"]) == 0.0


def test_covernet_classifies_the_nearest_member_of_its_set():
    m = build_model("covernet", {**SMALL, "modes": 4})
    members = _lines(-6.0, -2.0, 2.0, 6.0)
    m.trajectory_set.copy_(members)
    m.fitted.fill_(True)
    gt = torch.cat((_lines(1.2), _lines(-5.0), _lines(0.1)))  # nearest: 2, 0, 2 (0.1 is nearer 2 than -2)
    logits = torch.randn(3, 4, generator=torch.Generator().manual_seed(0))
    traj = members[None].expand(3, -1, -1, -1)
    terms = m.loss({"traj": traj, "logits": logits}, {"future": gt})
    torch.testing.assert_close(terms["loss"], F.cross_entropy(logits, torch.tensor([2, 0, 2])))


@pytest.fixture
def one_thread():
    """Tiny models train fastest on one thread (two contend with the other processes here)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", ["mtp", "multipath", "covernet"])
def test_each_model_overfits_one_fixed_batch(name, one_thread):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    t = torch.arange(1, 13, dtype=torch.float32)[:, None] * 0.5
    fut = torch.stack([torch.cat((0 * t, 5 * t), 1), torch.cat((0.3 * t ** 2, 8 * t), 1),
                       torch.cat((-0.4 * t ** 2, 6 * t), 1), torch.cat((0 * t, 0.5 * t), 1)])
    batch = {"raster": torch.randint(0, 256, (4, 9, 32, 32), dtype=torch.uint8, generator=g),
             "history": torch.randn(4, 5, 5, generator=g), "future": fut}
    m = build_model(name, {"hidden": 32, "modes": 4 if name != "covernet" else 8,
                           "backbone": {"widths": [8, 8, 8]}})
    if hasattr(m, "fit_to_data"):  # anchors / set from noisy copies of the batch's futures
        m.fit_to_data(np.concatenate([fut.numpy() + np.random.default_rng(i).normal(0, 1.0, fut.shape)
                                      for i in range(4)]))
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = m.loss(m(batch), batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.1 * losses[0], losses[::10]


def test_train_config_errors_name_the_key():
    with pytest.raises(ValueError, match="did you mean 'epochs'"):
        train_config("default", epoch=3)
    with pytest.raises(ValueError, match="TrainConfig.schedule"):
        train_config("default", schedule="linear")
    with pytest.raises(ValueError, match="unknown training config 'fast'"):
        train_config("fast")
    with pytest.raises(ValueError, match="did you mean 'hidden'"):
        build_model("mtp", {"hiden": 3})
    with pytest.raises(ValueError, match="unknown model 'mpt'.*did you mean 'mtp'"):
        build_model("mpt")
    with pytest.raises(ValueError, match="step_epochs: applies to schedule 'step'"):
        train_config("default", step_epochs=3)
    with pytest.raises(ValueError, match="widths: applies to kind 'light'"):
        build_model("mtp", {"backbone": {"kind": "resnet50", "widths": [8]}})


def test_models_share_the_prediction_interface():
    B = 3
    batch = {"raster": torch.randint(0, 255, (B, 9, 100, 100), dtype=torch.uint8), "history": torch.randn(B, 5, 5),
             "future": torch.randn(B, 12, 2)}
    small = {"hidden": 8, "backbone": {"widths": [8, 8, 8]}}
    for name, K in (("mtp", 16), ("multipath", 16), ("covernet", 64)):
        m = build_model(name, small)
        if hasattr(m, "fit_to_data"):
            with pytest.raises(RuntimeError, match="fit_to_data"):
                m(batch)
            m.fit_to_data(np.random.default_rng(0).normal(size=(200, 12, 2)))
        out = m(batch)
        assert out["traj"].shape == (B, K, 12, 2) and out["probs"].shape == (B, K)
        torch.testing.assert_close(out["probs"].sum(1), torch.ones(B))
        loss = m.loss(out, batch)["loss"]
        loss.backward()
        assert torch.isfinite(loss)


def test_multipath_anchors_are_training_kmeans_centres():
    rng = np.random.default_rng(1)
    centres = np.stack([np.linspace([0, 0], [x, 30], 12) for x in (-20, 0, 20)])
    fut = np.concatenate([c + rng.normal(scale=0.1, size=(50, 12, 2)) for c in centres])
    m = build_model("multipath", {"modes": 3, "hidden": 8, "backbone": {"widths": [8]}})
    m.fit_to_data(fut)
    got = m.trajectory_set.numpy()[np.argsort(m.trajectory_set.numpy()[:, -1, 0])]
    np.testing.assert_allclose(got, centres, atol=0.1)


def test_evaluate_writes_table1_with_every_model_and_metric(data, tmp_path):
    runs = tmp_path / "runs"
    train(data, "mtp", _cfg(epochs=1), runs / "mtp", progress=False)
    train(data, "multipath", _cfg(epochs=1), runs / "multipath", progress=False)
    out = tmp_path / "results"
    rep = evaluate(data, ["cv", "oracle", "mtp", str(runs / "multipath")], out, runs=runs, workers=0,
                   progress=False)
    table = json.loads((out / "table1.json").read_text())
    assert list(table) == ["cv", "oracle", "mtp", "multipath"]
    for v in table.values():
        assert list(v) == list(TABLE1_METRICS)
        assert all(np.isfinite(x) for x in v.values())
        assert 0 <= v["offroad_rate"] <= 1 and 0 <= v["missrate_5_2"] <= 1
    # physics baselines have one mode: every k gives the same value; the oracle is never worse than cv
    assert table["cv"]["minADE_1"] == table["cv"]["minADE_15"]
    assert table["oracle"]["minADE_1"] <= table["cv"]["minADE_1"]
    md = (out / "table1.md").read_text()
    assert "MissRate_10,2" in md and "| oracle |" in md and "Maneuver mix" in md
    curves = json.loads((out / "curves.json").read_text())["curves"]
    assert all(f"minADE_{k}" in curves["mtp"] and f"offroad_{k}" in curves["mtp"] for k in KS)
    assert (out / "metrics_vs_k.png").stat().st_size > 1000
    assert rep["instances"] == 32
    # Table I's off-road rate counts every one of MTP's 16 modes (the devkit's rate), computed here anew:
    # its predictions, in the world frame, along paths interpolated every 0.1 m against the exact layout
    from envs.drivable import path_offroad
    from envs.geometry import target_to_world
    from training.dataset import PredictionDataset, collate

    model, ck = load_run(runs / "mtp")
    ds = PredictionDataset(data, "test", raster=ck["data"]["raster"])
    with torch.no_grad():
        traj = model(collate(ds.__getitems__(list(range(len(ds))))))["traj"].numpy()
    assert traj.shape[1] == 16
    off = np.array([path_offroad(ds.layouts[ds.episode_index[i]],
                                 target_to_world(traj[i], ds.inst["origin"][i], float(ds.inst["heading"][i])))
                    for i in range(len(ds))])
    assert table["mtp"]["offroad_rate"] == pytest.approx(off.mean(), abs=1e-12)
    assert curves["mtp"]["offroad_all"] == table["mtp"]["offroad_rate"]
    assert table["cv"]["offroad_rate"] == curves["cv"]["offroad_15"]  # one mode: every k alike
    with pytest.raises(ValueError, match="no run folder"):
        evaluate(data, ["cv", "nope"], out, runs=runs, workers=0, progress=False)


def test_offroad_of_ground_truth_and_shifted_futures(data):
    """The evaluator's check in the target frame: every ground-truth future is on the road; the same
    future 30 m to the side leaves it; both as the geometry says, instance by instance."""
    from envs.drivable import on_road, path_offroad
    from envs.geometry import target_to_world
    from training.dataset import PredictionDataset
    from training.evaluate import _Offroad

    ds = PredictionDataset(data, "test", with_raster=False)
    idx = np.arange(len(ds))
    gt = ds.inst["future"][idx].astype(np.float64)
    shifted = gt + [30.0, 0.0]
    check = _Offroad(ds)
    off = check(idx, np.stack((gt, shifted, -shifted), 1))  # [N, 3]: gt, 30 m right, 30 m left and behind
    assert not off[:, 0].any()
    assert off[:, 1:].mean() > 0.9
    for i in idx:
        lay, o, h = ds.layouts[ds.episode_index[i]], ds.inst["origin"][i], float(ds.inst["heading"][i])
        assert on_road(lay, o)  # the target frame's origin is the target, on the road
        for j, t in enumerate((gt[i], shifted[i], -shifted[i])):
            assert off[i, j] == path_offroad(lay, target_to_world(t, o, h))


def test_cli_train_and_evaluate(data, tmp_path, capsys):
    run = tmp_path / "cov"
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()] + ["--set=epochs=1"]
    assert jam(["train", "--data", str(data), "--model", "covernet", "--out", str(run), "--quiet", *sets]) == 0
    assert jam(["evaluate", "--data", str(data), "--models", f"cv,{run}", "--out", str(tmp_path / "res"),
                "--workers", "0", "--quiet", "--max-k", "20"]) == 0
    assert "covernet" in capsys.readouterr().out
    curves = json.loads((tmp_path / "res" / "curves.json").read_text())["curves"]["covernet"]
    assert {"minADE_20", "minADE_15", "missrate_20_2"} <= set(curves) and "minADE_21" not in curves
    assert jam(["evaluate", "--data", str(data), "--models", "cv", "--out", str(tmp_path / "r2"), "--max-k", "10"]) == 2
    assert "--max-k must be at least 15" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()
    assert jam(["train", "--data", str(data), "--model", "mtp", "--out", str(tmp_path / "x"), "--set", "epoch=1"]) == 2
    assert "did you mean 'epochs'" in capsys.readouterr().err


def test_torchrun_two_processes_gloo(data, tmp_path):
    run = tmp_path / "ddp"
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({**TINY, "epochs": 1}))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
           "training.cli", "train", "--data", str(data), "--model", "mtp", "--config", str(cfg), "--out", str(run),
           "--quiet"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    conf = json.loads((run / "config.json").read_text())
    assert conf["world_size"] == 2
    ck = load_checkpoint(run / "last.pt", "mtp")
    hist = ck["state"]["history"]
    assert len(hist) == 1 and hist[0]["val_instances"] == 32  # both halves of val counted once
    assert ck["state"]["step"] == 3  # 96 instances shared by 2 processes, 16 per batch
    # the ranks leave through finish_distributed's os._exit: rank 0's summary was flushed first
    printed = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert len(printed) == 1 and printed[0]["epochs"] == 1


def test_finish_distributed_is_a_no_op_without_a_group():
    from training.distributed import finish_distributed

    assert finish_distributed() is None  # in-process callers (and this test run) carry on


def test_load_predictor_by_name_or_run_folder(data, tmp_path):
    from predictor.interface import LearnedPredictor, Predictor
    from predictor.physics import ConstantVelocity, PhysicsOracle
    from training.checkpoint import load_predictor
    from training.dataset import PredictionDataset, collate

    runs = tmp_path / "runs"
    train(data, "mtp", _cfg(epochs=1), runs / "mtp", progress=False)
    cv = load_predictor("cv", dt=0.25, steps=6)
    assert isinstance(cv, ConstantVelocity) and (cv.dt, cv.steps) == (0.25, 6)
    assert isinstance(load_predictor("oracle"), PhysicsOracle)
    p = load_predictor("mtp", runs=runs, dt=0.5, steps=12)
    model, ck = load_run(runs / "mtp")
    assert isinstance(p, LearnedPredictor) and isinstance(p, Predictor)
    assert p.name == "mtp" and p.needs_raster and p.raster == ck["data"]["raster"] and p.run == runs / "mtp"
    # the same answer as the run's model, on rasters drawn with the config the predictor asks for
    ds = PredictionDataset(data, "test", raster=p.raster)
    batch = collate(ds.__getitems__(list(range(8))))
    out = p.predict(batch)
    with torch.no_grad():
        ref = model(batch)
    for k in ("traj", "probs", "logits"):
        torch.testing.assert_close(out[k], ref[k], rtol=0, atol=0)
    assert load_predictor(runs / "mtp", which="last").name == "mtp"  # a path works, and the last checkpoint
    # every bad name says what is at fault
    with pytest.raises(ValueError, match=r"'mtp': trained for 12 future steps at 2(\.0)? Hz, the data has 6 steps"):
        load_predictor("mtp", runs=runs, steps=6)
    with pytest.raises(ValueError, match="trained for 12 future steps at 2(\\.0)? Hz, the data has 12 steps at 4 Hz"):
        load_predictor("mtp", runs=runs, dt=0.25, steps=12)
    with pytest.raises(ValueError, match=r"'nope': no run folder at .*runs/nope.*or name cv, oracle or a run folder"):
        load_predictor("nope", runs=runs)
    with pytest.raises(ValueError, match="empty predictor name"):
        load_predictor(" ")
    (runs / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"empty/best.pt: no such checkpoint"):
        load_predictor("empty", runs=runs)
    with pytest.raises(ValueError, match="device 'gpu'"):
        load_predictor("cv", device="gpu")
    # jam evaluate says which --models entry is at fault, with the same error type
    with pytest.raises(CheckpointError, match=r"^--models .*empty/best.pt: no such checkpoint"):
        evaluate(data, ["cv", "empty"], tmp_path / "res", runs=runs, workers=0, progress=False)


def test_mha_jam_trains_checkpoints_resumes_and_evaluates(data, tmp_path):
    """A tiny MHA-JAM (off-road loss on) through the same loop as the baselines: train, checkpoint,
    resume to a longer run, evaluate beside constant velocity."""
    cfg = {"model": {"hidden": 16, "modes": 4, "backbone": {"widths": [8, 8, 16]}}}
    run = tmp_path / "mha"
    out = train(data, "mha-jam-offroad", _cfg(epochs=1, **cfg), run, progress=False)
    assert out["epochs"] == 1
    ck = load_checkpoint(run / "last.pt", "mha-jam-offroad")
    assert ck["model_config"]["modes"] == 4 and ck["model_config"]["offroad_weight"] > 0
    hist = ck["state"]["history"][-1]
    assert np.isfinite(hist["minADE_5"])
    train(data, "mha-jam-offroad", _cfg(epochs=2, **cfg), run, resume=True, progress=False)
    assert load_checkpoint(run / "last.pt")["state"]["epoch"] == 2
    model, ck = load_run(run)
    assert ck["model_name"] == "mha-jam-offroad"
    assert jam(["evaluate", "--data", str(data), "--models", f"cv,{run}", "--out", str(tmp_path / "res"),
                "--workers", "0", "--quiet"]) == 0
    table = json.loads((tmp_path / "res" / "table1.json").read_text())
    assert set(table) == {"cv", "mha-jam-offroad"}
    assert all(np.isfinite(v) for v in table["mha-jam-offroad"].values())


def test_bf16_is_chosen_by_a_measured_probe_unless_overridden(monkeypatch):
    import predictor.mha_jam as M
    from training.distributed import use_bf16

    cpu = torch.device("cpu")
    assert use_bf16(True, cpu) is True and use_bf16(False, cpu) is False  # the user's override wins
    for fast in (True, False):
        probe = {"fp32_gflops": 100.0, "bf16_gflops": 50.0, "use_bf16": fast}
        monkeypatch.setattr(M, "probe_bf16", lambda probe=probe: probe)
        assert use_bf16("auto", cpu) is fast
    assert train_config("default").bf16 == "auto"
    with pytest.raises(ValueError, match="TrainConfig.bf16"):
        train_config("default", bf16="yes")


def test_train_says_which_precision_its_forward_pass_runs_in_and_why(data, tmp_path, monkeypatch, capsys):
    import predictor.mha_jam as M

    train(data, "covernet", _cfg(epochs=1, bf16=False), tmp_path / "a")
    assert "covernet: forward pass in float32 on cpu (bf16=false set)" in capsys.readouterr().out
    monkeypatch.setattr(M, "probe_bf16", lambda: {"fp32_gflops": 100.0, "bf16_gflops": 612.4, "use_bf16": True})
    train(data, "covernet", _cfg(epochs=1, bf16="auto"), tmp_path / "b")
    out = capsys.readouterr().out
    assert "covernet: forward pass in bf16 autocast on cpu (bf16=auto: measured bf16 matmul 612 against fp32 100" in out
    assert json.loads((tmp_path / "b" / "config.json").read_text())["bf16"] is True


def test_loader_workers_auto_uses_only_the_cores_the_compute_threads_leave(monkeypatch):
    import training.distributed as D

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert D.loader_workers(3, cpu) == (3, "num_workers=3 set")  # a number is the user's, on any device
    assert D.loader_workers(0, cuda)[0] == 0
    assert D.loader_workers("auto", cuda)[0] == 2
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    for cores, threads, world, want in ((2, 2, None, 0), (3, 2, None, 1), (8, 2, None, 2), (16, 16, None, 0),
                                        (2, 1, 2, 0), (4, 1, 2, 2), (1, 1, None, 0)):
        monkeypatch.setattr(D, "usable_cores", lambda cores=cores: cores)
        monkeypatch.setattr(torch, "get_num_threads", lambda threads=threads: threads)
        n, why = D.loader_workers("auto", cpu, world)
        assert n == want, (cores, threads, world)
        assert why.startswith(f"num_workers=auto: {cores} cores") and "--set num_workers=N overrides" in why
    monkeypatch.setattr(D, "usable_cores", lambda: 4)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # torchrun: 4 processes of 1 thread take the 4 cores
    assert D.loader_workers("auto", cpu)[0] == 0


def test_num_workers_is_auto_by_default_and_a_bad_value_names_the_field():
    assert train_config("default").num_workers == "auto"
    assert train_config("default", num_workers=0).num_workers == 0
    for bad in ("two", -1, True, 1.5):
        with pytest.raises(ValueError, match=r"TrainConfig.num_workers.*integer >= 0 or \"auto\""):
            train_config("default", num_workers=bad)


def test_train_says_how_many_loader_workers_it_uses_and_records_them(data, tmp_path, monkeypatch, capsys):
    import training.distributed as D

    monkeypatch.setattr(D, "usable_cores", lambda: torch.get_num_threads())  # no core to spare: in-process
    train(data, "covernet", _cfg(epochs=1, bf16=False, num_workers="auto"), tmp_path / "a")
    out = capsys.readouterr().out
    assert f"; 0 loader workers (num_workers=auto: {torch.get_num_threads()} cores" in out
    assert json.loads((tmp_path / "a" / "config.json").read_text())["num_workers"] == 0


def test_ablate_trains_every_variant_and_head_count_resumes_and_reports(data, tmp_path, monkeypatch):
    import training.ablate as A
    import training.train as T

    sets = {**TINY, "epochs": 1, "model": {"hidden": 16, "backbone": {"widths": [8, 8, 16]}}}
    out = tmp_path / "abl"
    real, calls = T.train, []

    def dying(*a, **k):  # the sweep is interrupted during its fourth run
        calls.append(a[1])
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(T, "train", dying)
    with pytest.raises(KeyboardInterrupt):
        A.ablate(data, out, overrides=sets, heads=(2, 16), workers=0, progress=False)
    done = {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/last.pt")}
    assert len(done) == 3
    monkeypatch.setattr(T, "train", real)
    rep = A.ablate(data, out, overrides=sets, heads=(2, 16), workers=0, progress=False)
    assert {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/last.pt")
            if p.parent.name in done} == done  # finished runs kept, not retrained
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted([*A.VARIANTS, "mha-jam-L2"])
    assert set(rep["table1"]) == {*A.VARIANTS, "mha-jam-L2", "cv"} and set(rep["heads"]) == {2, 16}
    assert all(np.isfinite(v["minADE_L"]) for v in rep["heads"].values())
    assert "minADE_L falls as L grows" in rep["orderings"]
    for f in ("ablation.md", "ablation.json", "ablation_cues.png", "ablation_context.png", "ablation_offroad.png",
              "heads.png"):
        assert (out / f).stat().st_size > 0
    assert "Table II" in (out / "ablation.md").read_text()
    with pytest.raises(ValueError, match="model.modes"):
        A.ablate(data, out, overrides={**sets, "model": {"modes": 4}}, heads=(2,), progress=False)
    # the same folder with two variants and no L sweep: kept runs, an ordering only where the variants make one,
    # and no figure of variants not trained left behind
    rep = A.ablate(data, out, overrides=sets, heads=(16,), variants=("mha-jam", "mha-jam-offroad"), workers=0,
                   progress=False)
    assert {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/last.pt")
            if p.parent.name in done} == done
    assert list(rep["orderings"]) == ["off-road loss lowers the off-road rate"]
    assert rep["figures"] == ["ablation_offroad.png"] and set(rep["table1"]) == {"cv", "mha-jam", "mha-jam-offroad"}
    assert not (out / "ablation_cues.png").exists() and (out / "ablation_offroad.png").is_file()
    assert "ablation_cues" not in (out / "ablation.md").read_text()


def test_ablate_over_seeds_trains_each_seed_apart_pools_them_and_resumes(data, tmp_path, capsys):
    import training.ablate as A

    sets = {**TINY, "epochs": 1, "model": {"hidden": 16, "backbone": {"widths": [8, 8, 16]}}}
    out = tmp_path / "abl"
    variants = ("mha-jam", "mha-sam")
    rep = A.ablate(data, out, overrides=sets, heads=(2, 16), variants=variants, seeds=(3, 0), workers=0,
                   progress=False)
    per = {s: json.loads((out / f"seed{s}" / "ablation.json").read_text()) for s in (0, 3)}
    for s in (0, 3):  # each seed a whole ablation of its own, trained at that seed
        assert sorted(p.name for p in (out / f"seed{s}" / "runs").iterdir()) == ["mha-jam", "mha-jam-L2", "mha-sam"]
        cfg = json.loads((out / f"seed{s}" / "runs" / "mha-sam" / "config.json").read_text())
        assert cfg["train_config"]["seed"] == s
        assert set(per[s]["table1"]) == {"cv", *variants, "mha-jam-L2"}
    assert rep["seeds"] == [0, 3]
    j5 = rep["pooled"]["models"]["mha-jam"]["minADE_5"]
    assert j5["per_seed"] == {"0": per[0]["table1"]["mha-jam"]["minADE_5"],
                              "3": per[3]["table1"]["mha-jam"]["minADE_5"]}
    assert j5["mean"] == pytest.approx(sum(j5["per_seed"].values()) / 2)
    a, b = j5["per_seed"].values()
    assert j5["sd"] == pytest.approx(abs(a - b) / 2 ** 0.5)  # the sample sd of two
    assert json.loads((out / "ablation.json").read_text())["pooled"]["models"]["mha-jam"]["minADE_5"] == j5
    assert set(rep["pooled"]["head_to_head"]["against"]) == {"mha-sam"}
    # the orderings cover the variants trained; each on the means, with the seeds it holds at
    assert set(rep["orderings"]) == {*(f"mha-jam better than mha-sam on {k}" for k in A.ORDERING_METRICS),
                                     "minADE_L falls as L grows"}
    for what, o in rep["orderings"].items():
        assert o["n"] == 2 and o["holds_at"] == sum(per[s]["orderings"][what] for s in (0, 3))
    k = "minADE_10"
    m = {v: rep["pooled"]["models"][v][k]["mean"] for v in variants}
    assert rep["orderings"][f"mha-jam better than mha-sam on {k}"]["on_means"] == (m["mha-jam"] < m["mha-sam"])
    L2 = rep["heads"][2]["minADE_L"]
    assert L2["per_seed"] == {"0": per[0]["heads"]["2"]["minADE_L"], "3": per[3]["heads"]["2"]["minADE_L"]}
    md = (out / "ablation.md").read_text()
    assert "over 2 seeds" in md and "[seed 3](seed3/ablation.md)" in md and " of 2 seeds): minADE_L falls" in md
    assert "| mha-jam minus |" in md  # the paired differences
    # the figures of the variants present only, pooled and per seed
    for d in (out, out / "seed0"):
        assert (d / "ablation_context.png").stat().st_size > 0 and (d / "heads.png").stat().st_size > 0
        assert not (d / "ablation_cues.png").exists() and not (d / "ablation_offroad.png").exists()
        assert "ablation_cues.png" not in (d / "ablation.md").read_text()
    # run again through the CLI: every run is kept, only evaluated and pooled again
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("seed*/runs/*/last.pt")}
    argv = ["ablate", "--data", str(data), "--out", str(out), "--heads", "2,16", "--variants", "mha-jam,mha-sam",
            "--seeds", "3,0", "--workers", "0", "--quiet"]
    for kv in ("epochs=1", "batch_size=16", "max_train_batches=4", "max_val_batches=2", "warmup_steps=2",
               "num_workers=0", "model.hidden=16", "model.backbone.widths=[8,8,16]"):
        argv += ["--set", kv]
    assert jam(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in out.glob("seed*/runs/*/last.pt")} == stamps and len(stamps) == 6
    printed = capsys.readouterr().out
    assert " of 2 seeds): mha-jam better than mha-sam on minADE_5" in printed and "pooled over seeds 3,0" in printed
    # bad input is named
    for bad, msg in ((["--seeds", "0,a"], "--seeds must be comma-separated integers"),
                     (["--variants", "mha-jam,,mha-sam"], "got 'mha-jam', '', 'mha-sam'")):
        assert jam([*argv, *bad]) == 2
        assert msg in capsys.readouterr().err
    cfg_file = tmp_path / "seeded.json"
    cfg_file.write_text(json.dumps({"seed": 4}))
    with pytest.raises(ValueError, match=r"--config .*seeded.json sets seed=4"):
        A.ablate(data, out, config=str(cfg_file), overrides=sets, seeds=(0, 3), progress=False)
    with pytest.raises(ValueError, match="holds an ablation pooled over seeds"):  # one seed into a pooled folder
        A.ablate(data, out, overrides=sets, progress=False)
    with pytest.raises(ValueError, match="holds a single-seed ablation"):
        A.ablate(data, out / "seed0", overrides=sets, seeds=(0, 3), progress=False)
    for kw, msg in (({"seeds": (0,)}, "--seeds must be 2 or more"), ({"seeds": (0, 0)}, "--seeds must be 2 or more"),
                    ({"seeds": (0, -1)}, "--seeds must be 2 or more"), ({"seeds": (0, True)}, "--seeds must be"),
                    ({"variants": ("mha-sam", "mha-m")}, "mha-jam among them"),
                    ({"variants": ("mha-jam", "mha-x")}, "--variants must be distinct names"),
                    ({"heads": (2, 2)}, "names an L twice")):
        with pytest.raises(ValueError, match=msg):
            A.ablate(data, out, overrides=sets, **{"seeds": (0, 3), **kw}, progress=False)
    with pytest.raises(ValueError, match="seed is what --seeds varies"):
        A.ablate(data, out, overrides={**sets, "seed": 1}, seeds=(0, 3), progress=False)


def test_ablate_pools_the_orderings_on_the_means_and_counts_the_seeds_they_hold_at():
    import training.ablate as A
    from training.seeds import TABLE1

    def report(jam, sam, off, ade_L):
        t = {"cv": dict.fromkeys(TABLE1, 9.0), "mha-jam": dict.fromkeys(TABLE1, jam),
             "mha-sam": dict.fromkeys(TABLE1, sam), "mha-jam-offroad": {**dict.fromkeys(TABLE1, 1.0),
                                                                      "offroad_rate": off}}
        heads = {L: {"minADE_L": a, "minFDE_L": 2 * a, "missrate_L_2": 0.5}
                 for L, a in zip((1, 16), ade_L, strict=True)}
        t["mha-jam"]["offroad_rate"] = 0.1
        orderings = {f"mha-jam better than mha-sam on {k}": jam < sam for k in A.ORDERING_METRICS}
        orderings["minADE_L falls as L grows"] = ade_L[1] < ade_L[0]
        orderings["off-road loss lowers the off-road rate"] = off < 0.1
        return {"split": "test", "instances": 5, "table1": t, "heads": heads, "orderings": orderings,
                "figures": ["ablation_context.png", "heads.png"]}

    # JAM ahead of SAM by 0.3 at seed 0, behind by 0.1 at seed 1: ahead on the means, at 1 seed of 2;
    # L = 16 below L = 1 at seed 0 only, and on the means; the off-road loss helps at both seeds
    reps = {0: report(1.0, 1.3, 0.05, (2.0, 1.0)), 1: report(1.2, 1.1, 0.08, (1.0, 1.5))}
    p = A._pooled_report(reps, ("mha-jam", "mha-sam", "mha-jam-offroad"), (1, 16))
    o = p["orderings"]
    assert o["mha-jam better than mha-sam on minADE_5"] == {"on_means": True, "holds_at": 1, "n": 2}
    assert o["minADE_L falls as L grows"] == {"on_means": True, "holds_at": 1, "n": 2}
    assert o["off-road loss lowers the off-road rate"] == {"on_means": True, "holds_at": 2, "n": 2}
    assert p["heads"][16]["minADE_L"]["mean"] == pytest.approx(1.25)
    reps[1] = report(1.2, 1.1, 0.2, (1.0, 3.5))  # now behind on the means; the off-road loss fails at seed 1
    o = A._pooled_report(reps, ("mha-jam", "mha-sam", "mha-jam-offroad"), (1, 16))["orderings"]
    assert o["minADE_L falls as L grows"] == {"on_means": False, "holds_at": 1, "n": 2}
    assert o["off-road loss lowers the off-road rate"] == {"on_means": False, "holds_at": 1, "n": 2}
    assert A.verdict(o["minADE_L falls as L grows"]) == "does not hold on the means (1 of 2 seeds)"
    assert A.verdict({"on_means": True, "holds_at": 2, "n": 2}) == "holds at every seed (2 of 2 seeds)"
    assert A.verdict({"on_means": True, "holds_at": 1, "n": 2}) == "holds on the means (1 of 2 seeds)"


def test_visualize_draws_attention_figures(data, tmp_path):
    cfg = {"model": {"hidden": 16, "modes": 6, "backbone": {"widths": [8, 8, 16]}}}
    run = tmp_path / "mha"
    train(data, "mha-jam", _cfg(epochs=1, **cfg), run, progress=False)
    out = tmp_path / "vis"
    assert jam(["visualize", "--run", str(run), "--data", str(data), "--out", str(out), "--count", "2",
                "--max-instances", "40", "--quiet"]) == 0
    summary = json.loads((out / "attention.json").read_text())
    assert len(summary["figures"]) == 2 and all(Path(f).stat().st_size > 0 for f in summary["figures"])
    assert (out / "mean_attention.png").stat().st_size > 0
    total = sum(g["modes"] for g in summary["mean_attention"].values())
    assert total == min(40, summary["instances"]) * 6  # every mode of every instance lands in one group
    for g in summary["mean_attention"].values():
        if g["modes"]:
            assert abs(np.sum(g["map"]) - 1.0) < 1e-4  # a mean of distributions over the cells
    mtp = tmp_path / "mtp"
    train(data, "mtp", _cfg(epochs=1), mtp, progress=False)
    assert jam(["visualize", "--run", str(mtp), "--data", str(data), "--out", str(out), "--quiet"]) == 2


def test_the_paper_preset_gives_mha_jam_the_papers_trunk_and_input():
    from predictor.registry import build_model

    cfg = train_config("paper", "mha-jam")
    assert cfg.raster == {"meters_per_pixel": 0.1}
    model = build_model("mha-jam", cfg.model)
    assert model.config.backbone.kind == "resnet50" and model.config.backbone.resnet_stages == 2
    assert tuple(model.config.input_size) == (224, 224)
    assert train_config("paper", "mtp").model == {"backbone": {"kind": "resnet50"}}  # other families untouched
    # an explicit setting still wins over the preset's
    assert train_config("paper", "mha-jam", model={"input_size": [448, 448]}).model["input_size"] == [448, 448]


def test_drop_agents_clears_the_agents_and_only_them(data):
    from envs.raster import CHANNELS
    from training.dataset import PredictionDataset, drop_agents

    ds = PredictionDataset(data, "test")
    batch = ds.__getitems__(list(range(len(ds))))
    assert bool((batch["neighbour_class"] >= 0).any())  # the fixture has neighbours to drop
    before = {k: v.clone() for k, v in batch.items()}
    out = drop_agents(batch)
    for k, v in batch.items():  # the batch given is untouched
        assert torch.equal(v, before[k]), k
    assert bool((out["neighbour_class"] == -1).all()) and not bool(out["neighbour_mask"].any())
    assert bool((out["neighbour_cell"] == -1).all()) and not bool(out["neighbours"].any())
    agents = [CHANNELS.index("vehicles"), CHANNELS.index("pedestrians")]
    assert bool(batch["raster"][:, agents].any()) and not bool(out["raster"][:, agents].any())
    keep = [i for i in range(len(CHANNELS)) if i not in agents]  # the target, the scene, the signals
    assert torch.equal(out["raster"][:, keep], batch["raster"][:, keep])
    for k in ("history", "future", "distance", "maneuver", "agent_class"):
        assert torch.equal(out[k], batch[k]), k
    with pytest.raises(KeyError, match="neighbour_cell"):
        drop_agents({k: v for k, v in batch.items() if k != "neighbour_cell"})


def test_agent_reliance_probe_changes_only_the_models_that_read_agents(data, tmp_path):
    """MHA-M on the scene map sees no agent, so it scores the same without them; MHA-JAM reads them
    through the social tensor, so it does not; cv reads the target's history only."""
    ar = load_file("scripts/agent_reliance.py")
    cfg = {"model": {"hidden": 16, "modes": 4, "map_layers": "scene", "backbone": {"widths": [8, 8, 16]}}}
    runs = tmp_path / "runs"
    for name in ("mha-m", "mha-jam"):
        train(data, name, _cfg(epochs=1, **cfg), runs / name, progress=False)
    rep = ar.reliance(data, ["cv", str(runs / "mha-m"), str(runs / "mha-jam")], tmp_path / "out", workers=0,
                      progress=False)
    t = rep["table"]
    assert all(v["change"] == 0 for v in t["cv"].values())
    assert all(v["change"] == 0 for v in t["mha-m"].values())
    assert any(abs(v["change"]) > 1e-6 for v in t["mha-jam"].values())
    assert 0 < rep["instances_with_a_neighbour"] <= 1
    md = (tmp_path / "out" / "agent_reliance.md").read_text()
    assert "Unchanged on every metric (the model reads no agent): cv, mha-m" in md
    for sub in ("as_given", "without_agents"):
        assert json.loads((tmp_path / "out" / sub / "table1.json").read_text()).keys() == t.keys()
    assert "went through `drop_agents`" in (tmp_path / "out" / "without_agents" / "table1.md").read_text()
    assert "went through" not in (tmp_path / "out" / "as_given" / "table1.md").read_text()
    # the social tensor only: MHA-M on the scene map still scores the same, MHA-JAM does not
    rep = ar.reliance(data, [str(runs / "mha-m"), str(runs / "mha-jam")], tmp_path / "tracks", workers=0,
                      progress=False, remove="tracks")
    assert rep["removed"] == "tracks" and all(v["change"] == 0 for v in rep["table"]["mha-m"].values())
    assert any(abs(v["change"]) > 1e-6 for v in rep["table"]["mha-jam"].values())
    md = (tmp_path / "tracks" / "without_agents" / "table1.md").read_text()
    assert "`drop_agents(tracks=True, raster=False)`" in md
    with pytest.raises(ValueError, match="--remove must be one of"):
        ar.reliance(data, ["cv"], tmp_path / "bad", remove="boxes", progress=False)


def _agent_probe():
    ap = load_file("scripts/agent_probe.py")
    return ap


def test_agent_probe_features_keep_the_agents_out_of_the_scene(data):
    """Only the agent part reads the agents: drop_agents leaves the history and the scene parts
    unchanged and empties the agent part; the neighbours come nearest first."""
    from training.dataset import PredictionDataset, drop_agents

    ap = _agent_probe()
    batch = PredictionDataset(data, "train", verify=False).__getitems__(list(range(64)))
    f, g = ap.batch_features(batch, 4), ap.batch_features(drop_agents(batch), 4)
    assert f["history"].shape == (64, 5 * 5 + ap.CLASSES) and f["scene"].shape == (64, 6 * ap.POOL ** 2)
    assert np.array_equal(f["history"], g["history"]) and np.array_equal(f["scene"], g["scene"])
    assert f["agents"].any() and not g["agents"].any()
    xy = f["agents"][:, : 4 * 25].reshape(64, 4, 5, 5)[:, :, -1, :2] * ap.STATE_SCALE[:2]
    from predictor.mha_jam import counted_neighbours

    counted = counted_neighbours(batch).sum(1).numpy()
    for b in np.flatnonzero(counted >= 2):
        d = np.hypot(*xy[b, : min(4, counted[b])].T)
        assert np.all(np.diff(d) >= -1e-5), d
    assert not f["agents"][counted == 0].any()


def test_agent_probe_trains_scores_and_reports(data, tmp_path):
    ap = _agent_probe()
    rep = ap.probe(data, tmp_path / "out", modes=(1, 2), seeds=2, epochs=2, hidden=16, neighbours=4, progress=False)
    assert len(rep["runs"]) == 2 * 3 * 2
    gain = rep["summary"]["M2"]["val"]["agents_gain"]["minADE"]
    assert np.isfinite(gain["mean"]) and len(gain["per_seed"]) == 2
    for run in rep["runs"].values():
        assert all(np.isfinite(run[s]["minADE"]) and 0 <= run[s]["missrate_2"] <= 1 for s in ("val", "test"))
        # the kept epoch is the best on val, and val is scored from that epoch's weights
        assert run["val"]["minADE"] == pytest.approx(min(run["val_minADE_per_epoch"]))
        assert run["best_epoch"] == 1 + int(np.argmin(run["val_minADE_per_epoch"]))
    saved = json.loads((tmp_path / "out" / "agent_probe.json").read_text())
    assert saved["summary"] == json.loads(json.dumps(rep["summary"]))
    md = (tmp_path / "out" / "agent_probe.md").read_text()
    assert "| history+scene+agents |" in md and "## M = 2" in md
    with pytest.raises(ValueError, match="--seeds must be an integer >= 1"):
        ap.probe(data, tmp_path / "bad", seeds=0, progress=False)
    with pytest.raises(ValueError, match="--modes must be positive"):
        ap.probe(data, tmp_path / "bad", modes=(0,), progress=False)
    with pytest.raises(ValueError, match="--modes must be positive integers \\(or empty with --ranked\\)"):
        ap.probe(data, tmp_path / "bad", modes=(), progress=False)
    with pytest.raises(ValueError, match="--train-instances 99999 is more than the"):
        ap.probe(data, tmp_path / "bad", train_instances=99999, progress=False)
    assert not (tmp_path / "bad").exists()


def test_agent_probe_ranked_head_scores_the_most_probable_modes(data, tmp_path):
    """``ranked``: MTP's head (trajectories and logits), scored on the k most probable as Table I,
    kept at its best val minADE_5; ``train_instances`` caps the train split only."""
    from training.dataset import PredictionDataset

    ap = _agent_probe()
    rep = ap.probe(data, tmp_path / "out", modes=(), ranked=6, seeds=1, epochs=3, hidden=16, neighbours=4,
                   train_instances=20, progress=False)
    n_train = len(PredictionDataset(data, "train", verify=False))
    assert rep["instances"]["train"] == 20 < n_train and rep["instances"]["val"] > 20
    assert len(rep["runs"]) == 3
    for run in rep["runs"].values():
        for s in ("val", "test", "train"):
            r = run[s]
            # the k most probable of 6: k = 1, 5 (10 is beyond L and left out); more modes never do worse
            assert set(ap._metrics("ranked6", r)) == {"minADE_1", "minADE_5", "minFDE_1", "minFDE_5", "missrate_5_2"}
            assert r["minADE_5"] <= r["minADE_1"] + 1e-9 and r["minFDE_5"] <= r["minFDE_1"] + 1e-9
        assert run["val"]["minADE_5"] == pytest.approx(min(run["val_minADE_per_epoch"]))
    S = rep["summary"]["ranked6"]
    assert S["test"]["agents_gain"]["minADE_5"]["per_seed"] == [pytest.approx(
        rep["runs"]["history+scene|ranked6|seed0"]["test"]["minADE_5"]
        - rep["runs"]["history+scene+agents|ranked6|seed0"]["test"]["minADE_5"])]
    md = (tmp_path / "out" / "agent_probe.md").read_text()
    assert "## MTP's head: 6 modes" in md and "| minADE_1 | minADE_5 | minFDE_1 | minFDE_5 | missrate_5_2 |" in md
    assert "## M = " not in md
    # the ranked scores are the benchmark's: a net whose logits favour the worst mode scores worse at k = 1
    y = torch.zeros(3, 2, 2)
    traj = torch.stack([torch.full((3, 2, 2), float(i)) for i in range(6)], 1)  # mode i is i m off (x and y)

    class Fixed(torch.nn.Module):
        def __init__(self, logits):
            super().__init__()
            self.logits = logits

        def forward(self, x):
            return torch.cat([self.logits.expand(3, -1), traj.reshape(3, -1)], 1)

    good = ap._score(Fixed(torch.tensor([[5.0, 4, 3, 2, 1, 0]])), None, y, np.zeros(3, int), 6, ranked=True)
    bad = ap._score(Fixed(torch.tensor([[0.0, 1, 2, 3, 4, 5]])), None, y, np.zeros(3, int), 6, ranked=True)
    assert good["minADE_1"] == pytest.approx(0.0) and bad["minADE_1"] == pytest.approx(5 * 2 ** 0.5)
    assert good["minADE_5"] == pytest.approx(0.0) and bad["minADE_5"] == pytest.approx(2 ** 0.5)
    with pytest.raises(ValueError, match="--ranked must be 0 \\(off\\) or >= 5"):
        ap.probe(data, tmp_path / "bad", ranked=3, progress=False)


def test_agent_probe_set_encoder_ignores_slot_order_and_empty_slots(data, tmp_path):
    """The agent-set input reads the agents as a set: permuting the slots, or adding an empty
    slot's zeros in place of another empty one, leaves its output unchanged; a present agent
    changes it. The probe runs it as a fourth input with its own gain row."""
    from training.dataset import PredictionDataset

    ap = _agent_probe()
    K = 4
    f = ap.batch_features(PredictionDataset(data, "train", verify=False).__getitems__(list(range(64))), K)
    torch.manual_seed(0)
    net = ap.SetMLP(f["history"].shape[1], K, f["agents"].shape[1], 16, 6).eval()
    T = net.T

    def layout(ag):  # [B, K, T*5 + T + CLASSES] per slot -> the flat part
        return np.concatenate([ag[..., :T * 5].reshape(len(ag), -1), ag[..., T * 5:T * 6].reshape(len(ag), -1),
                               ag[..., T * 6:].reshape(len(ag), -1)], 1)

    per_slot = np.concatenate([f["agents"][:, :K * T * 5].reshape(64, K, T * 5),
                               f["agents"][:, K * T * 5:K * T * 6].reshape(64, K, T),
                               f["agents"][:, K * T * 6:].reshape(64, K, ap.CLASSES)], -1)
    assert np.array_equal(layout(per_slot), f["agents"])
    x = lambda ag: torch.from_numpy(np.concatenate([f["history"], ag], 1))  # noqa: E731
    with torch.no_grad():
        y = net(x(f["agents"]))
        assert torch.allclose(net(x(layout(per_slot[:, ::-1]))), y, atol=1e-5)
        junk = per_slot.copy()
        empty = junk[..., T * 6:].sum(-1) == 0
        junk[..., :T * 5][empty] = 7.0  # states in an empty slot (no class) are not read
        assert torch.allclose(net(x(layout(junk))), y, atol=1e-6)
        with_agent = per_slot.copy()
        b = int(np.flatnonzero(empty[:, 0])[0])
        with_agent[b, 0, T * 6] = 1.0  # a class: the slot now holds an agent
        with_agent[b, 0, :T * 5] = 0.5
        assert not torch.allclose(net(x(layout(with_agent)))[b], y[b])
    rep = ap.probe(data, tmp_path / "out", modes=(1,), seeds=1, epochs=1, hidden=16, neighbours=K, agent_set=True,
                   progress=False)
    assert rep["variants"][-1] == ap.SET_VARIANT and len(rep["runs"]) == 4
    assert "agent_set_gain" in rep["summary"]["M1"]["test"]
    assert "| **agent-set gain** (scene minus scene+agent-set) |" in (tmp_path / "out" / "agent_probe.md").read_text()
    with pytest.raises(ValueError, match="not 5 slots"):
        ap.SetMLP(10, 5, 101, 8, 2)


def test_attention_stats_measure_selectivity_and_agent_mass(data, tmp_path):
    st = load_file("scripts/attention_stats.py")
    occ = torch.zeros(2, 8, dtype=torch.bool)
    occ[0, 3] = occ[0, 5] = True  # the second instance has no agent
    probs = torch.tensor([[0.25, 0.75], [0.5, 0.5]])
    uniform = torch.full((2, 2, 8), 1 / 8)
    s = st.map_stats(uniform, probs, occ)
    assert np.allclose(s["effective_cells"], 8) and np.allclose(s["max_weight"], 1 / 8)
    assert np.allclose(s["agent_mass"], [2 / 8]) and np.allclose(s["agent_share"], [2 / 8])
    peaked = torch.zeros(2, 2, 8)
    peaked[:, 0, 3] = 1.0  # mode 0 on an agent's cell, mode 1 elsewhere
    peaked[:, 1, 0] = 1.0
    s = st.map_stats(peaked, probs, occ)
    assert np.allclose(s["effective_cells"], 1) and np.allclose(s["max_weight"], 1)
    assert np.allclose(s["agent_mass"], [0.25])
    cfg = {"model": {"hidden": 16, "modes": 4, "backbone": {"widths": [8, 8, 16]}}}
    runs = tmp_path / "runs"
    for name in ("mha-jam", "mha-sam", "mtp"):
        train(data, name, _cfg(epochs=1, **(cfg if name != "mtp" else {})), runs / name, progress=False)
    rep = st.stats(data, [str(runs / "mha-jam"), str(runs / "mha-sam")], tmp_path / "out", max_instances=40,
                   batch_size=16, progress=False)
    jam_, sam = rep["runs"][str(runs / "mha-jam")], rep["runs"][str(runs / "mha-sam")]
    assert "attention_agents" not in jam_ and "attention_agents" in sam
    assert rep["instances"] == 32  # the fixture's whole test split, under the cap of 40
    assert jam_["attention"]["maps"] == 32 * 4
    assert 1 <= jam_["attention"]["effective_cells"]["median"] <= 28 * 28
    assert 0 <= jam_["attention"]["agent_mass_mean"] <= 1
    assert "| `mha-sam` | mha-sam | attention_agents |" in (tmp_path / "out" / "attention_stats.md").read_text()
    with pytest.raises(ValueError, match="is not an MHA-JAM run"):
        st.stats(data, [str(runs / "mtp")], tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()


def test_drop_agents_can_empty_one_route_only(data):
    from envs.raster import CHANNELS
    from training.dataset import PredictionDataset, drop_agents

    batch = PredictionDataset(data, "test").__getitems__(list(range(16)))
    agents = [CHANNELS.index("vehicles"), CHANNELS.index("pedestrians")]
    tracks_only = drop_agents(batch, raster=False)
    assert not bool(tracks_only["neighbour_mask"].any()) and torch.equal(tracks_only["raster"], batch["raster"])
    raster_only = drop_agents(batch, tracks=False)
    assert not bool(raster_only["raster"][:, agents].any())
    for k in ("neighbours", "neighbour_mask", "neighbour_class", "neighbour_cell"):
        assert torch.equal(raster_only[k], batch[k]), k
    with pytest.raises(ValueError, match="nothing would be removed"):
        drop_agents(batch, tracks=False, raster=False)
    with pytest.raises(KeyError, match="the batch has no raster"):
        drop_agents({k: v for k, v in batch.items() if k != "raster"}, tracks=False)


@pytest.fixture(scope="module")
def refit_sources(data, tmp_path_factory):
    """Tiny one-epoch MHA-JAM (with and without ``classifier_norm``) and MTP runs (read only by the
    tests that use them)."""
    root = tmp_path_factory.mktemp("refit-src")
    train(data, "mha-jam", _cfg(epochs=1, model={"hidden": 16, "modes": 4, "backbone": {"widths": [8, 8, 16]}}),
          root / "mha-jam", progress=False)
    train(data, "mha-jam", _cfg(epochs=1, model={"hidden": 16, "modes": 4, "backbone": {"widths": [8, 8, 16]},
                                                 "classifier_norm": "batch"}), root / "mha-jam-bn", progress=False)
    train(data, "mtp", _cfg(epochs=1), root / "mtp", progress=False)
    return root


@pytest.fixture
def mha_run(refit_sources):
    return refit_sources / "mha-jam"


@pytest.mark.parametrize("name", ["mha-jam", "mha-jam-bn", "mtp"])
def test_refit_classifier_refits_only_the_mode_classifier(data, refit_sources, tmp_path, name):
    """jam refit-classifier: a new run whose weights equal the source's except the mode classifier's
    (MHA-JAM's two layers; MTP's logit rows of its last layer), whose trajectories are the source's,
    whose kept epoch is the best val minADE_5 of its history, and whose recorded val metrics are what
    jam evaluate measures on val with the written run."""
    from training import refit as R

    src = refit_sources / name
    out = tmp_path / "refit"
    assert jam(["refit-classifier", "--run", str(src), "--data", str(data), "--out", str(out), "--epochs", "3",
                "--workers", "0", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "config.json", "metrics.jsonl", "refit.json"]
    assert not list(tmp_path.glob(".*refit-tmp"))
    a, _ = load_run(src)
    b, ck = load_run(out)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    L = a.config.modes
    kept0 = json.loads((out / "refit.json").read_text())["kept_epoch"] == 0
    for k in sa:
        if kept0:
            assert torch.equal(sa[k], sb[k]), k
        elif name == "mtp" and k in ("fc.2.weight", "fc.2.bias"):  # the logit rows change, the trajectory rows not
            assert not torch.equal(sa[k][:L], sb[k][:L]) and torch.equal(sa[k][L:], sb[k][L:]), k
        else:
            assert torch.equal(sa[k], sb[k]) == (not k.startswith("prob.")), k
    assert ck["state"]["refit"]["epochs"] == 3 and json.loads((out / "config.json").read_text())["refit_classifier"]
    from training.dataset import PredictionDataset, collate

    ds = PredictionDataset(data, "val", verify=False)
    batch = collate([ds[i] for i in range(8)])
    with torch.no_grad():
        oa, ob = a(batch, classifier_input=True), b(batch)
    assert torch.equal(oa["traj"], ob["traj"])  # the modes are the same, only their ranking may change
    assert torch.allclose(a.mode_classifier()(oa["classifier_input"]), oa["logits"], atol=1e-6)  # what it reads
    hist = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    summary = json.loads((out / "refit.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2, 3]
    # the trained head is epoch 0's candidate: the kept epoch is the best of it and the refit's epochs
    cands = [(summary["val_before"]["minADE_5"], 0)] + [(h["minADE_5"], h["epoch"]) for h in hist]
    assert summary["kept_epoch"] == min(cands)[1]
    if summary["kept_epoch"] == 0:
        assert summary["val_after"] == summary["val_before"]
    rep = evaluate(data, [str(out)], tmp_path / "ev", split="val", workers=0, progress=False)
    (got,) = rep["curves"].values()
    assert abs(got["minADE_5"] - summary["val_after"]["minADE_5"]) < 1e-5
    assert abs(got["minADE_1"] - summary["val_after"]["minADE_1"]) < 1e-5

    # bad inputs name what is at fault, and nothing is written
    with pytest.raises(ValueError, match="not an empty folder"):
        R.refit_classifier(src, data, out, epochs=1, workers=0, progress=False)
    with pytest.raises(ValueError, match="is the source run"):
        R.refit_classifier(src, data, src, epochs=1, workers=0, progress=False)
    for kw, what in (({"epochs": 0}, "--epochs"), ({"lr": -1.0}, "--lr"), ({"batch_size": 0}, "--batch-size")):
        with pytest.raises(ValueError, match=what):
            R.refit_classifier(src, data, tmp_path / "bad", workers=0, progress=False, **kw)
    if name == "mtp":
        mp = tmp_path / "multipath"
        train(data, "multipath", _cfg(epochs=1), mp, progress=False)
        with pytest.raises(ValueError, match="'multipath' run; only MHA-JAM"):
            R.refit_classifier(mp, data, tmp_path / "bad", epochs=1, workers=0, progress=False)
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("name", ["mha-jam", "mtp"])
def test_refit_classifier_target_chooses_the_mode_the_classifier_learns(data, refit_sources, tmp_path, name):
    """--target: the classifier's targets are the mode of least NLL, average or final displacement
    (each checked against a direct computation from the model's outputs), the refit run records
    which, and a target the model cannot have or that does not exist is refused before any pass."""
    from training import refit as R
    from training.dataset import PredictionDataset, collate

    src = refit_sources / name
    model, _ = load_run(src)
    ds = PredictionDataset(data, "val", verify=False)
    batch = collate([ds[i] for i in range(16)])
    with torch.no_grad():
        out = model(batch)
    d = (out["traj"] - batch["future"][:, None]).norm(dim=-1)  # [B, L, F]
    assert torch.equal(R.mode_targets(model, out, batch, "ade"), d.mean(-1).argmin(1))
    assert torch.equal(R.mode_targets(model, out, batch, "fde"), d[..., -1].argmin(1))
    assert torch.equal(R.mode_targets(model, out, batch, "run"), model.classifier_targets(out, batch))
    if name == "mha-jam":
        from predictor.losses import bivariate_nll

        nll = bivariate_nll(out["gauss"], batch["future"][:, None]).sum(-1)
        assert torch.equal(R.mode_targets(model, out, batch, "nll"), nll.argmin(1))
    else:
        with pytest.raises(ValueError, match="--target nll needs a model with Gaussian outputs"):
            R.refit_classifier(src, data, tmp_path / "bad", epochs=1, workers=0, progress=False, target="nll")
    with pytest.raises(ValueError, match="--target must be one of run, nll, ade, fde"):
        R.refit_classifier(src, data, tmp_path / "bad", epochs=1, workers=0, progress=False, target="minade")
    assert not (tmp_path / "bad").exists()
    out_dir = tmp_path / "refit-fde"
    assert jam(["refit-classifier", "--run", str(src), "--data", str(data), "--out", str(out_dir), "--epochs", "1",
                "--workers", "0", "--quiet", "--target", "fde"]) == 0
    assert json.loads((out_dir / "refit.json").read_text())["target"] == "fde"
    assert json.loads((out_dir / "config.json").read_text())["refit_classifier"]["target"] == "fde"


def test_refit_classifier_leaves_no_partial_run(data, mha_run, tmp_path, monkeypatch):
    from training import refit as R

    src = mha_run
    out = tmp_path / "refit"
    out.mkdir()  # an empty folder may be the target

    def broken(ck, path):
        path.write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(R, "save_checkpoint", broken)
    with pytest.raises(OSError, match="disk full"):
        R.refit_classifier(src, data, out, epochs=1, workers=0, progress=False)
    assert out.is_dir() and not any(out.iterdir())
    assert not list(tmp_path.glob(".*refit-tmp"))


def test_refit_classifier_keeps_the_trained_head_when_no_epoch_beats_it(data, mha_run, tmp_path, monkeypatch):
    from training import refit as R

    real, calls = R._val_metrics, []

    def trained_head_best(*a):
        calls.append(1)
        m = real(*a)
        return m | {"minADE_5": 0.0 if len(calls) == 1 else 1.0}  # the first call scores the trained head

    monkeypatch.setattr(R, "_val_metrics", trained_head_best)
    out = tmp_path / "refit"
    summary = R.refit_classifier(mha_run, data, out, epochs=2, workers=0, progress=False)
    assert summary["kept_epoch"] == 0 and summary["val_after"] == summary["val_before"] and len(calls) == 3
    a, _ = load_run(mha_run)
    b, _ = load_run(out)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_classifier_units_probe_counts_dead_units_per_variant(data, tmp_path):
    """scripts/classifier_units.py: a record at step 0 and at the last step for each variant, dead
    units within the classifier's width, the variants built as documented, bad input named."""
    import math

    cu = load_file("scripts/classifier_units.py")
    out = tmp_path / "units.json"
    assert cu.main(["--data", str(data), "--out", str(out), "--steps", "2", "--val-every", "4", "--workers", "0"]) == 0
    res = json.loads(out.read_text())
    assert list(res["runs"]) == list(cu.VARIANTS) and res["val_instances"] == 8
    for v, recs in res["runs"].items():
        assert [r["step"] for r in recs] == [0, 2], v
        assert all(0 <= r["dead"] <= 256 and math.isfinite(r["val_cl"]) for r in recs), v
    # the same start for the paper's head: step 0 is the initialisation, which the variants share (and
    # the batch norm's initial running statistics, read in evaluation mode, are the identity)
    for v in ("first-layer-lr", "leaky", "batch"):
        a, b = res["runs"]["paper"][0], res["runs"][v][0]
        assert a["dead"] == b["dead"] and a["val_cl"] == pytest.approx(b["val_cl"], rel=1e-4), v
    model, opt, _ = cu.build("first-layer-lr", 0)
    assert [g["scale"] for g in opt.param_groups] == [1.0, cu.FIRST_LAYER_LR]
    assert {id(p) for p in opt.param_groups[1]["params"]} == {id(p) for p in model.prob[0].parameters()}
    assert cu.build("batch", 0)[0].config.classifier_norm == "batch"
    with pytest.raises(SystemExit, match="unknown variant 'relu6'"):
        cu.main(["--data", str(data), "--out", str(out), "--variants", "paper,relu6"])
