"""MHA-JAM (Messaoud et al. 2020): multi-head attention over a joint agent-map representation, one
attention head per predicted mode, and its ablation variants.

Pipeline (paper Section III; shapes for batch B, history T, neighbours N, grid (M, N) with S = M N
cells, L modes, F future steps):

1. **Trajectory encoder**: every state (x, y, v, a, yaw_rate) -> fully connected layer to 32
   (LeakyReLU 0.1, as in the authors' earlier CS-LSTM code) -> one 64-unit LSTM shared by the target
   and every neighbour. A neighbour's invalid history steps (``neighbour_mask`` false) are skipped
   (valid steps moved to the front of the row, state read after the last one: exact for any pattern
   of gaps); a neighbour counts when its
   ``neighbour_class >= 0``, its ``neighbour_cell`` is set and it is valid at t_pred. Only counted
   neighbours are encoded (rows gathered first), so zero neighbours cost nothing and work.
2. **Map encoder**: :class:`~predictor.backbone.RasterBackbone` -> [B, C_m, h, w], resampled to the
   grid (M, N) when it differs (:func:`resample_to_grid`): bilinear (``align_corners=False``, so
   cell centres of both grids align over the same interaction space) when upsampling, adaptive
   average pooling when downsampling. The resampling is a fixed linear map U [M N, h w]
   (:func:`resampling_matrix`), folded into the attention (4), so the resampled map is never built.
   The ``light`` default makes 7x7 from the 100x100 0.5 m/px raster, upsampled to 28x28; the
   ``paper`` config (:meth:`MHAJAMConfig.paper`) resizes the 500x500 0.1 m/px raster to
   224x224 (``input_size``; area interpolation, an anti-aliased downscale) and cuts ResNet-50 after
   conv3_x: 28x28x512, the paper's map, no resampling.
3. **Social tensor**: each counted neighbour's encoder state at t_pred is added into its cell of the
   dataset's (M, N) grid (row 0 farthest ahead, as the raster; the dataset's ``grid`` must equal
   ``MHAJAMConfig.grid``). Several agents in one cell are **summed** (order-independent and
   deterministic, and it keeps the representation linear in each agent; "last" would depend on the
   neighbour order). Concatenated with the map features along channels: the joint representation
   [B, S, 64 + C_m], kept as cells x channels (channels-last: the CNN's channels_last output
   flattens to it without a copy; the concatenation itself is never materialised, see 4). The social
   block is held sparse (:class:`SparseCells`: the K counted neighbours' states and their cells),
   since at most 24 of the 784 cells of a sample hold an agent.
4. **Attention** (:class:`GridAttention`): L heads, d = 64. Query ``Q_l = theta_l(h_T)``; keys and
   values are 1x1 convolutions of the joint tensor (a 1x1 convolution is a per-cell linear map, held
   as ``nn.Linear`` over the channels); ``alpha_l = softmax_cells(Q_l K_l / sqrt d)``; ``A_l = sum
   alpha_l V_l``; ``z_l = [h_T, A_l]``. Computed by the exact restructuring: ``Q_l . (W_k F + b_k) =
   (W_k^T Q_l) . F + Q_l . b_k``, and the last term is the same in every cell, so it drops out of the
   softmax: the logits are one matmul of the per-head channel vector ``u_l = W_k^T Q_l / sqrt d`` with
   the joint tensor; and ``sum alpha (W_v F + b_v) = W_v (sum alpha F) + b_v`` since alpha sums to
   1: the value projection is applied to L weighted channel sums instead of to S cells. For the
   default grid this removes the two [B, S, L d] projections (for the paper config 2 x 15 GMAC a
   batch of 32). :meth:`GridAttention.reference` is the paper's formulation, kept for the tests.
   The channel blocks (social, map) are given separately, so no concatenated tensor is built, and
   the map block stays on the CNN's h x w cells: its logits are resampled (U times the coarse
   logits) and the weights pulled back (U^T alpha), exactly the attention over U F_m.
5. **Decoder**: one 128-unit LSTM shared by all modes, run once over B x L rows (no loop over modes)
   with input z_l at every step (on the CPU :func:`predictor.const_lstm.const_input_lstm`, which
   projects the constant input once; the fused ``nn.LSTM`` elsewhere); a fully connected
   layer gives per step (mu_x, mu_y, sigma_x, sigma_y, rho) (:func:`predictor.losses.gaussian_params`).
   In training without the off-road term the loss's gradient reaches one mode per sample (L_reg is
   the min over modes, L_cl reads the logits only), so the decoder runs all B L rows without
   keeping activations and back-propagates only the rows that get a gradient (``sparse_rows`` of
   :func:`~predictor.const_lstm.const_input_lstm`: the same values and gradients).
   ``decoder="mlp"`` (not the paper's) replaces it with one shared two-layer perceptron from z_l to
   all steps' parameters at once (see :attr:`MHAJAMConfig.decoder` for why).
6. **Mode probabilities**: the L contexts z_l concatenated -> FC (``hidden``) -> ReLU -> FC (L) ->
   softmax (``classifier_norm="batch"``, not the paper's: a batch normalisation without affine
   parameters first; see :attr:`MHAJAMConfig.classifier_norm`).

Output: ``{"traj": [B, L, F, 2], "logits": [B, L], "probs": [B, L], "gauss": [B, L, F, 5],
"attention": [B, L, M, N]}`` (MHA-SAM: ``attention`` is the map attention, ``attention_agents`` the
agents'). Loss (:meth:`MHAJAM.loss`): ``L_reg + cls_weight L_cl + offroad_weight L_or``.

Variants (``context`` / ``joint_heads``, fixed per registered name): ``mha-jam`` (joint), ``mha-a``
(agents only: social tensor, no CNN), ``mha-m`` (map only: no neighbours encoded), ``mha-sam``
(separate attention over agents and map, z_l = [h_T, A_l^agents, A_l^map]), ``mha-jah`` (a fully
connected layer mixes all heads' outputs into every mode's context), ``mha-jam-offroad`` (mha-jam
with ``offroad_weight`` 1).

bf16: :func:`probe_bf16` measures matmul GFLOP/s in fp32 and bf16 and says whether autocast pays on
this machine (it does with AMX, it costs 4x without); the Gaussian parameters, the attention
softmax and the loss are float32 either way.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
from dataclasses import dataclass, field, replace
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import BackboneConfig, RasterBackbone
from .config_base import ConfigBase
from .config_base import fail as _fail
from .const_lstm import const_input_lstm
from .losses import BEST_MODES, best_mode_losses, gaussian_params, offroad_distance

__all__ = ["counted_neighbours", "MHAJAMConfig", "MHAAConfig", "MHAMConfig", "MHASAMConfig", "MHAJAHConfig",
           "MHAJAMOffroadConfig", "MHAJAM", "GridAttention", "VARIANTS", "PAPER_OVERRIDES", "probe_bf16",
           "social_tensor", "SparseCells", "resample_to_grid", "resampling_matrix", "SCENE_CHANNELS",
           "STATE_SCALE"]

_CONTEXTS = ("joint", "agents", "map", "separate")
_DECODERS = ("lstm", "mlp")
_CLASSIFIER_NORMS = ("none", "batch")
_MAP_LAYERS = ("all", "scene")
#: the raster's static scene channels come first (``envs.raster.CHANNELS``: drivable, lane
#: direction, crosswalk, sidewalk, vehicle and pedestrian signals; then target, vehicles,
#: pedestrians); a test checks this against ``envs.raster``, which predictor/ does not import
SCENE_CHANNELS = 6

#: :attr:`MHAJAMConfig.state_scale` that brings the states (x, y in m, v in m/s, a in m/s^2, yaw rate in
#: rad/s) to order one on the ``nuscenes`` preset (its training split's standard deviations: x 12, y 15
#: m for the neighbours, v 3, a 1, yaw rate 0.15)
STATE_SCALE = (10.0, 10.0, 5.0, 1.0, 0.2)

#: model-config overrides that give the paper's setup (use with a 0.1 m/px dataset raster:
#: ``TrainConfig.raster = {"meters_per_pixel": 0.1}``)
PAPER_OVERRIDES = {"backbone": {"kind": "resnet50", "resnet_stages": 2}, "input_size": (224, 224), "modes": 16}


@dataclass(frozen=True)
class MHAJAMConfig(ConfigBase):
    """MHA-JAM (``mha-jam``; each variant's config subclasses this one and fixes ``context`` /
    ``joint_heads``). Defaults: the paper's sizes with the CPU ``light`` backbone; :meth:`paper`
    gives the paper's ResNet-50 trunk (conv3_x) on 224x224."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    """The raster CNN (map encoder). Not built for ``context='agents'``."""
    modes: int = 16
    """L: attention heads = predicted modes (paper: 16)."""
    head_dim: int = 64
    """d: size of each head's query, keys and values (paper: 64)."""
    embed_dim: int = 32
    """State embedding size (paper: 32)."""
    encoder_hidden: int = 64
    """Trajectory encoder LSTM units (paper: 64)."""
    decoder: str = "lstm"
    """``lstm``: the paper's decoder, one LSTM shared by all modes with z_l as its input at every
    step, and a fully connected layer per step. ``mlp``: not the paper's; one shared two-layer
    perceptron (``decoder_hidden`` ReLU units) maps z_l to all future steps at once, as MTP's head
    does. The paper's decoder learns slowly here: in the short ``val`` runs of ``cls_weight`` (800
    steps of 32; minADE_1 / 5 / 10) it gives 3.72 / 1.99 / 1.31, ``mlp`` (256 units) 3.42 / 1.42 /
    1.25 at 1.3x the training speed; a forget-gate bias of 1 in the LSTM and per-step offsets
    summed into positions did not close the gap. Trained 8 epochs on the ``nuscenes`` preset, best
    validation minADE_5 1.273 (``lstm``) against 0.982 (``mlp``); MTP's is 0.935
    (``results/nuscenes``). Trained 12, ``mha-jam-offroad`` with ``mlp`` reaches 0.935 against MTP's
    0.937 and is the best learned model on 9 of the 11 ``test`` metrics (``results/nuscenes/epochs12``)."""
    decoder_hidden: int = 128
    """Decoder LSTM units (paper: 128), or the width of the ``mlp`` decoder's hidden layer."""
    hidden: int = 256
    """Width of the first of the two fully connected layers of the mode probabilities."""
    classifier_norm: str = "none"
    """``none``: the paper's mode classifier, two fully connected layers over the concatenated z_l.
    ``batch``: a batch normalisation without learnt scale or shift (``nn.BatchNorm1d(affine=False)``;
    batch statistics in training, running ones in evaluation) standardises each of the L zdim inputs
    first. Not the paper's. Why: jointly trained, the classifier's ReLU units die (198 of 256 never
    active on ``val`` after the 20 epochs of ``results/nuscenes/default20-scaled``), and most of them
    die in the first tens of steps (in 800-step runs of the scaled default config, dead units of
    256 on 1,070 ``val`` instances: 38 at initialisation, 121 after 25 steps, 193 after 800). The
    input z varies little across samples next to how much its common part moves while the
    encoder and the attention learn, so a unit whose pre-activation drifts negative for every
    sample gets no gradient again. A slower first layer (Adam lr x1/16) left 141 dead at step 800,
    a LayerNorm 233, a LeakyReLU 190; with ``batch``, none is dead from step 50 on and the ``val``
    L_cl at step 800 is 2.08 against 2.52 (``scripts/classifier_units.py``). Trained 20 epochs
    (states scaled), no unit is dead at the end, the best ``val`` minADE_5 is 0.938 against 1.018
    with the paper's classifier, and the run is the best learned model on 9 of the 11 ``test``
    metrics and 10 of 11 on ``test_unseen`` without any refit (``results/nuscenes/classifier-norm``)."""
    future_steps: int = 12
    """Future positions per mode (6 s at 2 Hz)."""
    grid: tuple[int, int] = (28, 28)
    """(M, N) of the attention grid; must equal the dataset's ``grid`` (its ``neighbour_cell``)."""
    input_size: tuple[int, int] | None = None
    """Resize the raster to (H, W) before the CNN (area interpolation); None: as it comes."""
    context: str = "joint"
    """joint (MHA-JAM), agents (MHA-A), map (MHA-M) or separate (MHA-SAM)."""
    joint_heads: bool = False
    """MHA-JAM (JAH): a fully connected layer mixes all heads' outputs for every mode."""
    sigma_min: float = 0.5
    """Floor of the predicted standard deviations (m). Tuned on ``val`` with ``cls_weight`` (see
    there): at 0.05 the winner-take-all NLL pays most of its gradient for shrinking the winning
    mode's sigmas (the training loss runs to -9 while the means lag), and which mode wins depends on
    those sigmas as much as on its distance to the ground truth."""
    output_scale_m: float = 10.0
    """Positions and standard deviations are predicted in units of this many metres (the decoder's
    bounded LSTM states then reach a 6 s future of 50 m with weights of order one; at 1 the means of
    a single batch barely fit in hundreds of steps while the NLL inflates the sigmas instead)."""
    rho_limit: float = 0.99
    """rho = rho_limit * tanh(.) so |rho| < 1 strictly."""
    cls_weight: float = 30.0
    """lambda_cl (the paper: "empirically determined"). L_reg sums a per-step NLL over the horizon
    (tens of nats early on), so at 1 the mode classifier gets a small share of the gradient and
    the most probable modes are poor. Chosen on ``val`` (short runs, 800 steps of 32, 1,280 val
    instances; minADE_1 / minADE_5 / minADE_10): sigma_min 0.05 and lambda_cl 1: 5.39 / 2.77 / 2.22;
    0.5 and 1: 4.62 / 2.12 / 1.60; 0.5 and 10: 4.02 / 2.22 / 1.47; 0.5 and 30: 3.72 / 1.99 / 1.31
    (MTP in the same budget: 3.88 / 1.84 / 1.71); 0.5 and 100 was behind 30 at every epoch it ran.
    With ``decoder="mlp"`` (256 units): 10: 3.59 / 1.44 / 1.30; 30: 3.42 / 1.42 / 1.25; 100: 3.34 /
    1.55 / 1.41."""
    best_mode: str = "nll"
    """How the mode l* that L_reg trains and L_cl targets is chosen (:func:`predictor.losses.best_mode_losses`
    ``select``): ``nll``, the paper's, the mode of least NLL; ``ade``, MTP's (not the paper's), the
    mode whose means lie closest to the ground truth on average. ``ade`` did not rank the modes
    better in the short ``val`` runs of ``cls_weight`` (minADE_1 / 5 / 10): with the ``mlp`` decoder
    3.58 / 1.51 / 1.06 against 3.42 / 1.42 / 1.25 for ``nll``; with the paper's decoder 4.12 / 2.00 /
    1.33 against 3.72 / 1.99 / 1.31. It spreads the modes (minADE_10 falls) but the most probable
    ones get worse. ``fde``: the mode whose last mean is closest to the ground truth's endpoint."""
    offroad_weight: float = 0.0
    """lambda_or (0: the off-road term is reported but not trained on)."""
    map_coordinates: bool = False
    """Append each map cell's centre (x, y in [-1, 1] over the interaction space) to its features,
    as CoordConv does, so keys and values know where a cell is: the attention's weighted sum
    otherwise keeps what the attended cells hold but not where they are (the paper adds nothing;
    off by default). In the short ``val`` runs of ``cls_weight`` it did not help: minADE_1 / 5 / 10
    3.95 / 2.30 / 1.56 against 3.72 / 1.99 / 1.31 without."""
    regression_warmup_steps: int = 0
    """For the first this many training steps, L_reg and l* use unit sigmas (rho 0) instead of the
    predicted ones (:func:`predictor.losses.best_mode_losses` ``unit_sigma``): a squared-error
    warm-up of the means before the full NLL, as the authors' earlier CS-LSTM (Deo and Trivedi
    2018) pretrains with MSE. Under the NLL a mean's gradient is scaled by 1/sigma^2, so while the
    sigmas are still wide the means learn slowly. 0: the NLL from the first step. The step count is
    a buffer of the model (``trained_steps``, only when this is > 0), so resume continues it; only
    training-mode loss calls with gradients count, and evaluation always reports the full NLL.
    In the short ``val`` runs of ``cls_weight`` a warm-up of 200 of the 800 steps made no
    difference: minADE_1 / 5 / 10 3.97 / 1.95 / 1.28 against 3.72 / 1.99 / 1.31 without."""
    query_init_std: float | None = None
    """Initialise the attention's query layer theta_l with normal weights of this standard deviation
    (None: PyTorch's default, uniform with bound 1/sqrt(64)). The paper gives no initialisation.
    With the default, the target's LSTM state (norm ~1 over 64 units) gives queries of ~0.07 per
    unit, and the attention logits start with a standard deviation of ~0.03 across the cells
    (measured in train mode on ``val``): every head attends uniformly and the 16 modes start ~0.5 m
    apart, a saddle of the bilinear query-key form that the training leaves slowly (after 8 epochs
    the attention's entropy is still 6.25 nats against 6.66 for uniform). Sharper from the start
    did not help: 2.0 (entropy 6.45 at initialisation) gave minADE_1 / 5 / 10 3.77 / 2.07 / 1.50 in
    the short ``val`` runs of ``cls_weight``, against 3.72 / 1.99 / 1.31 with the default. 4.0 at 4
    epochs (``results/nuscenes/agents/query-init-4epochs/``, one seed) makes the attention select,
    67 effective cells of 784 against 688 after training, but is better on only 3 of 11 ``val``
    metrics (minADE_5 1.22 against 1.37, minADE_1 3.69 against 3.35)."""
    state_scale: tuple[float, float, float, float, float] | None = None
    """Divide each state (x, y, v, a, yaw_rate) by these five positive numbers before the trajectory
    encoder's embedding (None: as they come, the paper's setting and that of the unscaled results). The
    states are in metres, m/s, m/s^2 and rad/s: on the ``nuscenes`` preset's training split the
    neighbours' x and y have standard deviations of 12 and 15 m (up to 65 m), against 0.7 and 5 m
    for the target, and the LSTM shared by both sees them through one embedding. At PyTorch's default
    initialisation, 10% of the input parts of the gate pre-activations of the neighbours lie beyond
    +-3 (the sigmoid's flat ends; 0.2% for the target; measured on 2,000 training instances, 6,165
    neighbours, 3 seeds). ``(10, 10, 5, 1, 0.2)`` (:data:`STATE_SCALE`) brings every feature to order
    one (none beyond +-3). The function the model can represent is the same either way (the scale
    folds into the embedding's weights); what changes is where training starts and, under Adam, how
    far each step moves each feature's weights."""
    extent_m: tuple[float, float, float] = (40.0, 10.0, 25.0)
    """(ahead, behind, side) of the raster in m, to read the distance map (must be the dataset's)."""
    map_layers: str = "all"
    """Which raster channels the map encoder reads. ``all``: every channel (``backbone.in_channels``),
    the agents' boxes with their faded history included, as MTP reads them. ``scene``: the paper's
    map, the static scene only (its Section III: "road geometry, drivable area, lane structure and
    direction of motion along each lane, locations of sidewalks and crosswalks"), here the first
    :data:`SCENE_CHANNELS` channels (drivable, lane direction, crosswalk, sidewalk and the two
    signal layers); the agents then reach the model only through the social tensor, and MHA-M sees
    no agent at all, as the paper's cue ablation means it to. Every committed result was trained
    with ``all`` except the ablation pages with ``scene`` in their names
    (``results/nuscenes/ablation-*-scene*``: 2, 4 and 8 epochs, the 4-epoch ones also with scaled
    states and ``classifier_norm``, their heads sweeps included) and the 4-epoch runs of
    ``results/nuscenes/agents/query-init-4epochs/``: at 2 epochs ``scene`` widened MHA-JAM's
    minADE_5 lead over MHA-M from 0.04 to 0.12 m but left the number of metrics it leads on
    unchanged; at 4 epochs MHA-M, without any agent, led on 9 of 11. The default stays ``all``."""

    _nested: ClassVar[dict[str, type]] = {"backbone": BackboneConfig}
    #: fields each registered variant fixes (name -> value); this class is mha-jam's config, the
    #: variants subclass it
    _fixed: ClassVar[dict[str, object]] = {"context": "joint", "joint_heads": False}

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if isinstance(self.backbone, dict):
            object.__setattr__(self, "backbone", BackboneConfig.from_dict(self.backbone))
        if not isinstance(self.backbone, BackboneConfig):
            _fail(cn, "backbone", f"must be a BackboneConfig or dict, got {type(self.backbone).__name__}")
        for n in ("modes", "head_dim", "embed_dim", "encoder_hidden", "decoder_hidden", "hidden", "future_steps"):
            self._int_range(n, 1)
        for n, optional in (("grid", False), ("input_size", True)):
            v = getattr(self, n)
            if v is None and optional:
                continue
            ok = isinstance(v, (tuple, list)) and len(v) == 2 and all(
                isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)
            if not ok:
                _fail(cn, n, f"must be two positive integers, got {v!r}")
            object.__setattr__(self, n, (int(v[0]), int(v[1])))
        if self.classifier_norm not in _CLASSIFIER_NORMS:
            _fail(cn, "classifier_norm", f"{self.classifier_norm!r} is not one of {', '.join(_CLASSIFIER_NORMS)}")
        if self.decoder not in _DECODERS:
            _fail(cn, "decoder", f"{self.decoder!r} is not one of {', '.join(_DECODERS)}")
        if self.best_mode not in BEST_MODES:
            _fail(cn, "best_mode", f"{self.best_mode!r} is not one of {', '.join(BEST_MODES)}")
        if self.context not in _CONTEXTS:
            _fail(cn, "context", f"{self.context!r} is not one of {', '.join(_CONTEXTS)}")
        for n in ("joint_heads", "map_coordinates"):
            if not isinstance(getattr(self, n), bool):
                _fail(cn, n, f"must be true or false, got {getattr(self, n)!r}")
        self._positive("sigma_min", "output_scale_m")
        self._range("rho_limit", 0.0, 1.0)
        if self.rho_limit >= 1.0:
            _fail(cn, "rho_limit", "must be below 1 (|rho| < 1 strictly)")
        self._nonneg("cls_weight", "offroad_weight")
        self._int_range("regression_warmup_steps", 0)
        if self.query_init_std is not None:
            self._positive("query_init_std")
        sc = self.state_scale
        if sc is not None:
            if not (isinstance(sc, (tuple, list)) and len(sc) == 5 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
                    for x in sc)):
                _fail(cn, "state_scale", f"must be None or five positive numbers (x, y, v, a, yaw_rate), got {sc!r}")
            object.__setattr__(self, "state_scale", tuple(float(x) for x in sc))
        e = self.extent_m
        if not (isinstance(e, (tuple, list)) and len(e) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in e)
                and e[0] > 0 and e[1] >= 0 and e[2] > 0 and e[0] + e[1] > 0):
            _fail(cn, "extent_m", f"must be (ahead > 0, behind >= 0, side > 0) in m, got {e!r}")
        object.__setattr__(self, "extent_m", tuple(float(x) for x in e))
        if self.map_layers not in _MAP_LAYERS:
            _fail(cn, "map_layers", f"{self.map_layers!r} is not one of {', '.join(_MAP_LAYERS)}")
        if self.map_layers == "scene" and self.backbone.in_channels <= SCENE_CHANNELS:
            _fail(cn, "map_layers", f"'scene' reads the first {SCENE_CHANNELS} of the raster's channels, but "
                  f"backbone.in_channels is {self.backbone.in_channels}: a raster with agent channels has 9")
        for n, v in self._fixed.items():
            if getattr(self, n) != v:
                _fail(cn, n, f"is {v!r} in this variant (got {getattr(self, n)!r}); choose the model whose "
                      f"variant you mean (mha-jam, mha-a, mha-m, mha-sam, mha-jah, mha-jam-offroad)")

    @classmethod
    def paper(cls, **overrides):
        """The paper's setup: ResNet-50 trunk cut after conv3_x, the 0.1 m/px 500x500 raster resized
        to 224x224 (so the map is 28x28x512, the paper's), L = 16, d = 64. The dataset must be
        rasterised at 0.1 m/px (the resize works from any size, but the paper's input is that)."""
        return cls.from_dict({**PAPER_OVERRIDES, **overrides})


