"""The reporting scripts under scripts/."""

import json
import statistics
from pathlib import Path

import numpy as np
import pytest
from helpers import load_file


def _script(name: str):
    return load_file(f"scripts/{name}.py")


def _row(x: float) -> dict[str, float]:
    return {"minADE_1": x, "minADE_5": x, "minADE_10": x, "missrate_5_2": x / 10, "offroad_rate": x / 10}


def test_ablation_seeds_pools_seeds_split_over_reports(tmp_path):
    s = _script("ablation_seeds")
    a = tmp_path / "ablation.json"  # jam ablate's report: rows under "table1"
    a.write_text(json.dumps({"table1": {"cv": _row(6.0), "mha-jam": _row(1.0), "mha-m": _row(2.0)}}))
    b1, b2 = tmp_path / "b1.json", tmp_path / "b2.json"  # seed 1, evaluated in two passes, cv in both
    b1.write_text(json.dumps({"cv": _row(6.0), "mha-jam": _row(2.0)}))
    b2.write_text(json.dumps({"cv": _row(6.0), "mha-m": _row(0.5)}))
    p = s.pool(s.load([f"0={a}", f"1={b1}", f"1={b2}"]), ["mha-jam", "mha-m"])
    assert p["models"]["mha-jam"]["minADE_5"]["per_seed"] == {"0": 1.0, "1": 2.0}
    assert p["models"]["mha-jam"]["minADE_5"]["mean"] == pytest.approx(1.5)
    assert p["models"]["mha-jam"]["minADE_5"]["sd"] == pytest.approx(2 ** -0.5)
    assert p["models"]["mha-m"]["minADE_5"]["mean"] == pytest.approx(1.25)
    assert p["ranking"]["minADE_5"] == ["mha-m", "mha-jam"]  # by mean, not the order given
    assert "| mha-jam | 2 |" in s.markdown(p)
    # head to head on the five metrics these rows have: means 1.5 against 1.25 on each
    h = p["head_to_head"]["against"]["mha-m"]
    assert h["metrics"] == ["minADE_1", "minADE_5", "minADE_10", "missrate_5_2", "offroad_rate"]
    assert h["wins"] == 0 and len(h["not"]) == 5 and h["wins_per_seed"] == {"0": 5, "1": 0}
    assert "| mha-m | 0 of 5 (not minADE_1" in s.markdown(p)
    assert "Ranked by mean, best first" in s.markdown(p)  # the same seeds for both
    # a third seed for mha-jam only: its mean is over other seeds than mha-m's, and the ranking says so
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"mha-jam": _row(0.1)}))
    p = s.pool(s.load([f"0={a}", f"1={b1}", f"1={b2}", f"2={c}"]), ["mha-jam", "mha-m"])
    assert p["models"]["mha-jam"]["minADE_5"]["per_seed"] == {"0": 1.0, "1": 2.0, "2": 0.1}
    assert p["head_to_head"]["against"]["mha-m"]["seeds"] == [0, 1]  # paired over the shared seeds only
    assert "Ranked by mean (each over its own seeds, which differ: see the seeds column)" in s.markdown(p)


def test_ablation_seeds_head_to_head_counts_every_table1_metric():
    s = _script("ablation_seeds")
    full = dict.fromkeys(s.TABLE1, 1.0)
    seeds = {0: {"a": full, "b": full | {"minFDE_5": 0.5}}, 1: {"a": full | {"offroad_rate": 0.5}, "b": full}}
    h = s.head_to_head(seeds, ["a", "b"])["against"]["b"]
    assert h["metrics"] == list(s.TABLE1) and h["seeds"] == [0, 1]
    assert h["wins"] == 1 and h["wins_per_seed"] == {"0": 0, "1": 1}  # ties are not wins
    assert "minFDE_5" in h["not"] and "offroad_rate" not in h["not"]


