import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from predictor.registry import build_model
from training.cli import main as jam
from training.datagen import generate, preset_config
from training.evaluate import KS, TABLE1_METRICS, evaluate
from training.train import CheckpointError, load_checkpoint, load_run, train, train_config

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
    train(data, "mtp", _cfg(), tmp_path / "cut", resume=True, progress=False)
    ck_cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    _same_state(ck_full["model_state"], ck_cut["model_state"])
    assert ck_full["state"]["history"][-1]["minADE_5"] == ck_cut["state"]["history"][-1]["minADE_5"]
    assert ck_full["optimizer_state"]["state"][0]["step"] == ck_cut["optimizer_state"]["state"][0]["step"]

    # the run's model loads and predicts
    model, ck = load_run(tmp_path / "cut")
    assert ck["model_name"] == "mtp" and not model.training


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
    # another dataset (here: a copy elsewhere) is refused: best/early-stopping state would be meaningless
    import shutil

    shutil.copytree(data, tmp_path / "copy")
    with pytest.raises(CheckpointError, match="root"):
        train(tmp_path / "copy", "mtp", _cfg(epochs=2), tmp_path / "r", resume=True, progress=False)
    # extending the epoch budget is allowed; the schedule keeps the horizon the run started with
    s = train(data, "mtp", _cfg(epochs=2), tmp_path / "r", resume=True, progress=False)
    assert s["epochs"] == 2
    ck = load_checkpoint(tmp_path / "r" / "last.pt")
    assert ck["state"]["schedule_epochs"] == 1
    lines = (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]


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


def test_bf16_autocast_trains(data, tmp_path):
    s = train(data, "covernet", _cfg(epochs=1, bf16=True), tmp_path / "bf16", progress=False)
    assert np.isfinite(s["minADE_5"])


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
    with pytest.raises(ValueError, match="no run folder"):
        evaluate(data, ["cv", "nope"], out, runs=runs, workers=0, progress=False)


def test_cli_train_and_evaluate(data, tmp_path, capsys):
    run = tmp_path / "cov"
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()] + ["--set=epochs=1"]
    assert jam(["train", "--data", str(data), "--model", "covernet", "--out", str(run), "--quiet", *sets]) == 0
    assert jam(["evaluate", "--data", str(data), "--models", f"cv,{run}", "--out", str(tmp_path / "res"),
                "--workers", "0", "--quiet"]) == 0
    assert "covernet" in capsys.readouterr().out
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
