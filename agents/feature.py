"""The predictor feature: a TorchRL transform that serves a frozen trajectory predictor's forecasts of
the surrounding vehicles to a policy as part of its observation.

The env stays unaware of any predictor. It offers, with ``neighbour_inputs=K``
(:class:`envs.intersection_env.IntersectionConfig`), each of the K nearest vehicles' own prediction
inputs, built by the same code as the datasets' instances (:func:`envs.instances.target_inputs`);
:class:`PredictionFeature` reads only those observation entries (never the env), so it works on a
single env, a batched env and inside multi-process or Ray collectors alike. Adding or removing the
transform switches the feature on or off.

Output, under ``out_key`` (default ``"forecast"``), for an env of batch shape ``*B``:

* ``traj`` ``[*B, K, m, F, 2]`` float32: the m most probable modes of each vehicle, positions at
  t = dt ... F dt, **in the ego's frame** (m; +y ahead of the ego, +x to its right);
* ``probs`` ``[*B, K, m]`` float32: their probabilities (zero in padding rows);
* ``mask`` ``[*B, K]`` bool: the row holds a forecast (a vehicle with a full history).
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from envs.config import RasterConfig
from predictor.interface import LearnedPredictor, Predictor

__all__ = ["PredictionFeature", "predictor_inputs", "to_ego_frame", "DEFAULT_GRID"]

#: the entries of ``obs["neighbour_inputs"]`` a predictor reads
INPUTS = ("history", "neighbours", "neighbour_mask", "neighbour_class", "raster")
#: the datasets' (M, N) grid of ``neighbour_cell`` (training.dataset.PredictionDataset's default)
DEFAULT_GRID = (28, 28)


def _load(predictor: Predictor | str | os.PathLike, device: str | torch.device) -> Predictor:
    if isinstance(predictor, Predictor):
        return predictor
    from training.checkpoint import load_predictor

    return load_predictor(predictor, device=device)


def predictor_inputs(inputs: dict[str, torch.Tensor], raster: RasterConfig, grid: tuple[int, int],
                     with_raster: bool) -> dict[str, torch.Tensor]:
    """A predictor batch (the keys and dtypes :class:`training.dataset.PredictionDataset` yields)
    from rows of ``obs["neighbour_inputs"]`` stacked on one leading dimension."""
    from training.dataset import grid_cells

    nb = inputs["neighbours"].float()
    cls = inputs["neighbour_class"].long()
    cells = torch.from_numpy(grid_cells(nb[:, :, -1, :2].cpu().numpy(), raster, grid)).to(nb.device)
    cells = torch.where((cls >= 0)[..., None], cells, torch.full_like(cells, -1))
    batch = {"history": inputs["history"].float(), "neighbours": nb, "neighbour_mask": inputs["neighbour_mask"].bool(),
             "neighbour_class": cls, "neighbour_cell": cells}
    if with_raster:
        batch["raster"] = inputs["raster"]
    return batch


def to_ego_frame(traj: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Points ``traj`` [n, ..., 2] in the target frames of n vehicles whose poses in the ego frame
    are ``pose`` [n, 3] = (x, y, heading relative to the ego's) to the ego frame."""
    x, y, dh = (pose[:, i].reshape(-1, *([1] * (traj.ndim - 2))) for i in range(3))
    c, s = torch.cos(dh), torch.sin(dh)
    tx, ty = traj[..., 0], traj[..., 1]
    # a vehicle turned by dh (counter-clockwise) from the ego has its right axis at (cos, sin) and its
    # forward axis at (-sin, cos) in the ego frame (x right, y forward)
    return torch.stack((x + tx * c - ty * s, y + tx * s + ty * c), -1)