def test_ablation_seeds_paired_differences_cancel_the_common_seed_noise():
    s = _script("ablation_seeds")
    # a is 0.1 below b at two seeds, 0.05 above at the third, while both move by up to 1.0 between
    # seeds: the means' sds (0.5) overlap, the paired differences do not move with the seed
    seeds = {k: {"a": _row(x), "b": _row(x + 0.1)} for k, x in enumerate((1.0, 2.0, 1.5))}
    seeds[2]["b"] = _row(1.5 - 0.05)  # except at seed 2, where a is 0.05 above
    p = s.pool(seeds, ["a", "b"])
    d = p["head_to_head"]["against"]["b"]["paired"]["minADE_5"]
    assert d["mean"] == pytest.approx((-0.1 - 0.1 + 0.05) / 3)
    assert d["sd"] == pytest.approx(statistics.stdev([-0.1, -0.1, 0.05]))
    assert (d["lower_at"], d["n"]) == (2, 3)
    assert p["models"]["a"]["minADE_5"]["sd"] == pytest.approx(0.5)  # the means spread six times as much
    md = s.markdown(p)
    assert "| a minus | minADE_1 | minADE_5 |" in md
    assert "| b | -0.050 (0.087); 2 of 3 | -0.050 (0.087); 2 of 3 |" in md
    # a third model, a tie at one seed: each other model gets its own row, and a tie is not lower
    for k in seeds:
        seeds[k]["c"] = _row(seeds[k]["a"]["minADE_5"] - 0.2 * k)
    p = s.pool(seeds, ["a", "b", "c"])
    d = p["head_to_head"]["against"]["c"]["paired"]["minADE_5"]
    assert d["mean"] == pytest.approx(0.2) and (d["lower_at"], d["n"]) == (0, 3)
    assert p["head_to_head"]["against"]["b"]["paired"]["minADE_5"]["lower_at"] == 2
    md = s.markdown(p)
    assert "| c | +0.200 (0.200); 0 of 3 |" in md and "| b | -0.050 (0.087); 2 of 3 |" in md


def test_ablation_seeds_errors_name_the_input(tmp_path):
    s = _script("ablation_seeds")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"mha-jam": _row(1.0)}))
    b.write_text(json.dumps({"mha-jam": _row(1.5)}))
    with pytest.raises(SystemExit, match="two different 'mha-jam' rows"):
        s.load([f"0={a}", f"0={b}"])
    with pytest.raises(SystemExit, match="is not SEED=REPORT.json"):
        s.load([str(a)])
    with pytest.raises(SystemExit, match="cannot read"):
        s.load([f"0={tmp_path / 'missing.json'}"])
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"mha-jam": {"minADE_1": 1.0}}))
    with pytest.raises(SystemExit, match="row 'mha-jam' has no minADE_5"):
        s.load([f"0={c}"])
    with pytest.raises(SystemExit, match="'mha-jam' is in 1 seed"):
        s.pool(s.load([f"0={a}"]), ["mha-jam"])
    # each in two seeds, but only one of them shared: no paired difference to take
    with pytest.raises(SystemExit, match="'a' and 'b' share 1 seed"):
        s.pool({0: {"a": _row(1.0)}, 1: {"a": _row(1.0), "b": _row(1.0)}, 2: {"b": _row(1.0)}}, ["a", "b"])


def _pooled(tmp_path, name: str, seeds: dict[int, dict[str, float]]) -> Path:
    """A seeds.json of ablation_seeds from per-seed reports {seed: {variant: x}}."""
    s = _script("ablation_seeds")
    specs = []
    for seed, rows in seeds.items():
        f = tmp_path / f"{name}-{seed}.json"
        f.write_text(json.dumps({m: _row(x) for m, x in rows.items()}))
        specs.append(f"{seed}={f}")
    out = tmp_path / f"{name}.json"
    out.write_text(json.dumps(s.pool(s.load(specs), list(next(iter(seeds.values()))))))
    return out


