"""MHA-JAM (Messaoud et al. 2020): multi-head attention over a joint agent-map representation, one
attention head per predicted mode, and its ablation variants.

Pipeline (paper Section III; shapes for batch B, history T, neighbours N, grid (M, N) with S = M N
cells, L modes, F future steps):

1. **Trajectory encoder**: every state (x, y, v, a, yaw_rate) -> fully connected layer to 32
   (LeakyReLU 0.1, as in the authors' earlier CS-LSTM code) -> one 64-unit LSTM shared by the target
   and every neighbour. A neighbour's invalid history steps (``neighbour_mask`` false) leave its
   state unchanged (a masked update, exact for any pattern of gaps); a neighbour counts when its
   ``neighbour_class >= 0``, its ``neighbour_cell`` is set and it is valid at t_pred. Only counted
   neighbours are encoded (rows gathered first), so zero neighbours cost nothing and work.
2. **Map encoder**: :class:`~predictor.backbone.RasterBackbone` -> [B, C_m, h, w], resampled to the
   grid (M, N) when it differs: bilinear (``align_corners=False``, so cell centres of both grids
   align over the same interaction space) when upsampling, adaptive average pooling when
   downsampling. The ``light`` default makes 7x7 from the 100x100 0.5 m/px raster, upsampled to
   28x28; the ``paper`` config (:meth:`MHAJAMConfig.paper`) resizes the 500x500 0.1 m/px raster to
   224x224 (``input_size``; area interpolation, an anti-aliased downscale) and cuts ResNet-50 after
   conv3_x: 28x28x512, the paper's map, no resampling.
3. **Social tensor**: each counted neighbour's encoder state at t_pred is added into its cell of the
   dataset's (M, N) grid (row 0 farthest ahead, as the raster; the dataset's ``grid`` must equal
   ``MHAJAMConfig.grid``). Several agents in one cell are **summed** (order-independent and
   deterministic, and it keeps the representation linear in each agent; "last" would depend on the
   neighbour order). Concatenated with the map features along channels: the joint representation
   [B, S, 64 + C_m], kept as cells x channels (channels-last: the CNN's channels_last output
   flattens to it without a copy; the concatenation itself is never materialised, see 4).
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
   The channel blocks (social, map) are given separately, so no concatenated tensor is built.
5. **Decoder**: one 128-unit LSTM shared by all modes, run once over B x L rows (no loop over modes)
   with input z_l at every step, the constant input projection computed once instead of per step
   (same function as ``nn.LSTM`` on the repeated input, whose weights it uses); a fully connected
   layer gives per step (mu_x, mu_y, sigma_x, sigma_y, rho) (:func:`predictor.losses.gaussian_params`).
6. **Mode probabilities**: the L contexts z_l concatenated -> FC (``hidden``) -> ReLU -> FC (L) ->
   softmax.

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

import math
import statistics
import time
from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import BackboneConfig, RasterBackbone
from .config_base import ConfigBase
from .config_base import fail as _fail
from .losses import best_mode_losses, gaussian_params, offroad_distance

__all__ = ["MHAJAMConfig", "MHAAConfig", "MHAMConfig", "MHASAMConfig", "MHAJAHConfig",
           "MHAJAMOffroadConfig", "MHAJAM", "GridAttention", "VARIANTS", "PAPER_OVERRIDES", "probe_bf16",
           "social_tensor", "resample_to_grid"]

_CONTEXTS = ("joint", "agents", "map", "separate")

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
    decoder_hidden: int = 128
    """Decoder LSTM units (paper: 128)."""
    hidden: int = 256
    """Width of the first of the two fully connected layers of the mode probabilities."""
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
    sigma_min: float = 0.05
    """Floor of the predicted standard deviations (m)."""
    rho_limit: float = 0.99
    """rho = rho_limit * tanh(.) so |rho| < 1 strictly."""
    cls_weight: float = 1.0
    """lambda_cl."""
    offroad_weight: float = 0.0
    """lambda_or (0: the off-road term is reported but not trained on)."""
    extent_m: tuple[float, float, float] = (40.0, 10.0, 25.0)
    """(ahead, behind, side) of the raster in m, to read the distance map (must be the dataset's)."""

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
        if self.context not in _CONTEXTS:
            _fail(cn, "context", f"{self.context!r} is not one of {', '.join(_CONTEXTS)}")
        if not isinstance(self.joint_heads, bool):
            _fail(cn, "joint_heads", f"must be true or false, got {self.joint_heads!r}")
        self._positive("sigma_min")
        self._range("rho_limit", 0.0, 1.0)
        if self.rho_limit >= 1.0:
            _fail(cn, "rho_limit", "must be below 1 (|rho| < 1 strictly)")
        self._nonneg("cls_weight", "offroad_weight")
        e = self.extent_m
        if not (isinstance(e, (tuple, list)) and len(e) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in e)
                and e[0] > 0 and e[1] >= 0 and e[2] > 0 and e[0] + e[1] > 0):
            _fail(cn, "extent_m", f"must be (ahead > 0, behind >= 0, side > 0) in m, got {e!r}")
        object.__setattr__(self, "extent_m", tuple(float(x) for x in e))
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
class GridAttention(nn.Module):
    """L-head attention of one query vector over S cells whose channels come in blocks.

    ``forward(query [B, Dq], blocks [[B, S, C_i], ...]) -> (A [B, L, d], alpha [B, L, S])``, where
    the blocks are the channel groups of one representation (joint: social and map). Keys and values
    are per-cell linear maps (1x1 convolutions) of the concatenated channels."""

    def __init__(self, query_dim: int, channels: int, heads: int, head_dim: int):
        super().__init__()
        self.heads, self.head_dim, self.channels = heads, head_dim, channels
        self.query = nn.Linear(query_dim, heads * head_dim)
        # 1x1 convolutions over the cells; the key bias would add q_l . b_k,l to every cell of head l
        # alike, which the softmax cancels: it is left out (it would never receive a gradient)
        self.key = nn.Linear(channels, heads * head_dim, bias=False)
        self.value = nn.Linear(channels, heads * head_dim)

    def forward(self, query: torch.Tensor, blocks: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        L, d, C = self.heads, self.head_dim, self.channels
        B = query.shape[0]
        if sum(b.shape[-1] for b in blocks) != C:
            raise ValueError(f"GridAttention: blocks have {[b.shape[-1] for b in blocks]} channels, expected {C}")
        q = self.query(query).view(B, L, d)
        # u_l = W_k,l^T q_l / sqrt(d): one channel vector per head (the key bias adds q_l . b_k,l to
        # every cell alike and cancels in the softmax)
        u = torch.matmul(q.transpose(0, 1), self.key.weight.view(L, d, C)).transpose(0, 1) * (d ** -0.5)  # [B,L,C]
        logits, c0 = None, 0
        for blk in blocks:
            c1 = c0 + blk.shape[-1]
            part = torch.matmul(u[..., c0:c1].to(blk.dtype), blk.transpose(1, 2))  # [B, L, S]
            logits = part if logits is None else logits + part
            c0 = c1
        alpha = (logits if logits.dtype in (torch.float32, torch.float64) else logits.float()).softmax(-1)
        a = alpha.to(blocks[0].dtype)
        g = torch.cat([torch.matmul(a, blk) for blk in blocks], -1) if len(blocks) > 1 else torch.matmul(a, blocks[0])
        # A_l = W_v,l (sum_s alpha_l,s F_s) + b_v,l   (alpha sums to 1 over the cells)
        wv = self.value.weight.view(L, d, C)
        out = torch.matmul(g.transpose(0, 1), wv.transpose(1, 2).to(g.dtype)).transpose(0, 1)  # [B, L, d]
        return out + self.value.bias.view(L, d).to(out.dtype), alpha

    def reference(self, query: torch.Tensor, blocks: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's formulation, literally: K_l, V_l for every cell, softmax(Q_l K_l^T / sqrt d)."""
        L, d = self.heads, self.head_dim
        Fj = torch.cat(blocks, -1)  # [B, S, C]
        B, S, _ = Fj.shape
        Q = self.query(query).view(B, L, d)
        K = self.key(Fj).view(B, S, L, d)
        V = self.value(Fj).view(B, S, L, d)
        alpha = (torch.einsum("bld,bsld->bls", Q, K) / math.sqrt(d)).softmax(-1)
        return torch.einsum("bls,bsld->bld", alpha, V), alpha


def social_tensor(states: torch.Tensor, batch_index: torch.Tensor, cells: torch.Tensor, batch_size: int,
                  grid: tuple[int, int]) -> torch.Tensor:
    """Encoder states ``states`` [K, C] of K agents in samples ``batch_index`` [K] at grid cells
    ``cells`` [K, 2] (row, col) -> social tensor [B, M N, C] (cells row-major); agents sharing a
    cell are summed; empty cells are 0."""
    M, N = grid
    out = states.new_zeros(batch_size * M * N, states.shape[-1])
    flat = (batch_index * M + cells[:, 0]) * N + cells[:, 1]
    out.index_add_(0, flat, states)
    return out.view(batch_size, M * N, states.shape[-1])


def resample_to_grid(fmap: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[B, C, h, w] -> [B, C, M, N] covering the same extent: unchanged when equal, bilinear
    (``align_corners=False``) along an upsampled axis, adaptive average pooling when both shrink."""
    h, w = fmap.shape[-2:]
    if (h, w) == tuple(grid):
        return fmap
    if h >= grid[0] and w >= grid[1]:
        return F.adaptive_avg_pool2d(fmap, grid)
    return F.interpolate(fmap, size=grid, mode="bilinear", align_corners=False)


class _Encoder(nn.Module):
    """FC embedding + LSTM over [R, T, 5] with a step mask [R, T] (False: state kept)."""

    def __init__(self, embed: int, hidden: int):
        super().__init__()
        self.embed = nn.Linear(5, embed)
        self.lstm = nn.LSTM(embed, hidden, batch_first=True)  # its weights; run step by step below

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        R, T, _ = x.shape
        H = self.lstm.hidden_size
        e = F.leaky_relu(self.embed(x), 0.1)
        pre = F.linear(e, self.lstm.weight_ih_l0, self.lstm.bias_ih_l0 + self.lstm.bias_hh_l0)  # [R, T, 4H]
        h = x.new_zeros(R, H, dtype=pre.dtype)
        c = torch.zeros_like(h)
        w_hh = self.lstm.weight_hh_l0
        for t in range(T):
            g = pre[:, t] + F.linear(h, w_hh.to(h.dtype) if h.dtype != w_hh.dtype else w_hh)
            i, f, gg, o = g.chunk(4, 1)
            c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
            h_new = torch.sigmoid(o) * torch.tanh(c_new)
            if mask is None:
                h, c = h_new, c_new
            else:
                m = mask[:, t, None]
                h, c = torch.where(m, h_new, h), torch.where(m, c_new, c)
        return h


class _Decoder(nn.Module):
    """LSTM with a constant input over F steps: the input projection is computed once."""

    def __init__(self, inp: int, hidden: int):
        super().__init__()
        self.lstm = nn.LSTM(inp, hidden, batch_first=True)

    def forward(self, z: torch.Tensor, steps: int) -> torch.Tensor:
        """[R, inp] -> hidden states [R, steps, H]."""
        lstm = self.lstm
        pre = F.linear(z, lstm.weight_ih_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0)
        h = torch.zeros(z.shape[0], lstm.hidden_size, dtype=pre.dtype, device=z.device)
        c = torch.zeros_like(h)
        hs = []
        for _ in range(steps):
            g = pre + F.linear(h, lstm.weight_hh_l0.to(h.dtype))
            i, f, gg, o = g.chunk(4, 1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
            h = torch.sigmoid(o) * torch.tanh(c)
            hs.append(h)
        return torch.stack(hs, 1)


class MHAJAM(nn.Module):
    """MHA-JAM and variants (see the module docstring); ``forward(batch) -> dict``, ``loss(out, batch)``."""

    name = "mha-jam"

    def __init__(self, config: MHAJAMConfig | None = None):
        super().__init__()
        self.config = c = config or MHAJAMConfig()
        self.uses_agents = c.context in ("joint", "agents", "separate")
        self.uses_map = c.context in ("joint", "map", "separate")
        self.encoder = _Encoder(c.embed_dim, c.encoder_hidden)
        Ch, L, d = c.encoder_hidden, c.modes, c.head_dim
        Cm = 0
        if self.uses_map:
            self.backbone = RasterBackbone(c.backbone)
            Cm = self.backbone.out_channels
        self.map_channels = Cm
        if c.context == "separate":
            self.attn_agents = GridAttention(Ch, Ch, L, d)
            self.attn_map = GridAttention(Ch, Cm, L, d)
            ctx = 2 * d
        else:
            self.attn = GridAttention(Ch, (Ch if self.uses_agents else 0) + Cm, L, d)
            ctx = d
        self.mix = nn.Linear(L * ctx, L * ctx) if c.joint_heads else None
        zdim = Ch + ctx
        self.decoder = _Decoder(zdim, c.decoder_hidden)
        self.out = nn.Linear(c.decoder_hidden, 5)
        self.prob = nn.Sequential(nn.Linear(L * zdim, c.hidden), nn.ReLU(inplace=True), nn.Linear(c.hidden, L))

    # --------------------------------------------------------------------------------------------
    def _agents(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Target encoding [B, Ch] and (when the variant uses agents) the social tensor [B, S, Ch]."""
        c = self.config
        wdt = self.encoder.embed.weight.dtype
        hist = batch["history"].to(wdt)
        B = hist.shape[0]
        if not self.uses_agents:
            return self.encoder(hist, None), None
        nb, nmask = batch["neighbours"], batch["neighbour_mask"]
        cls, cell = batch["neighbour_class"], batch["neighbour_cell"]
        M, N = c.grid
        valid = (cls >= 0) & nmask[..., -1] & (cell[..., 0] >= 0) & (cell[..., 1] >= 0)
        if bool(((cell[..., 0] >= M) | (cell[..., 1] >= N))[valid].any()):
            raise ValueError(f"{type(self).__name__}: neighbour_cell beyond the model's grid {c.grid}: the "
                             f"dataset's grid must equal MHAJAMConfig.grid")
        bi, ni = valid.nonzero(as_tuple=True)
        T = hist.shape[1]
        x = torch.cat((hist, nb[bi, ni].to(wdt)), 0)  # target rows first, then the counted neighbours
        m = torch.cat((torch.ones(B, T, dtype=torch.bool, device=hist.device), nmask[bi, ni]), 0)
        h = self.encoder(x, m)
        soc = social_tensor(h[B:], bi, cell[bi, ni], B, c.grid)
        return h[:B], soc

    def _map(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Map features [B, S, C_m] on the grid (cells row-major, channels last)."""
        c = self.config
        r = batch["raster"]
        if c.input_size is not None and tuple(r.shape[-2:]) != c.input_size:
            x = r.float() * (1.0 / 255.0) if r.dtype == torch.uint8 else r
            r = F.interpolate(x, size=c.input_size, mode="area")
        f = resample_to_grid(self.backbone(r), c.grid)
        return f.permute(0, 2, 3, 1).reshape(f.shape[0], -1, f.shape[1])

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        c = self.config
        hT, soc = self._agents(batch)
        fmap = self._map(batch) if self.uses_map else None
        B, L = hT.shape[0], c.modes
        M, N = c.grid
        out: dict[str, torch.Tensor] = {}
        if fmap is not None and soc is not None:
            soc = soc.to(fmap.dtype)
        if c.context == "separate":
            a_ag, w_ag = self.attn_agents(hT, [soc])
            a_map, w_map = self.attn_map(hT, [fmap])
            A = torch.cat((a_ag, a_map.to(a_ag.dtype)), -1)
            alpha = w_map
            out["attention_agents"] = w_ag.view(B, L, M, N)
        else:
            blocks = [b for b in (soc, fmap) if b is not None]
            A, alpha = self.attn(hT, blocks)
        if self.mix is not None:
            A = self.mix(A.reshape(B, -1)).view(B, L, -1)
        z = torch.cat((hT[:, None].expand(-1, L, -1).to(A.dtype), A), -1)  # [B, L, zdim]
        hdec = self.decoder(z.reshape(B * L, -1), c.future_steps)  # [B L, F, H]
        gauss = gaussian_params(self.out(hdec), c.sigma_min, c.rho_limit).view(B, L, c.future_steps, 5)
        logits = self.prob(z.reshape(B, -1))
        logits = logits if logits.dtype in (torch.float32, torch.float64) else logits.float()
        out.update({"traj": gauss[..., :2], "logits": logits, "probs": logits.softmax(-1), "gauss": gauss,
                    "attention": alpha.view(B, L, M, N)})
        return out

    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{"loss", "regression" (L_reg), "classification" (L_cl), "offroad" (L_or)}``. L_or is the
        distance to the drivable area of every predicted mean point of every mode, summed over the
        horizon (like L_reg) and averaged over modes and samples; it needs ``batch["distance"]``
        when ``offroad_weight > 0`` and is reported (not trained on) otherwise."""
        c = self.config
        gt = batch["future"]
        if gt.shape[1] != c.future_steps:
            raise ValueError(f"{type(self).__name__}: the data has {gt.shape[1]} future steps, the model predicts "
                             f"{c.future_steps} (set future_steps in the model config)")
        gauss = out["gauss"].float()
        reg, cls, _ = best_mode_losses(gauss, out["logits"].float(), gt.float())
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