@dataclass(frozen=True)
class MHAAConfig(MHAJAMConfig):
    """MHA-A: attention over the social tensor only (no map, no CNN)."""

    context: str = "agents"
    _fixed: ClassVar[dict[str, object]] = {"context": "agents", "joint_heads": False}


@dataclass(frozen=True)
class MHAMConfig(MHAJAMConfig):
    """MHA-M: attention over the map features only (neighbours not encoded)."""

    context: str = "map"
    _fixed: ClassVar[dict[str, object]] = {"context": "map", "joint_heads": False}


@dataclass(frozen=True)
class MHASAMConfig(MHAJAMConfig):
    """MHA-SAM: separate attention over agents and over the map, outputs concatenated."""

    context: str = "separate"
    _fixed: ClassVar[dict[str, object]] = {"context": "separate", "joint_heads": False}


@dataclass(frozen=True)
class MHAJAHConfig(MHAJAMConfig):
    """MHA-JAM (JAH): joint representation, every mode from a learnt mix of all heads."""

    joint_heads: bool = True
    _fixed: ClassVar[dict[str, object]] = {"context": "joint", "joint_heads": True}


@dataclass(frozen=True)
class MHAJAMOffroadConfig(MHAJAMConfig):
    """MHA-JAM (off-road): trained with the off-road loss (lambda_or = 1; the paper reports no value)."""

    offroad_weight: float = 1.0
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.offroad_weight <= 0:
            _fail(type(self).__name__, "offroad_weight", "must be > 0 in mha-jam-offroad (use mha-jam for 0)")