def test_ablation_budgets_sets_budgets_side_by_side(tmp_path):
    b = _script("ablation_budgets")
    short = _pooled(tmp_path, "short", {0: {"mha-jam": 2.0, "mha-m": 1.0}, 1: {"mha-jam": 2.2, "mha-m": 1.2}})
    long_ = _pooled(tmp_path, "long", {0: {"mha-jam": 0.8, "mha-m": 0.9}, 1: {"mha-jam": 0.9, "mha-m": 1.0}})
    budgets = b.load([f"2012={long_}", f"800={short}"])
    assert list(budgets) == [800, 2012]  # ordered by steps, not as given
    md = b.markdown(budgets)
    assert "| mha-jam | 2.100 (0.141) | **0.850 (0.071)** |" in md  # the best mean of each budget in bold
    assert "| mha-m | **1.100 (0.141)** | 0.950 (0.071) |" in md
    assert "- ranked at 800 steps: mha-m, mha-jam" in md and "- ranked at 2012 steps: mha-jam, mha-m" in md
    img = b.figure(budgets)
    assert img.dtype.name == "uint8" and img.shape[2] == 3 and img.shape[1] == 5 * 300  # one panel a metric


def test_ablation_budgets_errors_name_the_input(tmp_path):
    b = _script("ablation_budgets")
    a = _pooled(tmp_path, "a", {0: {"mha-jam": 1.0, "mha-m": 1.0}, 1: {"mha-jam": 1.0, "mha-m": 1.0}})
    with pytest.raises(SystemExit, match="is not STEPS=SEEDS.json"):
        b.load([str(a)])
    with pytest.raises(SystemExit, match="is not STEPS=SEEDS.json"):
        b.load([f"0={a}"])
    with pytest.raises(SystemExit, match="budget 800 is given twice"):
        b.load([f"800={a}", f"800={a}"])
    with pytest.raises(SystemExit, match="cannot read"):
        b.load([f"800={tmp_path / 'missing.json'}"])
    raw = tmp_path / "raw.json"
    raw.write_text(json.dumps({"mha-jam": _row(1.0)}))  # a table1.json, not a pooled report
    with pytest.raises(SystemExit, match="is not a report of scripts/ablation_seeds.py"):
        b.load([f"800={raw}"])
    other = json.loads(a.read_text())
    del other["models"]["mha-m"]
    c = tmp_path / "c.json"
    c.write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="budget 2012 has models mha-jam; budget 800 has mha-jam, mha-m"):
        b.load([f"800={a}", f"2012={c}"])


def test_ablation_budgets_compares_the_variants_asked_for(tmp_path):
    """A longer budget trained for two of three variants sets beside the full sweep with --models; a
    variant a budget lacks is named, never dropped."""
    b = _script("ablation_budgets")
    sweep = _pooled(tmp_path, "sweep", {0: {"mha-jam": 2.0, "mha-m": 1.0, "mha-sam": 0.5},
                                        1: {"mha-jam": 2.2, "mha-m": 1.2, "mha-sam": 0.7}})
    pair = _pooled(tmp_path, "pair", {0: {"mha-jam": 0.8, "mha-m": 0.9}, 1: {"mha-jam": 0.9, "mha-m": 1.0}})
    with pytest.raises(SystemExit, match="budget 4024 has models mha-jam, mha-m; budget 2012 has"):
        b.load([f"2012={sweep}", f"4024={pair}"])
    budgets = b.load([f"2012={sweep}", f"4024={pair}"], ["mha-jam", "mha-m"])
    md = b.markdown(budgets)
    assert "mha-sam" not in md  # the best at 2012 steps among the two asked for is mha-m, not mha-sam
    assert "| mha-m | **1.100 (0.141)** | 0.950 (0.071) |" in md
    assert "- ranked at 2012 steps: mha-m, mha-jam" in md
    assert b.figure(budgets).shape[1] == 5 * 300
    with pytest.raises(SystemExit, match=r"budget 4024\) has no variant mha-sam; it has mha-jam, mha-m"):
        b.load([f"2012={sweep}", f"4024={pair}"], ["mha-jam", "mha-sam"])


