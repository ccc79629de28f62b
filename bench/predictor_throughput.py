"""MHA-JAM training and inference speed next to MTP's, measured in the same run. Last line: JSON.

    python bench/predictor_throughput.py [--blocks 5] [--steps 3] [--no-paper] [--threads 2]
                                         [--neighbours preset|uniform]

A synthetic batch of 32 with the dataset's shapes (T = 5 history samples, 24 neighbour slots, 12
future steps, 9-channel uint8 rasters, drivable distance map), as the training loop sees it
(channels_last raster and model). The number of neighbours per sample is drawn from the ``nuscenes``
preset's training split (``--neighbours preset``, the default: :data:`PRESET_NEIGHBOURS`, mean 3.1,
at most 13) or uniformly from 0..24 (``uniform``: mean 12, a denser scene than the benchmark's,
the fill of this bench's figures before 2026-12-17). Training = forward, loss, backward, gradient
clipping, Adam step (``jam train``'s optimizer); inference = ``model(batch)`` of 16 targets in eval
mode under ``no_grad``. Each figure is the median of ``--blocks`` blocks of ``--steps`` steps after a
warm-up, on ``--threads`` threads; the models compared are timed in interleaved blocks (MHA-JAM,
MTP, MHA-JAM mlp, MHA-JAM, ...), so their ratios are side by side even on a noisy machine.

* default: MHA-JAM (light CNN, 100x100 raster at 0.5 m/px, 28x28 grid, L = 16) vs MTP (same CNN);
  also MHA-JAM with ``model.decoder=mlp`` (``mlp_*`` keys), the non-paper decoder.
* decoder: the paper's LSTM decoder alone (128 inputs, 128 units, 12 steps) as the model runs it on
  the CPU (:func:`predictor.const_lstm.const_input_lstm`, ``decoder_const_*``) and as the fused
  ``nn.LSTM`` with the same weights (``decoder_fused_*``): forward and backward over B L = 512 rows
  (a training batch), and forward without gradients over 256 rows (16 targets); and
  ``decoder_sparse_train_ms_512_rows``, the backward that recomputes only the rows with a gradient,
  given one row in 16 (MHA-JAM's training loss reaches the best of its 16 modes only). Where bf16
  autocast is on, the same training call under autocast: ``decoder_sparse_autocast_train_ms_512_rows``
  (autocast's fused LSTM forward, the rows with a gradient recomputed in float32: the model's path)
  and ``decoder_fused_autocast_train_ms_512_rows`` (every row back-propagated through the bf16 LSTM);
  and without gradients at 256 rows ``decoder_fused_autocast_infer_ms_256_rows`` (autocast's fused
  LSTM: the model's inference path there) and ``decoder_const_autocast_infer_ms_256_rows`` (the
  constant-input loop run under autocast, its matmuls and gates in bf16; the model does not take it).
* where the time goes (``infer_stages_ms``, ``train_stages_ms`` and MTP's ``mtp_*_stages_ms``): the
  same calls with each stage's module timed by forward hooks (:class:`StageTimer`: the CNN
  ``backbone``, the trajectory ``encoder``, the ``attention``, the mode ``classifier`` and the
  ``decoder`` with its output layer; in training also the ``loss``, the ``backward`` and
  ``clip_and_adam``; ``other`` is the code between them, e.g. the social tensor's gathers and the
  Gaussian parameters), medians over ``--blocks`` x ``--steps`` + 1 calls after a warm-up, the four
  interleaved. MTP's head is ``other``.
* paper: MHA-JAM's paper config (500x500 raster at 0.1 m/px, resized to 224x224, ResNet-50 cut
  after conv3_x: 28x28x512) vs MTP on the same trunk fed 224x224 directly (MTP has no resize; the
  resize is MHA-JAM's cost, counted in its figure).

bf16 autocast is used for the model figures only where :func:`predictor.mha_jam.probe_bf16` finds
bf16 matmuls at least 1.2x faster than fp32; both matmul rates are reported.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402

from predictor.const_lstm import _run, const_input_lstm  # noqa: E402
from predictor.mha_jam import probe_bf16  # noqa: E402
from predictor.registry import build_model  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.malloc import tune_malloc  # noqa: E402
from training.train import make_optimizer  # noqa: E402

#: MHA-JAM's non-paper decoder, as in the mlp rows of results/nuscenes
MLP_DECODER = {"decoder": "mlp", "decoder_hidden": 256}


#: share of the ``nuscenes`` preset's training instances (32,186) with 0, 1, ..., 13 neighbours present at
#: t_pred (``neighbour_class >= 0`` and valid at the last history step; none has more than 13)
PRESET_NEIGHBOURS = (0.0645, 0.1579, 0.2104, 0.1933, 0.1484, 0.0982, 0.0643, 0.0359, 0.0164, 0.0067, 0.0033,
                     0.0005, 0.0002, 0.0001)
NEIGHBOUR_FILLS = ("preset", "uniform")


def synthetic_batch(B: int, H: int, W: int, seed: int = 0, N: int = 24, T: int = 5, F: int = 12,
                    grid: tuple[int, int] = (28, 28), neighbours: str = "preset") -> dict[str, torch.Tensor]:
    """``neighbours``: ``preset`` (counts drawn from :data:`PRESET_NEIGHBOURS`) or ``uniform`` (0..N)."""
    g = torch.Generator().manual_seed(seed)
    if neighbours == "preset":
        counts = torch.multinomial(torch.tensor(PRESET_NEIGHBOURS), B, replacement=True, generator=g)
    elif neighbours == "uniform":
        counts = torch.randint(0, N + 1, (B,), generator=g)
    else:
        raise ValueError(f"synthetic_batch: neighbours must be one of {', '.join(NEIGHBOUR_FILLS)}, got {neighbours!r}")
    present = torch.arange(N)[None] < counts.clamp(max=N)[:, None]
    mask = present[..., None].expand(-1, -1, T).clone()
    cell = torch.stack((torch.randint(0, grid[0], (B, N), generator=g),
                        torch.randint(0, grid[1], (B, N), generator=g)), -1)
    return {"history": torch.randn(B, T, 5, generator=g),
            "neighbours": torch.randn(B, N, T, 5, generator=g) * mask[..., None],
            "neighbour_mask": mask, "neighbour_class": torch.where(present, 0, -1),
            "neighbour_cell": torch.where(present[..., None], cell, -1),
            "future": torch.cumsum(torch.randn(B, F, 2, generator=g), 1),
            "raster": torch.randint(0, 256, (B, 9, H, W), generator=g, dtype=torch.uint8).contiguous(
                memory_format=torch.channels_last),
            "distance": torch.rand(B, H, W, generator=g) * 5, "maneuver": torch.zeros(B, dtype=torch.int64),
            "agent_class": torch.zeros(B, dtype=torch.int64)}


def _median_rate(fn, n_items: int, blocks: int, steps: int) -> float:
    return _median_rates({"": fn}, n_items, blocks, steps)[""]


def _median_rates(fns: dict, n_items: int, blocks: int, steps: int) -> dict[str, float]:
    """Items per second of each function: after one warm-up call each, ``blocks`` rounds in which
    every function runs a block of ``steps`` calls in turn (interleaved, so a slow spell of this
    shared machine falls on all of them alike); the median over blocks."""
    for fn in fns.values():
        fn()
    rates: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(blocks):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                fn()
            rates[k].append(n_items * steps / (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in rates.items()}


class StageTimer:
    """Where one call's time goes: ``stages`` maps a stage's name to the submodules whose forwards
    make it up (forward pre- and post-hooks read the clock around each; a stage's modules must not
    nest). Wrap each call in :meth:`call`; ``marks`` (name -> seconds) takes phases the caller times
    itself (the backward, the optimizer step). :meth:`medians` gives the median milliseconds per
    call of each stage and mark, of ``other`` (the whole call less the stages and marks: the code
    between the modules) and of ``total``."""

    def __init__(self, stages: dict[str, list[torch.nn.Module]]):
        self.names = list(stages)
        self.samples: dict[str, list[float]] = {}
        self._now: dict[str, float] = {}
        self._t0: dict[torch.nn.Module, float] = {}
        for name, modules in stages.items():
            for m in modules:
                m.register_forward_pre_hook(self._pre)
                m.register_forward_hook(lambda mod, args, out, name=name: self._post(mod, name))

    def _pre(self, module, args) -> None:
        self._t0[module] = time.perf_counter()

    def _post(self, module, name: str) -> None:
        self._now[name] = self._now.get(name, 0.0) + time.perf_counter() - self._t0.pop(module)

    @contextlib.contextmanager
    def call(self):
        self._now = {}
        marks: dict[str, float] = {}
        t0 = time.perf_counter()
        yield marks
        total = time.perf_counter() - t0
        parts = {**{n: self._now.get(n, 0.0) for n in self.names}, **marks}
        for k, v in {**parts, "other": total - sum(parts.values()), "total": total}.items():
            self.samples.setdefault(k, []).append(v)

    def medians(self) -> dict[str, float]:
        return {k: 1000.0 * statistics.median(v) for k, v in self.samples.items()}


#: the stages of each model's forward that :class:`StageTimer` times (attribute names; absent ones skipped)
STAGES = {"backbone": ("backbone",), "encoder": ("encoder",), "attention": ("attn", "attn_agents", "attn_map"),
          "classifier": ("prob",), "decoder": ("decoder", "out")}


def stage_timer(model: torch.nn.Module) -> StageTimer:
    """A :class:`StageTimer` on the :data:`STAGES` a model has (MTP: its backbone only)."""
    stages = {k: [getattr(model, a) for a in attrs if isinstance(getattr(model, a, None), torch.nn.Module)]
              for k, attrs in STAGES.items()}
    return StageTimer({k: v for k, v in stages.items() if v})


def train_step(name: str, cfg: dict, batch: dict, bf16: bool, timer: bool = False):
    """One training step of a fresh model (forward, loss, backward, clipping, Adam as ``jam train``
    builds it), as a closure. ``timer``: also return a :func:`stage_timer` on the model that every
    step reports to, with the loss, the backward and the clipping plus Adam step as marks."""
    torch.manual_seed(0)
    model = build_model(name, cfg).to(memory_format=torch.channels_last).train()
    opt = make_optimizer(model, TrainConfig())
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    st = stage_timer(model) if timer else None

    def step():
        with st.call() if st else contextlib.nullcontext({}) as marks:
            with amp():
                o = model(batch)
            o = {k: v.float() for k, v in o.items()}  # as the training loop does
            t0 = time.perf_counter()
            loss = model.loss(o, batch)["loss"]
            t1 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            t2 = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            marks.update(loss=t1 - t0, backward=t2 - t1, clip_and_adam=time.perf_counter() - t2)

    return (step, st) if timer else step


def infer_call(name: str, cfg: dict, batch: dict, bf16: bool, timer: bool = False):
    """``model(batch)`` of a fresh model in eval mode under ``no_grad``, as a closure. ``timer``:
    also return a :func:`stage_timer` on the model that every call reports to."""
    torch.manual_seed(0)
    model = build_model(name, cfg).to(memory_format=torch.channels_last).eval()
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    st = stage_timer(model) if timer else None

    def call():
        with st.call() if st else contextlib.nullcontext(), torch.no_grad(), amp():
            model(batch)

    return (call, st) if timer else call


def _rounded(v):
    """``v`` with every float, also inside dicts, rounded to 3 decimals (the JSON line)."""
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return round(v, 3) if isinstance(v, float) else v


def _stage_line(label: str, ms: dict[str, float]) -> str:
    parts = " + ".join(f"{k} {v:.1f}" for k, v in ms.items() if k != "total")
    return f"{label} {ms['total']:.1f} ms = {parts}"


def decoder_ms(rows: int, train: bool, blocks: int, steps: int, bf16: bool = False) -> dict[str, float]:
    """Milliseconds per call of the decoder LSTM, same weights: ``const`` (const_input_lstm),
    ``fused`` (nn.LSTM) and, training, ``sparse`` (const_input_lstm with ``sparse_rows``, the
    gradient on one row in 16: the best of L = 16 modes, as MHA-JAM's training loss); training with
    ``bf16``, also ``fused_autocast`` and ``sparse_autocast``, the two under bf16 autocast (the
    decoder's path there since 2026-12-24, and the one before it); without gradients with ``bf16``,
    ``fused_autocast`` (the model's path under autocast) and ``const_autocast`` (the constant-input
    loop under autocast)."""
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(128, 128, batch_first=True)
    w = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
    z = torch.randn(rows, 128, requires_grad=train)
    g = torch.randn(rows, 12, 128)
    g_best = torch.zeros_like(g)
    g_best[::16] = g[::16]
    fns = {"const": lambda: const_input_lstm(z, *w, 12), "fused": lambda: lstm(z[:, None].expand(-1, 12, -1))[0]}
    calls = {}
    for k, fn in fns.items():
        if train:
            def call(fn=fn):
                (fn() * g).sum().backward()
        else:
            def call(fn=fn):
                with torch.no_grad():
                    fn()
        calls[k] = call
    if train:
        calls["sparse"] = lambda: (const_input_lstm(z, *w, 12, sparse_rows=True) * g_best).sum().backward()
    if not train and bf16:
        def autocast_nograd(fn):
            def call():
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                    fn()
            return call
        # the model's inference path under autocast (const_input_lstm hands it to autocast's fused LSTM), and
        # the constant-input loop itself run under autocast (its matmuls and gates in bf16), which it does not take
        calls["fused_autocast"] = autocast_nograd(fns["const"])
        calls["const_autocast"] = autocast_nograd(lambda: _run(z, w[0], w[1], w[2] + w[3], 12, keep=False))
    if train and bf16:
        def autocast(fn):
            def call():
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    out = fn()
                (out.float() * g_best).sum().backward()
            return call
        calls["fused_autocast"] = autocast(fns["fused"])
        calls["sparse_autocast"] = autocast(lambda: const_input_lstm(z, *w, 12, sparse_rows=True))
    r = _median_rates(calls, 1, blocks, steps)
    return {k: 1000.0 / v for k, v in r.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="steps per block (paper configs: 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-paper", action="store_true", help="skip the (slow) ResNet-50 paper configs")
    ap.add_argument("--neighbours", choices=NEIGHBOUR_FILLS, default="preset",
                    help="neighbours per sample: as in the nuscenes preset (default) or uniform 0..24")
    args = ap.parse_args()
    malloc = tune_malloc()  # as jam train runs (training/malloc.py)
    torch.set_num_threads(args.threads)
    probe = probe_bf16()
    bf16 = probe["use_bf16"]
    print(f"threads {torch.get_num_threads()}; glibc malloc thresholds: {malloc}; "
          f"matmul 512^3: fp32 {probe['fp32_gflops']:.0f} GFLOP/s, "
          f"bf16 {probe['bf16_gflops']:.0f} GFLOP/s -> bf16 autocast {'on' if bf16 else 'off'}")
    res: dict[str, float | bool | dict | None] = {}
    nf = args.neighbours
    b32, b16 = synthetic_batch(32, 100, 100, neighbours=nf), synthetic_batch(16, 100, 100, seed=1, neighbours=nf)
    n_nb = int(b32["neighbour_class"].ge(0).sum())
    print(f"default: batch 32, 100x100 raster, {n_nb} neighbours in the batch ({nf} fill)")
    mlp = MLP_DECODER
    models = {"": ("mha-jam", {}), "mtp_": ("mtp", {}), "mlp_": ("mha-jam", mlp)}
    rates = _median_rates({k: train_step(n, c, b32, bf16) for k, (n, c) in models.items()}, 32, args.blocks,
                          args.steps)
    for k, v in rates.items():
        res[f"{k}train_samples_per_second"] = v
    rates = _median_rates({k: infer_call(n, c, b16, bf16) for k, (n, c) in models.items()}, 1, args.blocks,
                          3 * args.steps)
    for k, v in rates.items():
        res[f"{k}infer_ms_16_targets"] = 1000.0 / v
    tr, it = res["train_samples_per_second"], res["infer_ms_16_targets"]
    mtr, mit = res["mtp_train_samples_per_second"], res["mtp_infer_ms_16_targets"]
    print(f"  train: MHA-JAM {tr:.1f} samples/s, MTP {mtr:.1f} -> ratio {tr / mtr:.2f} (target >= 0.8)")
    print(f"  infer 16 targets: MHA-JAM {it:.1f} ms, MTP {mit:.1f} ms -> ratio {it / mit:.2f} (target <= 1.5)")
    mtr_, mit_ = res["mlp_train_samples_per_second"], res["mlp_infer_ms_16_targets"]
    print(f"  mlp decoder: train {mtr_:.1f} samples/s ({mtr_ / mtr:.2f}x MTP), "
          f"infer {mit_:.1f} ms ({mit_ / mit:.2f}x MTP)")
    # where the time goes: each stage's module timed by hooks, the models interleaved as above
    timed = {}
    for k in ("", "mtp_"):
        n, c = models[k]
        timed[f"{k}infer_stages_ms"] = infer_call(n, c, b16, bf16, timer=True)
        timed[f"{k}train_stages_ms"] = train_step(n, c, b32, bf16, timer=True)
    for fn, st in timed.values():  # a first call each, not counted
        fn()
        st.samples.clear()
    _median_rates({k: fn for k, (fn, _st) in timed.items()}, 1, args.blocks, args.steps)  # the timers keep the calls
    print("  where the time goes (median ms per call; each stage's module timed by forward hooks, other: the code "
          "between them):")
    for key, (_fn, st) in timed.items():
        res[key] = st.medians()
        what = "inference, 16 targets" if "infer" in key else "training step, batch 32"
        print("    " + _stage_line(f"{'MTP' if key.startswith('mtp_') else 'MHA-JAM'} {what}:", res[key]))
    for key, rows, train in (("train_ms_512_rows", 512, True), ("infer_ms_256_rows", 256, False)):
        for k, v in decoder_ms(rows, train, args.blocks, 3 * args.steps, bf16).items():
            res[f"decoder_{k}_{key}"] = v
    print(f"  LSTM decoder alone: train 512 rows {res['decoder_const_train_ms_512_rows']:.1f} ms "
          f"(fused nn.LSTM {res['decoder_fused_train_ms_512_rows']:.1f}; gradient on 32 rows, row-sparse "
          f"{res['decoder_sparse_train_ms_512_rows']:.1f}), no-grad 256 rows "
          f"{res['decoder_const_infer_ms_256_rows']:.1f} ms (fused {res['decoder_fused_infer_ms_256_rows']:.1f})")
    if bf16:
        print(f"  under bf16 autocast, train 512 rows, gradient on 32: row-sparse "
              f"{res['decoder_sparse_autocast_train_ms_512_rows']:.1f} ms (the model's path), "
              f"fused nn.LSTM {res['decoder_fused_autocast_train_ms_512_rows']:.1f}; no-grad 256 rows: fused "
              f"{res['decoder_fused_autocast_infer_ms_256_rows']:.1f} ms (the model's path), constant-input loop "
              f"{res['decoder_const_autocast_infer_ms_256_rows']:.1f}")
    if args.no_paper:
        res["paper_train_samples_per_second"] = res["mtp_paper_train_samples_per_second"] = None
    else:
        pb = synthetic_batch(32, 500, 500, seed=2, neighbours=nf)
        mb = dict(pb, raster=torch.randint(0, 256, (32, 9, 224, 224), dtype=torch.uint8).contiguous(
            memory_format=torch.channels_last))
        trunk = {"kind": "resnet50", "resnet_stages": 2}
        print("paper: batch 32, MHA-JAM 500x500 raster resized to 224x224, MTP 224x224; ResNet-50 to conv3_x")
        blocks = max(3, args.blocks - 2)
        r = _median_rates({"paper": train_step("mha-jam", {"backbone": trunk, "input_size": (224, 224)}, pb, bf16),
                           "mtp_paper": train_step("mtp", {"backbone": trunk}, mb, bf16)}, 32, blocks, 1)
        res["paper_train_samples_per_second"], res["mtp_paper_train_samples_per_second"] = r["paper"], r["mtp_paper"]
        ptr, mptr = res["paper_train_samples_per_second"], res["mtp_paper_train_samples_per_second"]
        print(f"  train: MHA-JAM {ptr:.2f} samples/s, MTP {mptr:.2f} -> ratio {ptr / mptr:.2f} (target >= 0.8)")
    res["matmul_gflops_fp32"] = probe["fp32_gflops"]
    res["matmul_gflops_bf16"] = probe["bf16_gflops"]
    res["bf16_autocast"] = bf16
    res["neighbours"] = nf
    res["malloc"] = malloc
    print(json.dumps(_rounded(res)))


if __name__ == "__main__":
    main()
