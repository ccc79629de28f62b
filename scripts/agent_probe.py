"""Can the surrounding agents' history predict the target's future beyond what its own history and
the map give? A model-free check of what ``results/nuscenes/agents/`` found the trained predictors
ignore. Small MLPs, the same for every input, are trained on ``train`` and scored on ``val`` and
``test``, on three inputs:

* ``history``: the target's 5 states (x, y, v, a, yaw rate, in its frame) and its class;
* ``history+scene``: also the raster's six agent-free layers (road, lane directions, crosswalks,
  sidewalks, both signals) pooled to 10x10 cells (of 10x10 pixels on the presets' 100x100 raster;
  the vehicle signal by max, so a stop line's state survives; the rest by mean);
* ``history+scene+agents``: also the ``--neighbours`` nearest counted neighbours (as MHA-JAM counts
  them: a class and valid at t_pred), nearest first: their 5 states, step masks and classes.

Each MLP predicts ``M`` trajectories of the 12 future positions and is trained winner-takes-all on
the best mode's mean displacement (M = 1: the conditional mean); the epoch with the best ``val``
minADE is kept and scored (test is scored once, at that epoch). Every one of the M trajectories
counts, so these MLPs are scored on a task the benchmark's models do not face: those predict 16
modes and are scored on their k most probable. ``--ranked L`` also trains, for each input, an MLP
with MTP's head (L trajectories and L mode logits; smooth L1 on the mode of least average
displacement plus cross-entropy on it, as :class:`predictor.raster_models.MTP`), kept at its best
``val`` minADE_5 as ``jam train`` keeps a run and scored like Table I (minADE_k, minFDE_k and
MissRate_k,2 of the k most probable for k = 1, 5, 10): MTP with the pooled scene in place of the
CNN. A gain of the third input over the
second is information about the future that the agents carry and a plain MLP can read. The raster's
agent layers are left out of every input (:func:`batch_features` is unchanged by
:func:`training.dataset.drop_agents` except for its agent part, which that empties).

    python scripts/agent_probe.py --data DIR --out OUT [--modes 1,5] [--ranked 16] [--seeds 3] \
        [--epochs 30] [--hidden 512] [--neighbours 12] [--threads 1] [--device cpu] \
        [--max-instances N] [--train-instances N] [--agent-set]

``--agent-set`` adds a fourth input, ``history+scene+agent-set``: the same agent features read by
a DeepSets encoder (:class:`SetMLP`: one perceptron shared by every neighbour slot, the occupied
slots summed) instead of as flat slots.

``--train-instances N`` trains on the first N ``train`` instances only (val and test stay whole): a
dataset generated with a larger ``train`` split (``jam generate --config '{"split_sizes": [...]}'``;
the other splits stay the same instances) then gives the probe's gains against the amount of
training data.

Writes ``agent_probe.json`` and ``agent_probe.md`` into OUT (the means and sds over seeds, the
agents' gain, minADE per maneuver on ``val``, and each run's ``train`` scores at its kept epoch
on as many ``train`` instances as ``val`` has, to tell under- from overfitting).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.raster import CH_TARGET, CH_VSIG  # noqa: E402
from predictor.metrics import metric_keys, per_instance_topk  # noqa: E402
from predictor.mha_jam import STATE_SCALE as MHA_STATE_SCALE  # noqa: E402
from predictor.mha_jam import counted_neighbours  # noqa: E402
from training.datagen import MANEUVERS, _atomic_write_bytes  # noqa: E402
from training.dataset import PredictionDataset  # noqa: E402

#: the inputs compared, each a set of feature parts
VARIANTS = {"history": ("history",), "history+scene": ("history", "scene"),
            "history+scene+agents": ("history", "scene", "agents")}
#: the optional fourth input (``--agent-set``): the same agent features through a permutation-invariant
#: encoder (:class:`SetMLP`) instead of flat slots
SET_VARIANT = "history+scene+agent-set"
#: every input's feature parts (the set input reads the same parts as the flat one)
PARTS = {**VARIANTS, SET_VARIANT: VARIANTS["history+scene+agents"]}
SET_WIDTH = 128  # width of the per-agent encoder's layers and of the pooled agent summary
#: states are divided by MHA-JAM's state scale (x, y, v, a, yaw rate), so every input is of order one
STATE_SCALE = np.array(MHA_STATE_SCALE, np.float32)
POOL = 10  # the scene layers are pooled to POOL x POOL cells (10x10 pixels each on the 100x100 raster)
CLASSES = 3  # agent classes one-hot encoded (0, 1, 2; larger codes share the last)
SPLITS = ("train", "val", "test")


def batch_features(batch: dict[str, torch.Tensor], neighbours: int = 12) -> dict[str, np.ndarray]:
    """The three feature parts of a dataset batch, float32 [B, n]: ``history``, ``scene`` (the
    pooled agent-free raster layers) and ``agents`` (the nearest ``neighbours`` counted
    neighbours; all zero where there are fewer)."""
    hist = batch["history"].numpy()
    B = hist.shape[0]
    onehot = np.eye(CLASSES, dtype=np.float32)
    parts = {"history": np.concatenate([(hist / STATE_SCALE).reshape(B, -1),
                                        onehot[batch["agent_class"].numpy().clip(0, CLASSES - 1)]], 1)}
    if "raster" in batch:
        r = batch["raster"][:, :CH_TARGET].float().div_(255.0)  # the scene layers come first
        p = torch.nn.functional.adaptive_avg_pool2d(r, POOL)
        p[:, CH_VSIG] = torch.nn.functional.adaptive_max_pool2d(r[:, CH_VSIG], POOL)
        parts["scene"] = p.reshape(B, -1).numpy()
    nb, mask, cls = batch["neighbours"].numpy(), batch["neighbour_mask"].numpy(), batch["neighbour_class"].numpy()
    counted = counted_neighbours(batch).numpy()
    dist = np.where(counted, np.hypot(nb[:, :, -1, 0], nb[:, :, -1, 1]), np.inf)
    order = np.argsort(dist, 1, kind="stable")[:, :neighbours]
    keep = np.take_along_axis(counted, order, 1)  # [B, K]
    k_nb = np.take_along_axis(nb, order[:, :, None, None], 1)
    k_mask = np.take_along_axis(mask, order[:, :, None], 1) & keep[..., None]
    k_nb = np.where(k_mask[..., None], k_nb / STATE_SCALE, 0.0)
    k_cls = np.where(keep[..., None], onehot[np.take_along_axis(cls, order, 1).clip(0, CLASSES - 1)], 0.0)
    if order.shape[1] < neighbours:  # fewer slots than asked: zero-padded
        pad = neighbours - order.shape[1]
        k_nb = np.pad(k_nb, ((0, 0), (0, pad), (0, 0), (0, 0)))
        k_mask = np.pad(k_mask, ((0, 0), (0, pad), (0, 0)))
        k_cls = np.pad(k_cls, ((0, 0), (0, pad), (0, 0)))
    parts["agents"] = np.concatenate([k_nb.reshape(B, -1), k_mask.reshape(B, -1), k_cls.reshape(B, -1)],
                                     1).astype(np.float32)
    return parts


def split_features(ds: PredictionDataset, neighbours: int, n: int, chunk: int = 512) -> dict[str, np.ndarray]:
    """:func:`batch_features` of the first ``n`` instances of ``ds``, with the futures and maneuvers."""
    out: dict[str, list[np.ndarray]] = {}
    for s in range(0, n, chunk):
        for k, v in batch_features(ds.__getitems__(list(range(s, min(n, s + chunk)))), neighbours).items():
            out.setdefault(k, []).append(v)
    feats = {k: np.concatenate(v) for k, v in out.items()}
    feats["future"] = ds.inst["future"][:n].astype(np.float32)
    feats["maneuver"] = ds.inst["maneuver"][:n].astype(np.int64)
    return feats


#: the k of the ranked head's scores (those up to its L), as Table I's
RANKED_KS = (1, 5, 10)


def _score(net: torch.nn.Module, x: torch.Tensor, y: torch.Tensor, maneuver: np.ndarray, modes: int,
           ranked: bool = False) -> dict:
    """Unranked: minADE, minFDE and MissRate_2 over all ``modes`` trajectories. ``ranked``: the
    net also gives ``modes`` logits, and minADE_k, minFDE_k and MissRate_k,2 are of the k most
    probable, k in :data:`RANKED_KS` up to ``modes`` (>= 5; ``minADE`` is then minADE_5, the kept
    epoch's criterion).
    Both with :mod:`predictor.metrics` (the benchmark's definitions), and minADE per maneuver."""
    F = y.shape[1]
    with torch.no_grad():
        o = net(x)
    if ranked:
        logits, traj = o[:, :modes], o[:, modes:].reshape(-1, modes, F, 2)
        per = per_instance_topk(traj, logits.softmax(-1), y, [k for k in RANKED_KS if k <= modes])
        res = {k: float(v.mean()) for k, v in per.items()}
        ade = per["minADE_5"]
        res["minADE"] = float(ade.mean())
    else:
        traj = o.view(-1, modes, F, 2)
        ka, kf, km = metric_keys(modes)
        per = per_instance_topk(traj, torch.zeros(traj.shape[:2]), y, modes)  # k = M: every mode counts
        ade = per[ka]
        res = {"minADE": float(ade.mean()), "minFDE": float(per[kf].mean()), "missrate_2": float(per[km].mean())}
    res["minADE_by_maneuver"] = {m: float(ade[maneuver == j].mean()) for j, m in enumerate(MANEUVERS)
                                 if (maneuver == j).any()}
    return res


class SetMLP(torch.nn.Module):
    """The probe's MLP with a DeepSets encoder of the agents (Zaheer et al. 2017): each of the
    ``neighbours`` slots of the flat agent part (its states, step masks and class, as
    :func:`batch_features` lays them out) goes through one shared two-layer perceptron, the
    occupied slots' outputs are summed, and the sum joins the other inputs of the MLP. So the slot
    order does not matter and every agent is read by the same weights, as MHA-JAM's shared encoder
    reads them; the flat MLP must learn each slot's geometry separately."""

    def __init__(self, base_width: int, neighbours: int, agent_width: int, hidden: int, out: int):
        super().__init__()
        if agent_width % neighbours or (agent_width // neighbours - CLASSES) % 6:
            raise ValueError(f"SetMLP: {agent_width} agent features are not {neighbours} slots of T x (5 + 1) "
                             f"states and masks plus {CLASSES} classes")
        self.base, self.K = base_width, neighbours
        self.T = (agent_width // neighbours - CLASSES) // 6
        per = self.T * 6 + CLASSES
        self.phi = torch.nn.Sequential(torch.nn.Linear(per, SET_WIDTH), torch.nn.ReLU(),
                                       torch.nn.Linear(SET_WIDTH, SET_WIDTH), torch.nn.ReLU())
        self.mlp = _mlp(base_width + SET_WIDTH, hidden, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, K, T = x.shape[0], self.K, self.T
        base, ag = x[:, :self.base], x[:, self.base:]
        states = ag[:, :K * T * 5].reshape(B, K, T * 5)
        masks = ag[:, K * T * 5:K * T * 6].reshape(B, K, T)
        cls = ag[:, K * T * 6:].reshape(B, K, CLASSES)
        occupied = cls.sum(-1, keepdim=True) > 0  # a counted neighbour has a class; empty slots are all zero
        h = (self.phi(torch.cat((states, masks, cls), -1)) * occupied).sum(1)
        return self.mlp(torch.cat((base, h), 1))


def _mlp(inp: int, hidden: int, out: int) -> torch.nn.Sequential:
    return torch.nn.Sequential(torch.nn.Linear(inp, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                               torch.nn.ReLU(), torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                               torch.nn.Linear(hidden, out))


def fit_and_score(feats: dict[str, dict[str, np.ndarray]], parts: tuple[str, ...], modes: int, seed: int, *,
                  epochs: int, hidden: int, batch_size: int = 256, lr: float = 1e-3,
                  device: str = "cpu", ranked: bool = False, set_slots: int = 0) -> dict[str, dict]:
    """Train one MLP on ``feats['train']`` (the ``parts`` concatenated), keep the epoch with the
    best ``val`` minADE (``ranked``: minADE_5 of the 5 most probable), and score that epoch on val,
    test and as many train instances as val has (:func:`_score`). ``ranked``: MTP's head and loss
    (:class:`predictor.raster_models.MTP`: ``modes`` logits next to the trajectories, smooth L1 on
    the mode of least average displacement plus cross-entropy on that mode) instead of
    winner-takes-all on the displacement alone. ``set_slots``: the number of neighbour slots of the
    agent part (the last of ``parts``), read through :class:`SetMLP` (0: the plain MLP)."""
    if set_slots and parts[-1] != "agents":
        raise ValueError(f"agent_probe: set_slots needs the agents as the last input part, got {parts}")
    torch.manual_seed(seed)
    # fed as they are, not standardised per column: every input is of order one by construction
    # (states divided by STATE_SCALE, raster values in [0, 1], masks and classes 0 or 1), and a
    # column standardisation blows the rare values of the far neighbour slots (present in a few
    # instances in 10,000) up by 1 / sqrt(their frequency): the first version of this probe did,
    # and its agent input then made the MLPs worse than without it
    X = {s: torch.from_numpy(np.concatenate([feats[s][p] for p in parts], 1)).to(device) for s in SPLITS}
    Y = {s: torch.from_numpy(feats[s]["future"]).to(device) for s in SPLITS}
    F = Y["train"].shape[1]
    out_width = modes * (F * 2 + int(ranked))
    if set_slots:
        aw = feats["train"]["agents"].shape[1]
        net = SetMLP(X["train"].shape[1] - aw, set_slots, aw, hidden, out_width).to(device)
    else:
        net = _mlp(X["train"].shape[1], hidden, out_width).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    n = X["train"].shape[0]
    bs = min(batch_size, n)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * (n // bs))
    g = torch.Generator().manual_seed(seed)
    best, best_state, curve = None, None, []
    for epoch in range(1, epochs + 1):
        net.train()
        perm = torch.randperm(n, generator=g).to(device)
        for s in range(0, n - bs + 1, bs):
            i = perm[s:s + bs]
            o, gt = net(X["train"][i]), Y["train"][i]
            if ranked:
                logits, pred = o[:, :modes], o[:, modes:].reshape(bs, modes, F, 2)
                err = (pred.detach() - gt[:, None]).norm(dim=-1).mean(-1)  # [bs, modes]: average displacement
                best_mode = err.argmin(1)
                loss = (torch.nn.functional.smooth_l1_loss(pred[torch.arange(bs), best_mode], gt)
                        + torch.nn.functional.cross_entropy(logits, best_mode))
            else:
                pred = o.view(bs, modes, F, 2)
                loss = (pred - gt[:, None]).norm(dim=-1).mean(-1).min(1).values.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        net.eval()
        v = _score(net, X["val"], Y["val"], feats["val"]["maneuver"], modes, ranked)["minADE"]
        curve.append(v)
        if best is None or v < best:
            best, best_epoch = v, epoch
            best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
    net.load_state_dict(best_state)
    scores = {s: _score(net, X[s], Y[s], feats[s]["maneuver"], modes, ranked) for s in ("val", "test")}
    m = min(n, X["val"].shape[0])
    scores["train"] = _score(net, X["train"][:m], Y["train"][:m], feats["train"]["maneuver"][:m], modes, ranked)
    scores["best_epoch"] = best_epoch
    scores["val_minADE_per_epoch"] = curve
    return scores


def probe(data: str | Path, out: str | Path, *, modes: tuple[int, ...] = (1, 5), seeds: int = 3, epochs: int = 30,
          hidden: int = 512, neighbours: int = 12, max_instances: int = 0, device: str = "cpu",
          progress: bool = True, ranked: int = 0, train_instances: int = 0, agent_set: bool = False) -> dict:
    """Run every variant for every head (each M of ``modes``, and MTP's head of ``ranked`` modes
    when > 0) and seed; write ``agent_probe.json`` / ``.md`` into ``out``. ``agent_set``: also the
    fourth input, :data:`SET_VARIANT`."""
    for name, v, lo in (("--seeds", seeds, 1), ("--epochs", epochs, 1), ("--hidden", hidden, 1),
                        ("--neighbours", neighbours, 1), ("--max-instances", max_instances, 0),
                        ("--ranked", ranked, 0), ("--train-instances", train_instances, 0)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"agent_probe: {name} must be an integer >= {lo}, got {v!r}")
    if 0 < ranked < 5:
        raise ValueError(f"agent_probe: --ranked must be 0 (off) or >= 5 (its runs are kept at minADE_5), got {ranked}")
    if any(not isinstance(m, int) or m < 1 for m in modes) or not (modes or ranked):
        raise ValueError(f"agent_probe: --modes must be positive integers (or empty with --ranked), got {modes!r}")
    out = Path(out)
    t0 = time.perf_counter()
    feats, sizes = {}, {}
    for s in SPLITS:
        ds = PredictionDataset(data, s, verify=False)
        n = len(ds) if max_instances == 0 else min(len(ds), max_instances)
        if s == "train" and train_instances:
            if train_instances > n:
                raise ValueError(f"agent_probe: --train-instances {train_instances} is more than the {n} train "
                                 f"instances of {data}" + (" under --max-instances" if max_instances else ""))
            n = train_instances
        if n == 0:
            raise ValueError(f"agent_probe: split {s!r} of {data} has no instances")
        feats[s], sizes[s] = split_features(ds, neighbours, n), n
    heads = [(f"M{M}", M, False) for M in modes] + ([(f"ranked{ranked}", ranked, True)] if ranked else [])
    variants = list(VARIANTS) + ([SET_VARIANT] if agent_set else [])
    runs = [(name, head, seed) for head in heads for name in variants for seed in range(seeds)]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(runs), desc="agent probe", unit="MLP")
    per_run = {}
    for name, (key, M, rk), seed in runs:
        per_run[f"{name}|{key}|seed{seed}"] = fit_and_score(
            feats, PARTS[name], M, seed, epochs=epochs, hidden=hidden, device=device, ranked=rk,
            set_slots=neighbours if name == SET_VARIANT else 0)
        if bar:
            bar.update()
    if bar:
        bar.close()
    rep = {"dataset": str(data), "instances": sizes, "modes": list(modes), "ranked": ranked, "variants": variants,
           "seeds": seeds,
           "epochs": epochs, "hidden": hidden, "neighbours": neighbours,
           "feature_widths": {p: int(feats["train"][p].shape[1]) for p in ("history", "scene", "agents")},
           "seconds": time.perf_counter() - t0,
           "summary": summarise(per_run, [k for k, _, _ in heads], seeds, variants), "runs": per_run}
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(out / "agent_probe.json", (json.dumps(rep, indent=1) + "\n").encode())
    _atomic_write_bytes(out / "agent_probe.md", markdown(rep).encode())
    return rep


def _metrics(head: str, run: dict) -> list[str]:
    """The metrics a head's runs report: unranked ``minADE``, ``minFDE``, ``missrate_2``; ranked
    the Table I keys of :func:`_score` (its ``minADE`` alias of minADE_5 left out)."""
    if head.startswith("M"):
        return ["minADE", "minFDE", "missrate_2"]
    ks = [k for k in RANKED_KS if metric_keys(k)[0] in run]
    return ([metric_keys(k)[0] for k in ks] + [metric_keys(k)[1] for k in ks]  # Table I's order
            + [metric_keys(k)[2] for k in ks if k > 1])


def summarise(per_run: dict, heads: list[str], seeds: int, variants: list[str] | None = None) -> dict:
    """Mean and sd over seeds per (head, split, variant, metric), and the agents' gain per seed pair
    (``agents_gain``; ``agent_set_gain`` for :data:`SET_VARIANT`); ``heads``: ``M<m>``
    (winner-takes-all over m, all counted) or ``ranked<L>`` (MTP's head)."""
    variants = variants or list(VARIANTS)
    summ: dict = {}
    for head in heads:
        for s in ("val", "test", "train"):
            metrics = _metrics(head, per_run[f"history|{head}|seed0"][s])
            for name in variants:
                rows = [per_run[f"{name}|{head}|seed{k}"][s] for k in range(seeds)]
                d = summ.setdefault(head, {}).setdefault(s, {}).setdefault(name, {})
                for metric in metrics:
                    v = np.array([r[metric] for r in rows])
                    d[metric] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if seeds > 1 else 0.0}
                d["minADE_by_maneuver"] = {m: float(np.mean([r["minADE_by_maneuver"][m] for r in rows]))
                                           for m in rows[0]["minADE_by_maneuver"]}
            for key, with_agents in (("agents_gain", "history+scene+agents"), ("agent_set_gain", SET_VARIANT)):
                if with_agents not in variants:
                    continue
                gain = {}
                for metric in metrics:
                    v = np.array([per_run[f"history+scene|{head}|seed{k}"][s][metric]
                                  - per_run[f"{with_agents}|{head}|seed{k}"][s][metric] for k in range(seeds)])
                    gain[metric] = {"mean": float(v.mean()), "per_seed": v.tolist()}
                summ[head][s][key] = gain
        summ[head]["best_epoch"] = {name: [per_run[f"{name}|{head}|seed{k}"]["best_epoch"] for k in range(seeds)]
                                    for name in variants}
    return summ


_GAIN_ROWS = (("agents_gain", "**agents' gain** (scene minus scene+agents)"),
              ("agent_set_gain", "**agent-set gain** (scene minus scene+agent-set)"))


def markdown(rep: dict) -> str:
    n = rep["instances"]
    variants = rep.get("variants", list(VARIANTS))
    lines = [f"# Agent probe: what an MLP reads from the agents ({n['train']} train, {n['val']} val, "
             f"{n['test']} test instances)", "",
             f"MLPs (3 hidden layers of {rep['hidden']}), {rep['epochs']} epochs, {rep['seeds']} seeds; "
             f"the {rep['neighbours']} nearest counted neighbours"
             + (f" (`agent-set`: the same agent features through a shared per-agent encoder of {SET_WIDTH} units, "
                "summed)" if SET_VARIANT in variants else "") + ". Feature widths: "
             + ", ".join(f"{k} {v}" for k, v in rep["feature_widths"].items())
             + ". Mean (sd) over seeds; lower is better. `train`: the kept epoch scored on the first "
             f"{min(n['train'], n['val'])} train instances.", ""]
    for M in rep["modes"]:
        S = rep["summary"][f"M{M}"]
        lines += [f"## M = {M}: winner-takes-all, all {M} scored", "",
                  "| input | val minADE | val minFDE | val MissRate_2 | test minADE | test minFDE | "
                  "test MissRate_2 | train minADE | best epoch per seed |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
        for name in variants:
            cells = [f"{S[s][name][m]['mean']:.3f} ({S[s][name][m]['sd']:.3f})" for s in ("val", "test")
                     for m in ("minADE", "minFDE", "missrate_2")]
            cells.append(f"{S['train'][name]['minADE']['mean']:.3f}")
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {', '.join(map(str, S['best_epoch'][name]))} |")
        for key, label in _GAIN_ROWS:
            if key in S["val"]:
                gain = [f"{S[s][key][m]['mean']:+.3f}" for s in ("val", "test")
                        for m in ("minADE", "minFDE", "missrate_2")] + [f"{S['train'][key]['minADE']['mean']:+.3f}"]
                lines.append(f"| {label} | " + " | ".join(gain) + " | |")
        lines.append("")
        lines += _maneuver_table(S, f"M = {M}", variants)
    if rep.get("ranked"):
        L = rep["ranked"]
        S = rep["summary"][f"ranked{L}"]
        metrics = _metrics(f"ranked{L}", S["val"]["history"])
        lines += [f"## MTP's head: {L} modes and their probabilities, the k most probable scored", "",
                  "As Table I scores the benchmark's models (kept at the best `val` minADE_5).", ""]
        for s in ("val", "test", "train"):
            lines += [f"`{s}`:", "", "| input | " + " | ".join(metrics) + " | best epoch per seed |",
                      "|---|" + "---:|" * len(metrics) + "---|"]
            for name in variants:
                cells = [f"{S[s][name][m]['mean']:.3f} ({S[s][name][m]['sd']:.3f})" for m in metrics]
                lines.append(f"| {name} | " + " | ".join(cells) + f" | {', '.join(map(str, S['best_epoch'][name]))} |")
            for key, label in _GAIN_ROWS:
                if key in S[s]:
                    lines.append(f"| {label} | " + " | ".join(f"{S[s][key][m]['mean']:+.3f}" for m in metrics) + " | |")
            lines.append("")
        lines += _maneuver_table(S, f"MTP's head, L = {L}, minADE_5", variants)
    return "\n".join(lines)


def _maneuver_table(S: dict, what: str, variants: list[str]) -> list[str]:
    mans = list(S["val"]["history"]["minADE_by_maneuver"])
    lines = [f"`val` minADE per maneuver ({what}):", "", "| input | " + " | ".join(mans) + " |",
             "|---|" + "---:|" * len(mans)]
    for name in variants:
        lines.append(f"| {name} | " + " | ".join(f"{S['val'][name]['minADE_by_maneuver'][m]:.3f}" for m in mans)
                     + " |")
    return lines + [""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--modes", default="1,5", help="comma-separated numbers of predicted trajectories, each "
                    "trained winner-takes-all and scored on all of them ('' for none, with --ranked)")
    ap.add_argument("--ranked", type=int, default=0,
                    help="also train MTP's head with this many modes and score its k most probable (0: off)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--neighbours", type=int, default=12)
    ap.add_argument("--max-instances", type=int, default=0, help="per split; 0: all")
    ap.add_argument("--train-instances", type=int, default=0, help="train on the first N train instances (0: all)")
    ap.add_argument("--agent-set", action="store_true",
                    help=f"also the input {SET_VARIANT}: the agents through a shared per-agent encoder, summed")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args()
    try:
        modes = tuple(int(m) for m in args.modes.split(",")) if args.modes.strip() else ()
    except ValueError:
        raise SystemExit(f"agent_probe: --modes must be comma-separated integers, got {args.modes!r}") from None
    if args.threads < 1:
        raise SystemExit(f"agent_probe: --threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    try:
        rep = probe(args.data, args.out, modes=modes, seeds=args.seeds, epochs=args.epochs, hidden=args.hidden,
                    neighbours=args.neighbours, max_instances=args.max_instances, device=args.device,
                    progress=not args.quiet, ranked=args.ranked, train_instances=args.train_instances,
                    agent_set=args.agent_set)
    except (ValueError, OSError) as e:
        raise SystemExit(f"agent_probe: {e}") from e
    print(markdown(rep), end="")


if __name__ == "__main__":
    main()