@pytest.mark.parametrize("from_zero", [True, False])
def test_line_panels_fits_the_y_axis_when_asked(from_zero):
    """Two points 5% apart: from 0 they sit a few pixels apart, on a fitted axis most of the panel."""
    from training.plots import PALETTE, line_panels

    img = line_panels([("m", "m@{}")], {"a": {"m@1": 10.0, "m@2": 10.5}}, [1, 2], panel_size=(300, 300),
                      from_zero=from_zero)
    rows = np.nonzero((img == PALETTE[0]).all(-1)[:300].any(1))[0]
    spread = rows.max() - rows.min()
    assert (spread < 30) if from_zero else (spread > 100)


@pytest.mark.parametrize("from_zero", [True, False])
def test_curve_panels_fits_the_y_axis_when_asked(from_zero):
    """As line_panels: a curve from 10 to 10.5 spans a few pixels from 0, most of the panel fitted."""
    from training.plots import PALETTE, curve_panels

    img = curve_panels(["m"], {"a": [([1.0, 2.0], [[10.0, 10.5]])]}, panel_size=(300, 300), from_zero=from_zero)
    rows = np.nonzero((img == PALETTE[0]).all(-1)[:300].any(1))[0]
    spread = rows.max() - rows.min()
    assert (spread < 30) if from_zero else (spread > 100)


def _log(path: Path, values: list[float]) -> Path:
    path.write_text("".join(json.dumps({"epoch": i + 1, "minADE_5": v, "minADE_1": 2 * v}) + "\n"
                            for i, v in enumerate(values)))
    return path


def test_val_curves_draws_each_name_in_one_colour(tmp_path):
    """Two seeds of one name share its colour, a second name gets the next; a run folder reads its
    metrics.jsonl; one panel per metric; the PNG is written."""
    from training.plots import PALETTE

    v = _script("val_curves")
    run = tmp_path / "run"
    run.mkdir()
    _log(run / "metrics.jsonl", [10.0, 9.5, 9.0])
    a1, b = _log(tmp_path / "a1.jsonl", [9.8, 9.4, 9.2]), _log(tmp_path / "b.jsonl", [9.5, 9.5, 9.5])
    runs = v.parse([f"a={run},{a1}", f"b={b}"])
    assert [len(p) for p in runs.values()] == [2, 1]
    img = v.figure(runs, ["minADE_5", "minADE_1"])
    assert img.shape[1] == 2 * 460
    plot = img[:320]
    a_px = (plot == PALETTE[0]).all(-1).sum()
    b_px = (plot == PALETTE[1]).all(-1).sum()
    assert a_px > 1.3 * b_px > 0  # two curves of a per panel, one of b
    assert not (plot == PALETTE[2]).all(-1).any()  # a's second seed is not a colour of its own
    # fitted y axes: a's minADE_5 curve (10 -> 9) spans most of the panel's 250-pixel plot height,
    # not the tenth of it an axis from 0 would give
    rows = np.nonzero((plot[:, :460] == PALETTE[0]).all(-1).any(1))[0]
    assert rows.max() - rows.min() > 120
    out = tmp_path / "curves.png"
    v.main([str(out), f"a={run}", "--metrics", "minADE_5"])
    assert out.stat().st_size > 0 and not list(tmp_path.glob(".curves.*"))  # no temporary left


def test_val_curves_draws_around_non_finite_values(tmp_path):
    """A NaN or infinite epoch (a diverged validation) is kept as read and left out of the line."""
    v = _script("val_curves")
    log = tmp_path / "a.jsonl"
    log.write_text("".join(json.dumps({"epoch": i + 1, "minADE_5": x}) + "\n"
                           for i, x in enumerate([2.0, float("nan"), float("inf"), 1.0])))
    epochs, (ys,) = v.read_log(log, ["minADE_5"])
    assert epochs == [1.0, 2.0, 3.0, 4.0] and ys[0] == 2.0 and ys[1] != ys[1] and ys[2] == float("inf")
    img = v.figure({"a": [log]}, ["minADE_5"])
    assert img.shape[1] == 460