# ------------------------------------------------------------------------------------------------
class SparseCells:
    """A channel block that is zero except at a few cells: ``values`` [K, C] of K agents, agent k in
    sample ``batch[k]`` at flat cell ``cell[k]`` (row-major, 0..S-1) of ``size`` samples x ``cells``
    cells; agents sharing a cell are summed. The social tensor as it is held for the attention:
    only the K agents' rows are touched, never the [B, S, C] tensor of mostly empty cells
    (:meth:`dense` builds that one, for :meth:`GridAttention.reference` and the tests)."""

    __slots__ = ("values", "batch", "cell", "size", "cells")

    def __init__(self, values: torch.Tensor, batch: torch.Tensor, cell: torch.Tensor, size: int, cells: int):
        if values.dim() != 2 or batch.shape != (values.shape[0],) or cell.shape != (values.shape[0],):
            raise ValueError(f"SparseCells: values must be [K, C] with batch and cell [K], got {tuple(values.shape)}, "
                             f"{tuple(batch.shape)}, {tuple(cell.shape)}")
        self.values, self.batch, self.cell, self.size, self.cells = values, batch, cell, int(size), int(cells)

    @classmethod
    def on_grid(cls, values: torch.Tensor, batch: torch.Tensor, cells: torch.Tensor, size: int,
                grid: tuple[int, int]) -> SparseCells:
        """From (row, col) cells [K, 2] of an (M, N) grid (widened to int64 first: an int8 / uint8
        cell would overflow M N, and be read as a mask by ``index_put``)."""
        M, N = grid
        cells = cells.long()
        return cls(values, batch, cells[:, 0] * N + cells[:, 1], size, M * N)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.size, self.cells, self.values.shape[1])

    def to(self, dtype: torch.dtype) -> SparseCells:
        return SparseCells(self.values.to(dtype), self.batch, self.cell, self.size, self.cells)

    def dense(self) -> torch.Tensor:
        """[size, cells, C] (empty cells 0)."""
        out = self.values.new_zeros(self.size * self.cells, self.values.shape[1])
        out.index_add_(0, self.batch * self.cells + self.cell, self.values)
        return out.view(self.size, self.cells, -1)


