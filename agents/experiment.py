"""The RL experiment: does the predictor feature lower collisions at equal environment frames?

Three arms at the same evaluation seeds: the rule-based ego (the scripted driver model in the ego
seat), PPO without the feature and PPO with it, each PPO arm over several training seeds at the
same frame budget. :func:`run_experiment` trains what is missing (a half-done run resumes, a
finished one is kept), evaluates every run (an evaluation is kept beside its checkpoint and reused
while the checkpoint is unchanged: :func:`evaluate_run`), and writes ``rl.md``, ``rl.json`` and
``rl_curves.png`` (learning curves: success and collision rate against frames).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from training.datagen import _atomic_write_bytes

from .rl import RULE_BASED, RLConfig, evaluate, load_rl_checkpoint, rate_difference, summarize, timed_out, train

__all__ = ["evaluate_arm", "evaluate_run", "run_dir", "run_experiment"]

ARMS = ("rule-based", "ppo", "ppo+feature")


def run_dir(out: Path, arm: str, seed: int) -> Path:
    """The folder of one training seed of a PPO arm: ``OUT/ppo-s0``, ``OUT/ppo-feature-s0``."""
    return Path(out) / f"{arm.replace('+', '-')}-s{seed}"


def _train_run(cfg: RLConfig, run: Path, progress: bool) -> None:
    if (run / "last.pt").exists():
        ck = load_rl_checkpoint(run)
        if int(ck["frames"]) >= cfg.iterations * cfg.frames_per_batch:
            return
        train(cfg, run, resume=True, progress=progress)
    else:
        train(cfg, run, progress=progress)


def evaluate_run(run: str | Path, episodes: int, progress: bool = True) -> dict[str, Any]:
    """:func:`agents.rl.evaluate` of an RL run, kept beside its checkpoint in
    ``evaluation-{episodes}.json`` with the checkpoint's SHA-256: a later call (a resumed experiment,
    or seeds evaluated in parallel processes before :func:`run_experiment` gathers them) reuses it
    while ``last.pt`` is unchanged, and evaluates again once the run has trained further. The key is
    the checkpoint alone: delete the evaluation files after changing the env's code."""
    run = Path(run)
    digest = hashlib.sha256((run / "last.pt").read_bytes()).hexdigest()
    path = run / f"evaluation-{episodes}.json"
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("checkpoint_sha256") == digest and cached.get("episodes") == episodes:
            return cached["evaluation"]
    ev = evaluate(run, episodes, progress=progress)
    cache = {"checkpoint_sha256": digest, "episodes": episodes, "evaluation": ev}
    _atomic_write_bytes(path, json.dumps(cache).encode())
    return ev


def evaluate_arm(out: Path, arm: str, seeds: tuple[int, ...], episodes: int, *, task: str | None = None,
                 progress: bool = True) -> tuple[dict[str, Any], list[dict]]:
    """Every seed's run of ``arm`` evaluated (:func:`evaluate_run`) and pooled: the summary (with a
    ``per_seed`` list of the seeds' own summaries) and the pooled per-episode rows."""
    rows, per_seed = [], []
    for seed in seeds:
        ev = evaluate_run(run_dir(out, arm, seed), episodes, progress=progress)
        per_seed.append({k: v for k, v in ev.items() if k != "per_episode"})
        rows += ev["per_episode"]
    pooled = summarize(rows, policy=arm, **({"task": task} if task is not None else {}))
    return {**{k: v for k, v in pooled.items() if k != "per_episode"}, "per_seed": per_seed}, rows


def _difference(a: list[dict], b: list[dict], key: str) -> dict[str, Any]:
    """The rate of ``key`` in rows ``a`` minus that in rows ``b``, with its 95% Newcombe interval."""
    ca, cb = sum(r[key] for r in a), sum(r[key] for r in b)
    d, lo, hi = rate_difference(ca, len(a), cb, len(b))
    return {"difference": d, "ci95": [lo, hi], "episodes": [len(a), len(b)], "rates": [ca / len(a), cb / len(b)]}