def test_val_curves_errors_name_the_input(tmp_path):
    v = _script("val_curves")
    log = _log(tmp_path / "a.jsonl", [1.0, 2.0])
    for spec, msg in (("a", "is not NAME=RUN"), ("=x", "is not NAME=RUN"), ("a=", "is not NAME=RUN")):
        with pytest.raises(SystemExit, match=msg):
            v.parse([spec])
    with pytest.raises(SystemExit, match="'a' is given twice"):
        v.parse([f"a={log}", f"a={log}"])
    with pytest.raises(SystemExit, match="cannot read .*missing"):
        v.read_log(tmp_path / "missing.jsonl", ["minADE_5"])
    with pytest.raises(SystemExit, match=r"a.jsonl line 1 has no number for minFDE_5"):
        v.read_log(log, ["minADE_5", "minFDE_5"])
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"epoch": 1, "minADE_5": 1.0}\n{"epoch": 2, \n')
    with pytest.raises(SystemExit, match="bad.jsonl line 2 is not JSON"):
        v.read_log(bad, ["minADE_5"])
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n")
    with pytest.raises(SystemExit, match="holds no epoch"):
        v.read_log(empty, ["minADE_5"])
    for text, msg in (("[1, 2]\n", "line 1 is not a JSON object"),
                      ('{"epoch": true, "minADE_5": 1.0}\n', "line 1 has no number for epoch"),
                      ('{"epoch": 1, "minADE_5": 1' + "0" * 400 + "}\n", "line 1 has no number for minADE_5")):
        bad.write_text(text)
        with pytest.raises(SystemExit, match=msg):
            v.read_log(bad, ["minADE_5"])
    bad.write_bytes(b"\xff\xfe{")
    with pytest.raises(SystemExit, match="bad.jsonl is not text"):
        v.read_log(bad, ["minADE_5"])
    with pytest.raises(SystemExit, match="it names no run"):
        v.parse(["a=,"])
    out = tmp_path / "x.png"
    with pytest.raises(SystemExit, match="names no metric"):
        v.main([str(out), f"a={log}", "--metrics", ","])
    with pytest.raises(SystemExit, match="must end in .png"):
        v.main([str(tmp_path / "x.jpg"), f"a={log}"])
    with pytest.raises(SystemExit, match="bad.jsonl is not text"):  # a bad log: no picture, no temporary
        v.main([str(out), f"a={log}", f"b={bad}"])
    assert not list(tmp_path.glob("*x.*"))


def test_interaction_probe_sets_each_future_against_the_target_alone():
    """The untouched copy of the world replays the ground truth (probe() raises otherwise); alone, the
    target keeps the world to itself: nobody else is active and nobody arrives."""
    from envs.world import World
    from training.datagen import preset_config

    ip = _script("interaction_probe")
    rep = ip.probe("small", "test", episodes=2, progress=False)
    assert rep["all"]["instances"] > 0 and rep["replay_max_fde_m"] < 1e-3
    above = [rep["all"]["fraction_fde_above_m"][str(t)] for t in ip.THRESHOLDS_M]
    assert all(0 <= a <= 1 for a in above) and above == sorted(above, reverse=True)
    assert sum(s["instances"] for s in rep["by_maneuver"].values()) == rep["all"]["instances"]
    assert "| all |" in ip.markdown(rep)
    cfg = preset_config("small")
    w = World(cfg.world.replace(layout=ip.layout_pools(cfg)[0][0]), seed=3)
    w.step(200)
    busy = np.flatnonzero(w.active[: w.V])
    assert len(busy) >= 2 and int(w.active.sum()) > 1
    slot = int(busy[0])
    ip._alone(w, slot)
    for _ in range(40):
        assert np.flatnonzero(w.active).tolist() in ([slot], [])
        w.step(5)
    with pytest.raises(ValueError, match="--episodes must be >= 1"):
        ip.probe("small", "test", episodes=0, progress=False)