class PredictionFeature(Transform):
    """Appends a frozen predictor's forecasts of the surrounding vehicles to the observation.

    ``predictor``: a :class:`~predictor.interface.Predictor`, or a run folder or name that
    :func:`training.checkpoint.load_predictor` reads (any project checkpoint: MHA-JAM or a
    baseline; ``"cv"`` serves constant velocity). ``top_m``: modes kept per vehicle, most probable
    first. ``in_key``: the env's ``neighbour_inputs`` entry. ``device``: where the predictor runs.
    ``bf16``: run it under bf16 autocast (only where it was benchmarked so). ``grid``: the (M, N)
    grid of ``neighbour_cell`` (default: the model's ``config.grid``, else the datasets' 28 x 28).

    Every valid row of every env in the batch goes through **one** predictor call, under
    ``no_grad``. The env's raster must be drawn as the predictor's training rasters were: build the
    env with :func:`agents.rl.make_env`, which sets ``world.raster`` from the checkpoint; a raster of
    another shape is refused when the specs are built.
    """

    def __init__(self, predictor: Predictor | str | os.PathLike, *, top_m: int = 3, in_key: str = "neighbour_inputs",
                 out_key: str = "forecast", device: str | torch.device = "cpu", bf16: bool = False,
                 grid: tuple[int, int] | None = None):
        if not isinstance(top_m, int) or isinstance(top_m, bool) or top_m < 1:
            raise ValueError(f"PredictionFeature: top_m must be an int >= 1, got {top_m!r}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.predictor = _load(predictor, device)
        self.in_key, self.out_key, self.bf16 = in_key, out_key, bool(bf16)
        model = getattr(self.predictor, "model", None)
        self.grid = tuple(grid if grid is not None else getattr(getattr(model, "config", None), "grid", DEFAULT_GRID))
        self.raster_config = RasterConfig.from_dict(self.predictor.raster or {})
        self._shape: tuple[int, int, int] | None = None  # (m, F, K) once known
        self.top_m = top_m
        if isinstance(self.predictor, LearnedPredictor):
            self.predictor = self.predictor.frozen()  # its own eval copy, BatchNorm folded

    # ----------------------------------------------------------------------------------------
    def _forecast(self, rows: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-m trajectories [n, m, F, 2] (target frames) and probabilities [n, m] of n rows."""
        batch = predictor_inputs(rows, self.raster_config, self.grid, self.predictor.needs_raster)
        dev = self.predictor.device
        amp = torch.autocast(dev.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
        with torch.no_grad(), amp:
            out = self.predictor.predict_top(batch, self.top_m)  # [n, m, F, 2], most probable first
        traj, probs = out["traj"], out["probs"]
        m = traj.shape[1]
        if m < self.top_m:  # fewer modes than asked: zero-probability padding
            pad = self.top_m - m
            traj = torch.cat((traj, traj.new_zeros(traj.shape[0], pad, *traj.shape[2:])), 1)
            probs = torch.cat((probs, probs.new_zeros(probs.shape[0], pad)), 1)
        return traj.float(), probs.float()

    def _call(self, td: TensorDictBase, envs: torch.Tensor | None = None) -> TensorDictBase:
        """``envs``: a [*B] mask of the envs whose forecasts are needed (None: all)."""
        inp = td.get(self.in_key)
        valid = inp.get("valid").bool()  # [*B, K]
        bshape = valid.shape
        need = valid if envs is None else valid & envs.reshape(*bshape[:-1], 1).to(valid.device)
        row = {k: inp.get(k).shape[len(bshape):] for k in (*INPUTS, "pose")}  # one row's shapes
        if self._shape is None:  # called before the specs were built
            self._check_raster(tuple(row["raster"][-2:]))
            F = self._steps({k: torch.zeros((1, *row[k]), dtype=inp.get(k).dtype) for k in INPUTS})
            self._shape = (self.top_m, F, bshape[-1])
        m, F = self.top_m, self._shape[1]
        flat = need.reshape(-1)
        n_all, dev = flat.numel(), valid.device
        traj_all = torch.zeros((n_all, m, F, 2), dtype=torch.float32, device=dev)
        probs_all = torch.zeros((n_all, m), dtype=torch.float32, device=dev)
        idx = flat.nonzero().squeeze(-1)
        if idx.numel():
            rows = {k: inp.get(k).reshape(n_all, *row[k])[idx] for k in row}
            traj, probs = self._forecast(rows)
            traj_all[idx] = to_ego_frame(traj, rows["pose"].to(traj.device).float()).to(dev)
            probs_all[idx] = probs.to(dev)
        td.set((self.out_key, "traj"), traj_all.reshape(*bshape, m, F, 2))
        td.set((self.out_key, "probs"), probs_all.reshape(*bshape, m))
        td.set((self.out_key, "mask"), valid)
        return td

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # a partial reset keeps the other envs' entries from ``tensordict`` (TorchRL merges the reset
        # data where "_reset" is set), so only the envs being reset are forecast (their "mask" still
        # says which rows hold a vehicle)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None and reset.numel() and not bool(reset.all()):
            bs = tensordict_reset.get(self.in_key).get("valid").shape[:-1]
            return self._call(tensordict_reset, reset.reshape(*bs, -1).any(-1))
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.in_key not in observation_spec.keys():
            raise KeyError(f"PredictionFeature: the env's observation has no {self.in_key!r} entry; build the env "
                           f"with neighbour_inputs=K > 0 (IntersectionConfig), e.g. through agents.rl.make_env")
        inp = observation_spec[self.in_key]
        bs = observation_spec.shape
        K = int(inp["valid"].shape[-1])
        self._check_raster(tuple(inp["raster"].shape[-2:]))
        F = self._horizon_from(inp, bs)
        self._shape = (self.top_m, F, K)
        dev = observation_spec.device
        observation_spec[self.out_key] = Composite(
            traj=Unbounded((*bs, K, self.top_m, F, 2), dtype=torch.float32, device=dev),
            probs=Bounded(0.0, 1.0, (*bs, K, self.top_m), dtype=torch.float32, device=dev),
            mask=Bounded(0, 1, (*bs, K), dtype=torch.bool, device=dev),
            shape=bs, device=dev)
        return observation_spec

    def _check_raster(self, got: tuple[int, ...]) -> None:
        want = (self.raster_config.height, self.raster_config.width)
        if self.predictor.needs_raster and got != want:
            raise ValueError(f"PredictionFeature: the env draws {got[0]}x{got[1]} rasters, the predictor "
                             f"{self.predictor.name!r} was trained on {want[0]}x{want[1]} "
                             f"(set the env's world.raster from the checkpoint: agents.rl.make_env does)")

    def _horizon_from(self, inp: Composite, bs: torch.Size) -> int:
        nb = len(bs) + 1  # batch dims and K
        return self._steps({k: torch.zeros((1, *inp[k].shape[nb:]), dtype=inp[k].dtype) for k in INPUTS})

    def _steps(self, rows: dict[str, torch.Tensor]) -> int:
        """F, the predictor's future steps, from one call on a blank row (no neighbours)."""
        rows["neighbour_class"] = rows["neighbour_class"] - 1
        traj, _ = self._forecast(rows)
        return int(traj.shape[2])

    def __repr__(self) -> str:
        return f"{type(self).__name__}(predictor={self.predictor!r}, top_m={self.top_m}, grid={self.grid})"


def describe(feature: PredictionFeature) -> dict[str, Any]:
    """What a run records about its feature (for the run's config and checks on resume)."""
    p = feature.predictor
    return {"predictor": p.name, "run": str(getattr(p, "run", "") or ""), "top_m": feature.top_m,
            "grid": list(feature.grid), "bf16": feature.bf16}