def _metrics(run: Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` (one per training iteration)."""
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]


def _curve(run: Path, window: int = 5) -> dict[str, list[float]]:
    rows = _metrics(run)
    frames = [r["frames"] for r in rows]
    out = {"frames": frames}
    for k in ("arrived", "collided"):
        v = np.array([r.get(k, np.nan) for r in rows], float)
        sm = [float(np.nanmean(v[max(0, i - window + 1): i + 1])) if np.isfinite(v[max(0, i - window + 1): i + 1]).any()
              else float("nan") for i in range(len(v))]
        out[k] = sm
    return out


def plateau(out: Path, arm: str, seeds: tuple[int, ...], frac: float = 0.25) -> dict[str, Any]:
    """Has the arm stopped improving? The training episodes' mean return, success and collision rates
    over the last ``frac`` of each run's iterations against the ``frac`` before, pooled over seeds
    (each iteration weighted by its episodes), with a 95% interval on each change (normal
    approximation over iterations: the weighted variance of the iterations' means over the effective
    number of iterations, per window). ``improving`` is True where the return's interval lies above
    zero: the arm had not stopped improving."""
    keys = ("episode_return", "arrived", "collided")
    last, prev = [], []
    for seed in seeds:
        rows = [r for r in _metrics(run_dir(out, arm, seed)) if r.get("episodes")]
        w = max(1, int(round(len(rows) * frac)))
        last += rows[len(rows) - w:]
        prev += rows[max(0, len(rows) - 2 * w): len(rows) - w]

    def stats(rows: list[dict]) -> tuple[dict[str, float], dict[str, float]]:
        w = np.array([r["episodes"] for r in rows], float)
        if not w.sum():
            return {k: float("nan") for k in keys}, {k: float("nan") for k in keys}
        n_eff = w.sum() ** 2 / (w ** 2).sum()
        mean, var = {}, {}
        for k in keys:
            x = np.array([r[k] for r in rows], float)
            mean[k] = float((w * x).sum() / w.sum())
            var[k] = float((w * (x - mean[k]) ** 2).sum() / w.sum() / max(n_eff - 1.0, 1.0))
        return mean, var

    (a, va), (b, vb) = stats(last), stats(prev)
    change = {k: a[k] - b[k] for k in keys}
    half = {k: 1.959964 * float(np.sqrt(va[k] + vb[k])) for k in keys}
    ci = {k: [change[k] - half[k], change[k] + half[k]] for k in keys}
    return {"fraction": frac, "last": a, "before": b, "change": change, "change_ci95": ci,
            "improving": bool(ci["episode_return"][0] > 0)}


def run_experiment(out: str | Path, *, predictor: str, frames: int, seeds: tuple[int, ...] = (0, 1, 2),
                   episodes: int = 100, task: str = "unprotected-left", overrides: dict | None = None,
                   results: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Train and evaluate the arms; ``out`` holds the runs, ``results`` (default ``out``) the report."""
    out = Path(out)
    results = Path(results) if results is not None else out
    base = RLConfig.from_dict({**(overrides or {}), "task": task, "frames": frames})
    arms: dict[str, Any] = {}
    rows_by_arm: dict[str, list] = {}
    rb = evaluate(RULE_BASED, episodes, task=task, env_overrides=base.env, progress=progress)
    arms["rule-based"] = {k: v for k, v in rb.items() if k != "per_episode"}
    rows_by_arm["rule-based"] = rb["per_episode"]
    curves: dict[str, list] = {}
    for arm, pred in (("ppo", "none"), ("ppo+feature", predictor)):
        for seed in seeds:
            _train_run(base.replace(predictor=pred, seed=seed), run_dir(out, arm, seed), progress)
        arms[arm], rows_by_arm[arm] = evaluate_arm(out, arm, seeds, episodes, task=task, progress=progress)
        curves[arm] = [_curve(run_dir(out, arm, seed)) for seed in seeds]
    a, b = rows_by_arm["ppo+feature"], rows_by_arm["ppo"]
    effect = {name: _difference(a, b, key) for name, key in (("collision", "collided"), ("success", "arrived"))}
    # secondary: collisions among the episodes that did not time out (the policy went through the
    # junction): a policy that learns to wait avoids collisions by never turning
    went_a, went_b = [r for r in a if not timed_out(r)], [r for r in b if not timed_out(r)]
    if went_a and went_b:
        effect["collision_when_not_timed_out"] = _difference(went_a, went_b, "collided")
    report = {"task": task, "frames": frames, "seeds": list(seeds), "episodes_per_policy": episodes,
              "predictor": predictor, "config": base.to_dict(), "arms": arms,
              "feature_minus_ppo": effect, "plateau": {arm: plateau(out, arm, seeds) for arm in ("ppo", "ppo+feature")},
              "curves": curves}
    results.mkdir(parents=True, exist_ok=True)
    _write(report, results)
    return report


def _fmt(a: dict, k: str) -> str:
    lo, hi = a[f"{k}_ci95"]
    return f"{a[k]:.2f} [{lo:.2f}, {hi:.2f}]"


def _write(rep: dict, results: Path) -> None:
    from training.media import write_png
    from training.plots import curve_panels

    _atomic_write_bytes(results / "rl.json", json.dumps(rep, indent=2).encode())
    lines = [f"# RL: does the predictor feature help? ({rep['task']})", "",
             f"PPO ego policies trained for {rep['frames']:,} env frames each, {len(rep['seeds'])} training seeds per "
             f"arm; every policy evaluated on the same {rep['episodes_per_policy']} evaluation seeds (PPO arms: "
             f"episodes pooled over training seeds). Predictor of the feature: `{rep['predictor']}`. Rates with 95% "
             "Wilson intervals.", "",
             "| arm | episodes | success | collision | with vehicles | with pedestrians | off-road | timeout | "
             "time to goal s (median) |", "|---|---:|---|---|---|---|---|---:|---:|"]
    for name, a in rep["arms"].items():
        ttg = f"{a['time_to_goal_s']:.1f}" if a["time_to_goal_s"] is not None else "-"
        lines.append(f"| {name} | {a['episodes']} | {_fmt(a, 'success')} | {_fmt(a, 'collision')} | "
                     f"{_fmt(a, 'collision_vehicle')} | {_fmt(a, 'collision_pedestrian')} | {_fmt(a, 'offroad')} | "
                     f"{a['timeout']:.2f} | {ttg} |")
    lines += ["", "Per training seed (success / collision):", ""]
    for name in ("ppo", "ppo+feature"):
        ps = rep["arms"][name]["per_seed"]
        lines.append(f"- {name}: " + ", ".join(f"seed {s}: {p['success']:.2f} / {p['collision']:.2f}"
                                              for s, p in zip(rep["seeds"], ps, strict=True)))
    e = rep.get("feature_minus_ppo")
    if e:
        c, sc = e["collision"], e["success"]
        lines += ["", f"Feature minus no feature (pooled episodes, 95% Newcombe interval): collision rate "
                  f"{c['difference']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}], success rate "
                  f"{sc['difference']:+.3f} [{sc['ci95'][0]:+.3f}, {sc['ci95'][1]:+.3f}]."]
        w = e.get("collision_when_not_timed_out")
        if w:
            lines += ["", f"Secondary: collision rate among the episodes that did not time out (the ego went): "
                      f"{w['rates'][0]:.2f} of {w['episodes'][0]} with the feature, {w['rates'][1]:.2f} of "
                      f"{w['episodes'][1]} without; difference {w['difference']:+.3f} [{w['ci95'][0]:+.3f}, "
                      f"{w['ci95'][1]:+.3f}]. Conditioned on the outcome, so the arms' attempts are not "
                      "matched; read it beside the rates above, not instead of them."]
    for name, pl in rep.get("plateau", {}).items():
        f = pl["fraction"]

        def rng(k: str, pl: dict = pl) -> str:
            ci = pl.get("change_ci95")
            return f" (change {pl['change'][k]:+.2f} [{ci[k][0]:+.2f}, {ci[k][1]:+.2f}])" if ci else ""

        verdict = ""
        if "improving" in pl:
            verdict = (" The return was still rising (its interval lies above zero): not yet at a plateau."
                       if pl["improving"] else " No significant rise in return (its interval reaches zero or below).")
        lines += ["", f"Plateau check, {name}: training episodes of the last {f:.0%} of iterations against the "
                  f"{f:.0%} before (95% intervals over iterations): return {pl['before']['episode_return']:.2f} -> "
                  f"{pl['last']['episode_return']:.2f}{rng('episode_return')}, success {pl['before']['arrived']:.2f} "
                  f"-> {pl['last']['arrived']:.2f}{rng('arrived')}, collision {pl['before']['collided']:.2f} -> "
                  f"{pl['last']['collided']:.2f}{rng('collided')}.{verdict}"]
    lines += ["", "![learning curves](rl_curves.png)", ""]
    _atomic_write_bytes(results / "rl.md", "\n".join(lines).encode())
    curves = {arm: [(c["frames"], [c["arrived"], c["collided"]]) for c in rep["curves"].get(arm, [])]
              for arm in ("ppo", "ppo+feature")}
    rb = rep["arms"]["rule-based"]
    img = curve_panels(["success rate of training episodes", "collision rate of training episodes"], curves,
                       hlines={"rule-based (evaluation)": [rb["success"], rb["collision"]]}, xlabel="env frames")
    write_png(results / "rl_curves.png", img)