class GridAttention(nn.Module):
    """L-head attention of one query vector over S cells whose channels come in blocks.

    ``forward(query [B, Dq], blocks [[B, S, C_i] or SparseCells, ...]) -> (A [B, L, d], alpha [B, L, S])``,
    where the blocks are the channel groups of one representation (joint: social and map). Keys and
    values are per-cell linear maps (1x1 convolutions) of the concatenated channels."""

    def __init__(self, query_dim: int, channels: int, heads: int, head_dim: int):
        super().__init__()
        self.heads, self.head_dim, self.channels = heads, head_dim, channels
        self.query = nn.Linear(query_dim, heads * head_dim)
        # 1x1 convolutions over the cells; the key bias would add q_l . b_k,l to every cell of head l
        # alike, which the softmax cancels: it is left out (it would never receive a gradient)
        self.key = nn.Linear(channels, heads * head_dim, bias=False)
        self.value = nn.Linear(channels, heads * head_dim)

    def forward(self, query: torch.Tensor, blocks: list[torch.Tensor | SparseCells],
                resamplers: list[torch.Tensor | None] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``resamplers[i]``: None, or a fixed linear map ``U_i`` [S, S_i] taking block i from its own
        S_i cells to the S grid cells (the map's resampling, :func:`resampling_matrix`): the block's
        features on the grid are ``U_i F_i``, and since logits and weighted sums are linear in the
        features, ``u . (U F)_s = (U (F u))_s`` and ``sum_s alpha_s (U F)_s = (U^T alpha) . F``:
        the attention runs on the S_i coarse cells, the resampled tensor is never built. A
        :class:`SparseCells` block (the social tensor) is zero outside its agents' cells, so its
        logits are ``u . h_k`` scattered into the agents' cells (0 elsewhere) and its weighted sum
        is ``sum_k alpha_{cell_k} h_k``: K agents' rows instead of S cells."""
        L, d, C = self.heads, self.head_dim, self.channels
        B = query.shape[0]
        if sum(b.shape[-1] for b in blocks) != C:
            raise ValueError(f"GridAttention: blocks have {[b.shape[-1] for b in blocks]} channels, expected {C}")
        res = resamplers or [None] * len(blocks)
        for blk, U in zip(blocks, res, strict=True):
            if isinstance(blk, SparseCells) and U is not None:
                raise ValueError("GridAttention: a SparseCells block is on the grid already (no resampler)")
        q = self.query(query).view(B, L, d)
        # u_l = W_k,l^T q_l / sqrt(d): one channel vector per head
        u = torch.matmul(q.transpose(0, 1), self.key.weight.view(L, d, C)).transpose(0, 1) * (d ** -0.5)  # [B,L,C]
        logits, c0 = None, 0
        for blk, U in zip(blocks, res, strict=True):
            c1 = c0 + blk.shape[-1]
            if isinstance(blk, SparseCells):
                v = blk.values
                acc = torch.promote_types(v.dtype, torch.float32)  # scatters accumulate in fp32 even under bf16
                lk = torch.bmm(u[blk.batch, :, c0:c1].to(v.dtype), v[:, :, None])[..., 0]  # [K, L]: u_l . h_k
                logits = v.new_zeros(B, L, blk.cells, dtype=acc) if logits is None else logits.to(acc)
                # scattered into the agents' cells (accumulate: agents sharing a cell add up)
                logits = logits.transpose(1, 2).index_put((blk.batch, blk.cell), lk.to(acc),
                                                          accumulate=True).transpose(1, 2)
            else:
                part = torch.matmul(u[..., c0:c1].to(blk.dtype), blk.transpose(1, 2))  # [B, L, S_i]
                if U is not None:
                    part = torch.matmul(part, U.t().to(part.dtype))  # [B, L, S]
                logits = part if logits is None else logits + part.to(logits.dtype)
            c0 = c1
        alpha = (logits if logits.dtype in (torch.float32, torch.float64) else logits.float()).softmax(-1)
        gs = []
        for blk, U in zip(blocks, res, strict=True):
            if isinstance(blk, SparseCells):
                v = blk.values
                acc = torch.promote_types(v.dtype, torch.float32)
                ak = alpha.transpose(1, 2)[blk.batch, blk.cell].to(acc)  # [K, L]: each agent's cell's weight
                gs.append(v.new_zeros(B, L, v.shape[1], dtype=acc).index_add(
                    0, blk.batch, ak[:, :, None] * v.to(acc)[:, None, :]))
                continue
            a = alpha if U is None else torch.matmul(alpha, U.to(alpha.dtype))  # [B, L, S_i]
            gs.append(torch.matmul(a.to(blk.dtype), blk))  # [B, L, C_i]: sum_s alpha_l,s F_s
        dt = gs[0].dtype
        g = torch.cat([x.to(dt) for x in gs], -1) if len(gs) > 1 else gs[0]
        # A_l = W_v,l (sum_s alpha_l,s F_s) + b_v,l   (alpha sums to 1 over the cells)
        wv = self.value.weight.view(L, d, C)
        out = torch.matmul(g.transpose(0, 1), wv.transpose(1, 2).to(g.dtype)).transpose(0, 1)  # [B, L, d]
        return out + self.value.bias.view(L, d).to(out.dtype), alpha

    def reference(self, query: torch.Tensor, blocks: list[torch.Tensor | SparseCells],
                  resamplers: list[torch.Tensor | None] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's formulation, literally: the joint tensor F (resampled blocks concatenated,
        sparse ones made dense), K_l = phi_l(F), V_l = rho_l(F) for every cell, alpha_l =
        softmax(Q_l K_l^T / sqrt d)."""
        L, d = self.heads, self.head_dim
        res = resamplers or [None] * len(blocks)
        dense = [b.dense() if isinstance(b, SparseCells) else b for b in blocks]
        Fj = torch.cat([b if U is None else torch.matmul(U.to(b.dtype), b)
                        for b, U in zip(dense, res, strict=True)], -1)
        B, S, _ = Fj.shape
        Q = self.query(query).view(B, L, d)
        K = self.key(Fj).view(B, S, L, d)
        V = self.value(Fj).view(B, S, L, d)
        alpha = (torch.einsum("bld,bsld->bls", Q, K) / math.sqrt(d)).softmax(-1)
        return torch.einsum("bls,bsld->bld", alpha, V), alpha


def counted_neighbours(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """[B, N] bool: the neighbour slots MHA-JAM counts (the module docstring's rule): a class
    (``neighbour_class >= 0``), valid at t_pred and with a grid cell. The social tensor holds
    these; the probes of ``scripts/`` use the same rule."""
    cell = batch["neighbour_cell"]
    return (batch["neighbour_class"] >= 0) & batch["neighbour_mask"][..., -1] & (cell >= 0).all(-1)


def social_tensor(states: torch.Tensor, batch_index: torch.Tensor, cells: torch.Tensor, batch_size: int,
                  grid: tuple[int, int]) -> torch.Tensor:
    """Encoder states ``states`` [K, C] of K agents in samples ``batch_index`` [K] at grid cells
    ``cells`` [K, 2] (row, col) -> social tensor [B, M N, C] (cells row-major); agents sharing a
    cell are summed; empty cells are 0."""
    return SparseCells.on_grid(states, batch_index, cells, batch_size, grid).dense()


def resample_to_grid(fmap: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[B, C, h, w] -> [B, C, M, N] covering the same extent: unchanged when equal, bilinear
    (``align_corners=False``) along an upsampled axis, adaptive average pooling when both shrink."""
    h, w = fmap.shape[-2:]
    if (h, w) == tuple(grid):
        return fmap
    if h >= grid[0] and w >= grid[1]:
        return F.adaptive_avg_pool2d(fmap, grid)
    return F.interpolate(fmap, size=grid, mode="bilinear", align_corners=False)


def resampling_matrix(shape: tuple[int, int], grid: tuple[int, int], dtype: torch.dtype = torch.float32,
                      device: torch.device | str = "cpu") -> torch.Tensor | None:
    """The matrix U [M N, h w] of :func:`resample_to_grid` from ``shape`` (h, w) to ``grid`` (cells
    row-major): ``resample_to_grid(f) == (U @ f.flatten(2).mT).mT.view(...)``; None when equal."""
    if tuple(shape) == tuple(grid):
        return None
    h, w = shape
    eye = torch.eye(h * w, dtype=torch.float64).view(h * w, 1, h, w)
    return resample_to_grid(eye, grid).reshape(h * w, -1).t().contiguous().to(dtype=dtype, device=device)


class _Encoder(nn.Module):
    """FC embedding + LSTM over [R, T, 5] with a step mask [R, T] (False: the step is skipped);
    ``scale``: the states are divided by these five numbers first (:attr:`MHAJAMConfig.state_scale`)."""

    def __init__(self, embed: int, hidden: int, scale: tuple[float, ...] | None = None):
        super().__init__()
        self.embed = nn.Linear(5, embed)
        self.lstm = nn.LSTM(embed, hidden, batch_first=True)
        # not saved in the state dict: the config holds it (checkpoints without it keep loading)
        self.register_buffer("inv_scale", None if scale is None else 1.0 / torch.tensor(scale), persistent=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The state after each row's valid steps, [R, H] (0 for a row with none). Valid steps are
        moved to the front of their row (stable, so in order) and the fused ``nn.LSTM`` runs over
        the padded rows; its output at step ``n_valid - 1`` depends on those steps only: exactly the
        masked recurrence, whatever the pattern of gaps."""
        if self.inv_scale is not None:
            x = x * self.inv_scale.to(x.dtype)
        e = F.leaky_relu(self.embed(x), 0.1)
        if mask is None:
            return self.lstm(e)[1][0][0]
        R, T = mask.shape
        n = mask.sum(1)
        if bool((n == T).all()):
            return self.lstm(e)[1][0][0]
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
        e = e.gather(1, order[..., None].expand(-1, -1, e.shape[-1]))
        out = self.lstm(e)[0]
        h = out[torch.arange(R, device=x.device), (n - 1).clamp(min=0)]
        return torch.where((n > 0)[:, None], h, torch.zeros_like(h))


class _Standardize(nn.BatchNorm1d):
    """Batch normalisation of [B, C] without learnt scale or shift (:attr:`MHAJAMConfig.classifier_norm`),
    whose training-mode forward falls back to the running statistics (without updating them) for a
    batch of one sample, which has no batch variance: ``nn.BatchNorm1d`` raises there, and an
    epoch's last batch, or the RL feature's single vehicle, can be one sample."""

    def __init__(self, channels: int):
        super().__init__(channels, affine=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] == 1:
            return F.batch_norm(x, self.running_mean, self.running_var, None, None, False, 0.0, self.eps)
        return super().forward(x)


class _Decoder(nn.Module):
    """LSTM over F steps with the context z as its input at every step. The weights are an
    ``nn.LSTM``'s (its state-dict keys); on the CPU in fp32, from :attr:`CONST_MIN_ROWS` rows up, it
    runs as :func:`predictor.const_lstm.const_input_lstm` (the same function, with the constant
    input projected once: ~2x faster to train at a batch's B L = 512 rows, ~1.3x without gradients
    at 256; when only the best mode's 32 rows get a gradient, ``sparse_rows``, another ~1.9x, ~4x
    faster than the fused ``nn.LSTM``; see ``bench/predictor_throughput.py``). Under CPU autocast
    the values are the fused ``nn.LSTM``'s in bf16, and with ``sparse_rows`` the backward still
    recomputes only the rows with a gradient (in float32: 2-3x faster than back-propagating all
    512 rows through the bf16 LSTM). On CUDA, or for fewer rows, it is the fused ``nn.LSTM``."""

    #: below this many rows the fused nn.LSTM's one call beats the constant-input loop's ~11 small
    #: ops per step (measured on one thread: 6 rows 0.5 against 1.2 ms without gradients, 1.5
    #: against 3.5 ms training; 48 rows 2.6 against 2.3 ms and 11.2 against 6.8 ms): the RL
    #: feature's few vehicles times top-m modes
    CONST_MIN_ROWS = 32

    def __init__(self, inp: int, hidden: int):
        super().__init__()
        self.lstm = nn.LSTM(inp, hidden, batch_first=True)

    def forward(self, z: torch.Tensor, steps: int, sparse_rows: bool = False) -> torch.Tensor:
        """[R, inp] -> hidden states [R, steps, H]. ``sparse_rows``: the loss will reach few rows
        (on the constant-input path the backward then recomputes only those rows; the values and
        gradients are the same either way)."""
        m = self.lstm
        # under autocast const_input_lstm runs autocast's fused LSTM itself, except for the backward
        # of sparse_rows (only the rows with a gradient, recomputed in float32)
        if (z.device.type == "cpu" and z.shape[0] >= self.CONST_MIN_ROWS
                and (z.dtype == m.weight_ih_l0.dtype or torch.is_autocast_enabled("cpu"))):
            return const_input_lstm(z, m.weight_ih_l0, m.weight_hh_l0, m.bias_ih_l0, m.bias_hh_l0, steps,
                                    sparse_rows=sparse_rows)
        return m(z[:, None].expand(-1, steps, -1))[0]


class MHAJAM(nn.Module):
    """MHA-JAM and variants (see the module docstring); ``forward(batch) -> dict``, ``loss(out, batch)``."""

    name = "mha-jam"

    def __init__(self, config: MHAJAMConfig | None = None):
        super().__init__()
        self.config = c = config or MHAJAMConfig()
        self.uses_agents = c.context in ("joint", "agents", "separate")
        self.uses_map = c.context in ("joint", "map", "separate")
        self.needs_raster = self.uses_map  # predictor.interface: MHA-A reads no raster
        self.name = next((n for n, (cc, _) in VARIANTS.items() if type(c) is cc), "mha-jam")
        self.encoder = _Encoder(c.embed_dim, c.encoder_hidden, c.state_scale)
        Ch, L, d = c.encoder_hidden, c.modes, c.head_dim
        Cm = 0
        if self.uses_map:
            self.backbone = RasterBackbone(c.backbone if c.map_layers == "all"
                                           else replace(c.backbone, in_channels=SCENE_CHANNELS))
            Cm = self.backbone.out_channels + (2 if c.map_coordinates else 0)
        self.map_channels = Cm
        self._coords: dict = {}  # (h, w), dtype, device -> [h w, 2] cell centres (not state)
        self._resamplers: dict = {}  # (h, w), dtype, device -> resampling matrix (not state)
        if c.context == "separate":
            self.attn_agents = GridAttention(Ch, Ch, L, d)
            self.attn_map = GridAttention(Ch, Cm, L, d)
            ctx = 2 * d
        else:
            self.attn = GridAttention(Ch, (Ch if self.uses_agents else 0) + Cm, L, d)
            ctx = d
        if c.query_init_std is not None:
            for a in (self.attn_agents, self.attn_map) if c.context == "separate" else (self.attn,):
                nn.init.normal_(a.query.weight, std=c.query_init_std)
        self.mix = nn.Linear(L * ctx, L * ctx) if c.joint_heads else None
        zdim = Ch + ctx
        if c.decoder == "lstm":
            self.decoder = _Decoder(zdim, c.decoder_hidden)
            self.out = nn.Linear(c.decoder_hidden, 5)
        else:
            self.decoder = nn.Sequential(nn.Linear(zdim, c.decoder_hidden), nn.ReLU(inplace=True),
                                         nn.Linear(c.decoder_hidden, c.future_steps * 5))
        # classifier_norm "none" keeps the state-dict keys of every earlier checkpoint (prob.0, prob.2)
        norm = [_Standardize(L * zdim)] if c.classifier_norm == "batch" else []
        self.prob = nn.Sequential(*norm, nn.Linear(L * zdim, c.hidden), nn.ReLU(inplace=True), nn.Linear(c.hidden, L))
        if c.regression_warmup_steps > 0:  # only then: checkpoints of runs without a warm-up keep their keys
            self.register_buffer("trained_steps", torch.zeros((), dtype=torch.long))

    # --------------------------------------------------------------------------------------------
    def _agents(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, SparseCells | None]:
        """Target encoding [B, Ch] and (when the variant uses agents) the social tensor [B, S, Ch],
        held as :class:`SparseCells` (the counted neighbours' states at their cells)."""
        c = self.config
        wdt = self.encoder.embed.weight.dtype
        hist = batch["history"].to(wdt)
        B = hist.shape[0]
        if not self.uses_agents:
            return self.encoder(hist, None), None
        nb, nmask = batch["neighbours"], batch["neighbour_mask"]
        cell = batch["neighbour_cell"]
        M, N = c.grid
        valid = counted_neighbours(batch)
        if bool(((cell[..., 0] >= M) | (cell[..., 1] >= N))[valid].any()):
            raise ValueError(f"{type(self).__name__}: neighbour_cell beyond the model's grid {c.grid}: the "
                             f"dataset's grid must equal MHAJAMConfig.grid")
        bi, ni = valid.nonzero(as_tuple=True)
        T = hist.shape[1]
        x = torch.cat((hist, nb[bi, ni].to(wdt)), 0)  # target rows first, then the counted neighbours
        m = torch.cat((torch.ones(B, T, dtype=torch.bool, device=hist.device), nmask[bi, ni]), 0)
        h = self.encoder(x, m)
        soc = SparseCells.on_grid(h[B:], bi, cell[bi, ni], B, c.grid)  # the social tensor, agents' rows only
        return h[:B], soc

    def _map(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Map features [B, h w, C_m] on the CNN's own cells (row-major, channels last) and the
        resampling matrix U [M N, h w] to the grid (None when the CNN's map is the grid)."""
        c = self.config
        r = batch["raster"]
        if c.map_layers == "scene":
            r = r[:, :SCENE_CHANNELS]
        if c.input_size is not None and tuple(r.shape[-2:]) != c.input_size:
            x = r.float().mul_(1.0 / 255.0) if r.dtype == torch.uint8 else r
            r = F.interpolate(x, size=c.input_size, mode="area")
        f = self.backbone(r)
        hw = tuple(f.shape[-2:])
        U = self._resamplers.get((hw, f.dtype, f.device))
        if U is None and hw != c.grid:
            U = self._resamplers[(hw, f.dtype, f.device)] = resampling_matrix(hw, c.grid, f.dtype, f.device)
        cells = f.permute(0, 2, 3, 1).reshape(f.shape[0], -1, f.shape[1])
        if c.map_coordinates:
            xy = self._coords.get((hw, f.dtype, f.device))
            if xy is None:
                h, w = hw
                ys = torch.linspace(1 - 1 / h, -1 + 1 / h, h, dtype=f.dtype, device=f.device)  # row 0: ahead
                xs = torch.linspace(-1 + 1 / w, 1 - 1 / w, w, dtype=f.dtype, device=f.device)  # col 0: left
                xy = self._coords[(hw, f.dtype, f.device)] = torch.stack(
                    (xs[None].expand(h, w), ys[:, None].expand(h, w)), -1).reshape(h * w, 2)
            cells = torch.cat((cells, xy[None].expand(cells.shape[0], -1, -1)), -1)
        return cells, U

    def forward(self, batch: dict[str, torch.Tensor], top: int | None = None,
                classifier_input: bool = False) -> dict[str, torch.Tensor]:
        """All L modes; with ``top=m``, only the m most probable, most probable first, and only those
        decoded (the mode probabilities come from the contexts z before any decoding, so this equals
        the full forward's top m exactly, at m / L of the decoder's cost: the RL feature's path).
        ``probs`` then stay the probabilities over all L modes. ``classifier_input``: also return
        ``classifier_input`` [B, L zdim], the concatenated z_l the mode classifier reads (all L modes,
        whatever ``top``; ``jam refit-classifier``)."""
        c = self.config
        hT, soc = self._agents(batch)
        fmap, U = self._map(batch) if self.uses_map else (None, None)
        B, L = hT.shape[0], c.modes
        M, N = c.grid
        out: dict[str, torch.Tensor] = {}
        if fmap is not None and soc is not None:
            soc = soc.to(fmap.dtype)
        if c.context == "separate":
            a_ag, w_ag = self.attn_agents(hT, [soc])
            a_map, w_map = self.attn_map(hT, [fmap], [U])
            A = torch.cat((a_ag, a_map.to(a_ag.dtype)), -1)
            alpha = w_map
            out["attention_agents"] = w_ag.view(B, L, M, N)
        else:
            blocks = [(b, u) for b, u in ((soc, None), (fmap, U)) if b is not None]
            A, alpha = self.attn(hT, [b for b, _ in blocks], [u for _, u in blocks])
        if self.mix is not None:
            A = self.mix(A.reshape(B, -1)).view(B, L, -1)
        z = torch.cat((hT[:, None].expand(-1, L, -1).to(A.dtype), A), -1)  # [B, L, zdim]
        zc = z.reshape(B, -1)
        if classifier_input:
            out["classifier_input"] = zc
        logits = self.prob(zc)
        logits = logits if logits.dtype in (torch.float32, torch.float64) else logits.float()
        probs = logits.softmax(-1)
        alpha = alpha.view(B, L, M, N)
        if top is not None:
            if not 1 <= int(top) <= L:
                raise ValueError(f"{type(self).__name__}: top must be in 1..{L} (the modes), got {top!r}")
            idx = logits.topk(int(top), dim=-1).indices  # [B, m]
            z = z.gather(1, idx[..., None].expand(-1, -1, z.shape[-1]))
            logits, probs = logits.gather(1, idx), probs.gather(1, idx)
            alpha = alpha.gather(1, idx[..., None, None].expand(-1, -1, M, N))
            for k in [k for k in out if k.startswith("attention")]:
                out[k] = out[k].gather(1, idx[..., None, None].expand(-1, -1, M, N))
            L = int(top)
        if c.decoder == "lstm":
            # without the off-road term the loss's gradient reaches one mode per sample (L_reg is the
            # min over modes, L_cl reads only the logits): the decoder back-propagates those rows only
            sparse = self.training and top is None and c.offroad_weight == 0
            raw = self.out(self.decoder(z.reshape(B * L, -1), c.future_steps, sparse))  # [B L, F, 5]
        else:
            raw = self.decoder(z.reshape(B * L, -1)).view(B * L, c.future_steps, 5)
        gauss = gaussian_params(raw, c.sigma_min, c.rho_limit,
                                scale=c.output_scale_m).view(B, L, c.future_steps, 5)
        out.update({"traj": gauss[..., :2], "logits": logits, "probs": probs, "gauss": gauss, "attention": alpha})
        return out

    # the mode classifier, for jam refit-classifier: the two fully connected layers over the z_l
    def mode_classifier(self) -> nn.Module:
        """A copy of the mode classifier: ``classifier_input`` -> logits."""
        return copy.deepcopy(self.prob)

    def set_mode_classifier(self, head: nn.Module) -> None:
        """Load a module of :meth:`mode_classifier`'s shape as the mode classifier."""
        self.prob.load_state_dict(head.state_dict())

    def classifier_targets(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """l*, the mode L_cl targets, chosen as the loss chooses it (:attr:`MHAJAMConfig.best_mode`)."""
        return best_mode_losses(out["gauss"].float(), out["logits"].float(), batch["future"],
                                select=self.config.best_mode)[2]

    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{"loss", "regression" (L_reg), "classification" (L_cl), "offroad" (L_or)}``. L_or is the
        distance to the drivable area of every predicted mean point of every mode, summed over the
        horizon (like L_reg) and averaged over modes and samples; it needs ``batch["distance"]``
        when ``offroad_weight > 0`` and is reported (not trained on) otherwise. During the
        ``regression_warmup_steps``, L_reg and L_cl take unit sigmas."""
        c = self.config
        gt = batch["future"]
        if gt.shape[1] != c.future_steps:
            raise ValueError(f"{type(self).__name__}: the data has {gt.shape[1]} future steps, the model predicts "
                             f"{c.future_steps} (set future_steps in the model config)")
        gauss = out["gauss"].float()
        warm = False
        if c.regression_warmup_steps > 0 and self.training and torch.is_grad_enabled():
            warm = bool(self.trained_steps < c.regression_warmup_steps)
            self.trained_steps += 1
        reg, cls, _ = best_mode_losses(gauss, out["logits"].float(), gt.float(), unit_sigma=warm,
                                       select=c.best_mode)
        terms = {"regression": reg, "classification": cls}
        total = reg + c.cls_weight * cls
        dist = batch.get("distance")
        if dist is None:
            if c.offroad_weight > 0:
                raise ValueError(f"{type(self).__name__}: offroad_weight > 0 needs batch['distance'] (the drivable "
                                 "distance map; load the dataset with_raster=True)")
        else:
            with torch.set_grad_enabled(torch.is_grad_enabled() and c.offroad_weight > 0):
                orl = offroad_distance(gauss[..., :2], dist.float(), *c.extent_m).sum(-1).mean()
            terms["offroad"] = orl
            if c.offroad_weight > 0:
                total = total + c.offroad_weight * orl
        return {"loss": total, **terms}


#: registered name -> (config class, model class)
VARIANTS: dict[str, tuple[type, type[nn.Module]]] = {
    "mha-jam": (MHAJAMConfig, MHAJAM),
    "mha-a": (MHAAConfig, MHAJAM),
    "mha-m": (MHAMConfig, MHAJAM),
    "mha-sam": (MHASAMConfig, MHAJAM),
    "mha-jah": (MHAJAHConfig, MHAJAM),
    "mha-jam-offroad": (MHAJAMOffroadConfig, MHAJAM),
}


# ------------------------------------------------------------------------------------------------
_BF16_CACHE: dict[tuple[int, int], dict] = {}


def probe_bf16(n: int = 512, repeats: int = 5, min_speedup: float = 1.2, refresh: bool = False) -> dict:
    """Whether bf16 autocast pays on this machine: times an ``n x n`` matmul in fp32 and in bf16
    (medians of ``repeats`` blocks, on torch's current thread count) and returns ``{"fp32_gflops",
    "bf16_gflops", "use_bf16"}``; ``use_bf16`` when bf16 is at least ``min_speedup`` times faster
    (with AMX it is ~6x; on a CPU without AMX or avx512_bf16 it is ~4x slower). Cached per (n,
    threads) unless ``refresh``."""
    key = (n, torch.get_num_threads())
    if key in _BF16_CACHE and not refresh:
        return dict(_BF16_CACHE[key])
    g = torch.Generator().manual_seed(0)
    res = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a = torch.randn(n, n, generator=g).to(dt)
        b = torch.randn(n, n, generator=g).to(dt)
        torch.mm(a, b)
        t1 = time.perf_counter()
        torch.mm(a, b)
        reps = max(1, min(50, int(0.05 / max(time.perf_counter() - t1, 1e-6))))  # ~50 ms a block
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b)
            times.append((time.perf_counter() - t0) / reps)
        res[f"{name}_gflops"] = 2 * n ** 3 / statistics.median(times) / 1e9
    res["use_bf16"] = bool(res["bf16_gflops"] >= min_speedup * res["fp32_gflops"])
    _BF16_CACHE[key] = res
    return dict(res)
