"""The Imp-ACT network in plain torch: ResNet backbone, transformer encoder/decoder, CVAE encoder.

Architecture as in ACT (Zhao et al., RSS 2023) and LeRobot's port of it, written from the paper:

- each camera image goes through a shared ResNet (layer4 feature map, stride 32), a 1x1 conv
  projects it to `dim_model`, and every feature-map cell becomes a token with a fixed 2D
  sinusoidal position embedding (the same embedding for every camera);
- the encoder input is ``[latent, state, camera tokens...]``; latent and state tokens carry
  learned 1D position embeddings; positions are added to queries and keys only (DETR style);
- the decoder has `chunk_size` learned query embeddings over zero inputs, cross-attends to the
  encoder output, and a linear head produces ``chunk_size x action_dim`` actions;
- the CVAE encoder reads ``[CLS, state, action chunk]`` (padded actions masked out) and emits the
  latent mean / log-variance; training samples the latent by reparameterisation, inference
  uses the prior mean (zero).

Loss: L1 over the non-padded actions + ``kl_weight * KL(q(z|a,s) || N(0, I))``.
Inputs and outputs are in normalised units (see `normalize.py`), except images, which enter as
uint8 or [0, 1] floats and are ImageNet-normalised inside the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from impact_hal.learning.config import BACKBONE_LAYERS, ACTConfig

__all__ = [
    "ACTOutput",
    "FrozenBatchNorm2d",
    "ImpACT",
    "ResNet",
    "act_loss",
    "count_flops",
    "load_backbone_weights",
    "sinusoidal_1d",
    "sinusoidal_2d",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------------------------
# Backbone
# ----------------------------------------------------------------------------------------------


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics and affine parameters: ``y = (x - mean) / sqrt(var + eps) * w + b``.

    State-dict compatible with `nn.BatchNorm2d` (so torchvision weights load), but nothing is
    trained or updated, so a batch of 8 cannot corrupt pretrained ImageNet statistics.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected, errors):  # type: ignore[no-untyped-def]
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected, errors)

    def scale_shift(self) -> tuple[Tensor, Tensor]:
        """The equivalent per-channel affine map."""
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        return scale, self.bias - self.running_mean * scale

    def forward(self, x: Tensor) -> Tensor:
        scale, shift = self.scale_shift()
        return x * scale.view(1, -1, 1, 1) + shift.view(1, -1, 1, 1)


def _norm_layer(kind: str, channels: int) -> nn.Module:
    return FrozenBatchNorm2d(channels) if kind == "frozen_batch" else nn.BatchNorm2d(channels)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual connection (ResNet-18/34)."""

    def __init__(self, c_in: int, c_out: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = _norm_layer(norm, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = _norm_layer(norm, c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm_layer(norm, c_out))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


class ResNet(nn.Module):
    """A ResNet trunk (no pooling or classifier) returning the layer4 feature map (stride 32).

    Parameter names match torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``, ...), so a
    local torchvision state dict loads with `load_backbone_weights`.
    """

    def __init__(self, layers: tuple[int, ...], width: int = 64, norm: str = "batch") -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = _norm_layer(norm, width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = width
        for i, n in enumerate(layers):
            c_out = width * 2**i
            blocks = [
                BasicBlock(c_in if j == 0 else c_out, c_out, (1 if i == 0 else 2) if j == 0 else 1, norm)
                for j in range(n)
            ]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            c_in = c_out
        self.out_channels = c_in
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # From scratch, start each residual branch at zero (Goyal et al. 2017): the trunk begins as
        # a near-identity stack and trains stably at ACT's small learning rates.
        if norm == "batch":
            for m in self.modules():
                if isinstance(m, BasicBlock):
                    nn.init.zeros_(m.bn2.weight)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x)), inplace=True))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def load_backbone_weights(backbone: ResNet, path: str | Path) -> None:
    """Load a torchvision-format ResNet state dict from a local file; the classifier (``fc.*``) is ignored."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights {path} not found (nothing is downloaded; give a local file)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing, unexpected = backbone.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    unexpected = [k for k in unexpected if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"backbone weights {path}: missing {missing[:5]}..., unexpected {unexpected[:5]}...")


def _fuse_conv_norm(conv: nn.Conv2d, norm: nn.Module) -> nn.Conv2d:
    """A conv with bias equal to ``norm(conv(x))`` for an eval-mode BatchNorm or a FrozenBatchNorm2d."""
    if isinstance(norm, nn.BatchNorm2d):
        assert norm.running_var is not None
        assert norm.running_mean is not None
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        shift = norm.bias - norm.running_mean * scale
    else:
        assert isinstance(norm, FrozenBatchNorm2d)
        scale, shift = norm.scale_shift()
    fused = nn.Conv2d(
        conv.in_channels,
        conv.out_channels,
        conv.kernel_size,
        conv.stride,
        conv.padding,
        conv.dilation,
        conv.groups,
        True,
    ).to(conv.weight.device, conv.weight.dtype)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        bias = conv.bias if conv.bias is not None else torch.zeros_like(shift)
        fused.bias.copy_(bias * scale + shift)
    return fused


def fuse_backbone(backbone: ResNet) -> None:
    """Fold every norm into the conv before it, in place (inference only: exact up to float rounding)."""
    backbone.conv1 = _fuse_conv_norm(backbone.conv1, backbone.bn1)
    backbone.bn1 = nn.Identity()
    for m in backbone.modules():
        if isinstance(m, BasicBlock):
            m.conv1, m.bn1 = _fuse_conv_norm(m.conv1, m.bn1), nn.Identity()
            m.conv2, m.bn2 = _fuse_conv_norm(m.conv2, m.bn2), nn.Identity()
            if m.downsample is not None:
                m.downsample = nn.Sequential(_fuse_conv_norm(m.downsample[0], m.downsample[1]))


# ----------------------------------------------------------------------------------------------
# Position embeddings
# ----------------------------------------------------------------------------------------------


def sinusoidal_1d(n: int, dim: int, temperature: float = 10000.0) -> Tensor:
    """(n, dim) fixed sinusoidal embedding of positions 0..n-1 (Vaswani et al.), sin/cos interleaved."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    freq = temperature ** (-(torch.arange(dim, dtype=torch.float64) // 2 * 2) / dim)
    angle = pos * freq[None, :]
    out = torch.where(torch.arange(dim) % 2 == 0, torch.sin(angle), torch.cos(angle))
    return out.float()


def sinusoidal_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> Tensor:
    """(h*w, dim) fixed 2D embedding of a feature map, row-major: half the channels encode y, half x.

    Coordinates are normalised to (0, 2*pi] so the embedding does not depend on the image size
    in absolute terms (as DETR / ACT).
    """
    half = dim // 2
    scale = 2.0 * math.pi
    y = (torch.arange(1, h + 1, dtype=torch.float64) / (h + 1e-6)) * scale
    x = (torch.arange(1, w + 1, dtype=torch.float64) / (w + 1e-6)) * scale
    freq = temperature ** (-(torch.arange(half, dtype=torch.float64) // 2 * 2) / half)
    even = torch.arange(half) % 2 == 0

    def axis(p: Tensor) -> Tensor:
        a = p[:, None] * freq[None, :]
        return torch.where(even, torch.sin(a), torch.cos(a))

    ey, ex = axis(y), axis(x)  # (h, half), (w, half)
    grid = torch.cat([ey[:, None, :].expand(h, w, half), ex[None, :, :].expand(h, w, half)], dim=-1)
    return grid.reshape(h * w, dim).float()


# ----------------------------------------------------------------------------------------------
# Transformer
# ----------------------------------------------------------------------------------------------


class Attention(nn.Module):
    """Multi-head attention on batch-first tensors through `F.scaled_dot_product_attention`.

    One packed ``(3D, D)`` input projection, as `nn.MultiheadAttention`, so that when queries and
    keys share an input (self-attention, positions added) they are projected by one matmul.
    """

    def __init__(self, dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.dim, self.n_heads, self.dropout = dim, n_heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, q_in: Tensor, k_in: Tensor, v_in: Tensor, mask: Tensor | None = None) -> Tensor:
        """`mask`: bool, broadcastable to (B, heads, Lq, Lk), True where attention is allowed."""
        d = self.dim
        w, b = self.in_proj_weight, self.in_proj_bias
        if q_in is k_in:
            q, k = F.linear(q_in, w[: 2 * d], b[: 2 * d]).chunk(2, dim=-1)
        else:
            q = F.linear(q_in, w[:d], b[:d])
            k = F.linear(k_in, w[d : 2 * d], b[d : 2 * d])
        v = F.linear(v_in, w[2 * d :], b[2 * d :])
        bsz, lq, lk, h = q.shape[0], q.shape[1], k.shape[1], self.n_heads
        q = q.reshape(bsz, lq, h, d // h).transpose(1, 2)
        k = k.reshape(bsz, lk, h, d // h).transpose(1, 2)
        v = v.reshape(bsz, lk, h, d // h).transpose(1, 2)
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.out_proj(out.transpose(1, 2).reshape(bsz, lq, d))


class FeedForward(nn.Module):
    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.linear1 = nn.Linear(cfg.dim_model, cfg.dim_feedforward)
        self.linear2 = nn.Linear(cfg.dim_feedforward, cfg.dim_model)
        self.dropout = nn.Dropout(cfg.dropout)
        self.act = F.relu if cfg.feedforward_activation == "relu" else F.gelu

    def forward(self, x: Tensor) -> Tensor:
        return self.linear2(self.dropout(self.act(self.linear1(x))))


class EncoderLayer(nn.Module):
    """Self-attention + feed-forward; post-norm (ACT's default) or pre-norm."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.self_attn = Attention(cfg.dim_model, cfg.n_heads, cfg.dropout)
        self.ff = FeedForward(cfg)
        self.norm1, self.norm2 = nn.LayerNorm(cfg.dim_model), nn.LayerNorm(cfg.dim_model)
        self.drop1, self.drop2 = nn.Dropout(cfg.dropout), nn.Dropout(cfg.dropout)
        self.pre_norm = cfg.pre_norm

    def forward(self, x: Tensor, pos: Tensor, mask: Tensor | None = None) -> Tensor:
        if self.pre_norm:
            h = self.norm1(x)
            qk = h + pos
            x = x + self.drop1(self.self_attn(qk, qk, h, mask))
            return x + self.drop2(self.ff(self.norm2(x)))
        qk = x + pos
        x = self.norm1(x + self.drop1(self.self_attn(qk, qk, x, mask)))
        return self.norm2(x + self.drop2(self.ff(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: ACTConfig, n_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(n_layers))
        self.norm: nn.Module = nn.LayerNorm(cfg.dim_model) if cfg.pre_norm else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor, mask: Tensor | None = None) -> Tensor:
        for layer in self.layers:
            x = layer(x, pos, mask)
        return self.norm(x)


class DecoderLayer(nn.Module):
    """Self-attention over the queries, cross-attention to the encoder memory, feed-forward."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        d = cfg.dim_model
        self.self_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.cross_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.ff = FeedForward(cfg)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2, self.drop3 = nn.Dropout(cfg.dropout), nn.Dropout(cfg.dropout), nn.Dropout(cfg.dropout)
        self.pre_norm = cfg.pre_norm

    def forward(self, x: Tensor, memory: Tensor, query_pos: Tensor, memory_pos: Tensor) -> Tensor:
        mem_k = memory + memory_pos
        if self.pre_norm:
            h = self.norm1(x)
            qk = h + query_pos
            x = x + self.drop1(self.self_attn(qk, qk, h))
            h = self.norm2(x)
            x = x + self.drop2(self.cross_attn(h + query_pos, mem_k, memory))
            return x + self.drop3(self.ff(self.norm3(x)))
        qk = x + query_pos
        x = self.norm1(x + self.drop1(self.self_attn(qk, qk, x)))
        x = self.norm2(x + self.drop2(self.cross_attn(x + query_pos, mem_k, memory)))
        return self.norm3(x + self.drop3(self.ff(x)))


class Decoder(nn.Module):
    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers))
        self.norm = nn.LayerNorm(cfg.dim_model)

    def forward(self, x: Tensor, memory: Tensor, query_pos: Tensor, memory_pos: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, memory, query_pos, memory_pos)
        return self.norm(x)


# ----------------------------------------------------------------------------------------------
# Imp-ACT
# ----------------------------------------------------------------------------------------------


@dataclass
class ACTOutput:
    """Predicted normalised action chunk (B, chunk, A); latent mean / log-variance (B, latent) or None."""

    actions: Tensor
    mu: Tensor | None = None
    logvar: Tensor | None = None


class ImpACT(nn.Module):
    """ACT with the action space extended by `k_st` (the action layout is the config's concern)."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.config = cfg
        d = cfg.dim_model
        self.backbone = ResNet(BACKBONE_LAYERS[cfg.backbone], cfg.backbone_width, cfg.resolved_backbone_norm)
        if cfg.pretrained_backbone:
            assert cfg.backbone_weights is not None
            load_backbone_weights(self.backbone, cfg.backbone_weights)
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.encoder_1d_pos = nn.Embedding(2, d)  # [latent, state]
        self.encoder = Encoder(cfg, cfg.n_encoder_layers)
        self.decoder = Decoder(cfg)
        self.decoder_pos = nn.Embedding(cfg.chunk_size, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        if cfg.use_vae:
            self.vae_cls = nn.Embedding(1, d)
            self.vae_state_proj = nn.Linear(cfg.state_dim, d)
            self.vae_action_proj = nn.Linear(cfg.action_dim, d)
            self.vae_encoder = Encoder(cfg, cfg.n_vae_encoder_layers)
            self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
            self.register_buffer("vae_pos", sinusoidal_1d(2 + cfg.chunk_size, d), persistent=False)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        for module in (self.encoder, self.decoder):
            for p in module.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
        self._pos_cache: dict[tuple[int, int, torch.device, torch.dtype], Tensor] = {}
        self.fused = False

    # -- helpers ---------------------------------------------------------------------------------

    def backbone_parameters(self) -> list[nn.Parameter]:
        return list(self.backbone.parameters())

    def head_parameters(self) -> list[nn.Parameter]:
        ids = {id(p) for p in self.backbone.parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    def _camera_pos(self, h: int, w: int, ref: Tensor) -> Tensor:
        """(n_cameras*h*w, D) position embedding of the camera tokens, cached per feature-map size."""
        key = (h, w, ref.device, ref.dtype)
        pos = self._pos_cache.get(key)
        if pos is None:
            pos = sinusoidal_2d(h, w, self.config.dim_model).to(ref.device, ref.dtype).repeat(self.config.n_cameras, 1)
            self._pos_cache[key] = pos
        return pos

    def _prep_images(self, images: Tensor) -> Tensor:
        """(B, N, 3, H, W) uint8 or [0, 1] float -> (B*N, 3, H, W) ImageNet-normalised float (a fused
        model: centred ``x - 255 * mean``, channels-last; its first conv does the scaling)."""
        if images.dim() != 5 or images.shape[1] != self.config.n_cameras or images.shape[2] != 3:
            raise ValueError(
                f"images: expected (B, {self.config.n_cameras}, 3, H, W) for cameras {self.config.camera_names}, "
                f"got {tuple(images.shape)}"
            )
        b, n, c, h, w = images.shape
        x = images.reshape(b * n, c, h, w)
        dtype = self.img_mean.dtype
        if self.fused:
            # conv1 absorbed 1 / (255 * std) (see `prepare_for_inference`): one pass, uint8 -> float
            # and centring at once, straight into the channels-last layout the backbone runs in
            x = x.contiguous(memory_format=torch.channels_last)
            if x.dtype != torch.uint8:
                x = x.to(dtype) * 255.0
            return torch.sub(x, self.img_shift).contiguous(memory_format=torch.channels_last)
        x = x.to(dtype).div_(255.0) if x.dtype == torch.uint8 else x.to(dtype)
        return (x - self.img_mean) / self.img_std

    def encode_latent(self, state: Tensor, actions: Tensor, action_is_pad: Tensor | None) -> tuple[Tensor, Tensor]:
        """CVAE posterior q(z | state, actions): (mu, logvar), each (B, latent_dim)."""
        b = state.shape[0]
        tokens = torch.cat(
            [
                self.vae_cls.weight.expand(b, 1, -1),
                self.vae_state_proj(state)[:, None],
                self.vae_action_proj(actions),
            ],
            dim=1,
        )
        mask = None
        if action_is_pad is not None:
            keep = torch.cat([torch.ones(b, 2, dtype=torch.bool, device=state.device), ~action_is_pad.bool()], dim=1)
            mask = keep[:, None, None, :]
        out = self.vae_encoder(tokens, self.vae_pos[None].to(tokens.dtype), mask)[:, 0]
        mu, logvar = self.vae_out(out).chunk(2, dim=-1)
        return mu, logvar

    # -- forward ---------------------------------------------------------------------------------

    def forward(
        self,
        images: Tensor,
        state: Tensor,
        actions: Tensor | None = None,
        action_is_pad: Tensor | None = None,
    ) -> ACTOutput:
        """`images` (B, N_cam, 3, H, W); `state` (B, state_dim); in training mode with the VAE,
        `actions` (B, chunk, action_dim) and optionally `action_is_pad` (B, chunk) are required."""
        cfg = self.config
        b = state.shape[0]
        mu = logvar = None
        if cfg.use_vae and self.training:
            if actions is None:
                raise ValueError("ImpACT.forward: training with the VAE needs the target actions")
            mu, logvar = self.encode_latent(state, actions, action_is_pad)
            latent = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        else:
            latent = state.new_zeros(b, cfg.latent_dim)

        feat = self.input_proj(self.backbone(self._prep_images(images)))  # (B*N, D, h, w)
        _, d, h, w = feat.shape
        cam_tokens = feat.reshape(b, cfg.n_cameras, d, h * w).permute(0, 1, 3, 2).reshape(b, -1, d)
        tokens = torch.cat([self.latent_proj(latent)[:, None], self.state_proj(state)[:, None], cam_tokens], dim=1)
        pos = torch.cat([self.encoder_1d_pos.weight, self._camera_pos(h, w, cam_tokens)], dim=0)[None]
        memory = self.encoder(tokens, pos)

        query_pos = self.decoder_pos.weight[None]
        queries = torch.zeros(b, cfg.chunk_size, d, device=memory.device, dtype=memory.dtype)
        out = self.decoder(queries, memory, query_pos, pos)
        return ACTOutput(self.action_head(out), mu, logvar)

    # -- inference -------------------------------------------------------------------------------

    def prepare_for_inference(self) -> ImpACT:
        """The fast, eval-only form of this model (what `ImpACTPolicy` runs); returns self.

        Eval mode; every BatchNorm / FrozenBatchNorm folded into the conv before it; the ImageNet
        scaling ``1 / (255 * std)`` folded into the first conv, so images only need ``x - 255 * mean``
        (zero padding stays exact: the centred image pads with zeros as the normalised one did);
        channels-last backbone (oneDNN's native layout); gradients off. Outputs equal the eval
        model's up to float rounding (tested to 1e-4). Irreversible: load a fresh model to train
        again; a fused model refuses to be checkpointed.
        """
        self.eval()
        if not self.fused:
            fuse_backbone(self.backbone)
            conv1 = self.backbone.conv1
            with torch.no_grad():
                conv1.weight.mul_((1.0 / (255.0 * self.img_std)).view(1, 3, 1, 1).to(conv1.weight))
            self.register_buffer("img_shift", (255.0 * self.img_mean).to(conv1.weight), persistent=False)
            self.backbone.to(memory_format=torch.channels_last)
            self.fused = True
        for p in self.parameters():
            p.requires_grad_(False)
        return self


def count_flops(model: ImpACT, images: Tensor, state: Tensor) -> dict[str, int]:
    """Floating-point operations (2 per multiply-add) of one forward pass on these inputs, by part.

    ``backbone``: the ResNet's convolutions; ``transformer``: everything after it (input
    projection, encoder, decoder, heads), of which ``attention`` is the query-key and
    attention-value products; ``total``. Counted with forward hooks on every `nn.Conv2d`,
    `nn.Linear` and `Attention` (bias adds, norms, activations and softmax are left out: well
    under 1 % here). Runs the model once, without gradients, in its current train/eval mode.
    """
    counts = {"backbone": 0, "transformer": 0, "attention": 0}
    backbone = {id(m) for m in model.backbone.modules()}

    def hook(module: nn.Module, args: tuple[Tensor, ...], out: Tensor) -> None:
        part = "backbone" if id(module) in backbone else "transformer"
        if isinstance(module, nn.Conv2d):
            kh, kw = module.kernel_size
            counts[part] += 2 * out.numel() * (module.in_channels // module.groups) * kh * kw
        elif isinstance(module, nn.Linear):
            counts[part] += 2 * out.numel() * module.in_features
        elif isinstance(module, Attention):
            q, k, v = args[:3]
            d = module.dim
            counts[part] += 2 * d * (q.numel() + k.numel() + v.numel())  # packed input projections
            core = 4 * q.shape[0] * q.shape[1] * k.shape[1] * d  # q k^T and attn v, all heads
            counts[part] += core
            counts["attention"] += core

    handles = [
        m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear, Attention))
    ]
    try:
        with torch.no_grad():
            model(images, state)
    finally:
        for h in handles:
            h.remove()
    return {**counts, "total": counts["backbone"] + counts["transformer"]}


def act_loss(
    out: ACTOutput, actions: Tensor, action_is_pad: Tensor | None, kl_weight: float
) -> tuple[Tensor, dict[str, float]]:
    """L1 over non-padded actions (mean per valid element) + ``kl_weight * KL``; returns (loss, metrics).

    KL is summed over latent dimensions and averaged over the batch, as in ACT.
    """
    err = (out.actions.float() - actions.float()).abs()
    if action_is_pad is not None:
        valid = (~action_is_pad.bool()).unsqueeze(-1).to(err.dtype)
        l1 = (err * valid).sum() / (valid.sum() * err.shape[-1]).clamp_min(1.0)
    else:
        l1 = err.mean()
    metrics = {"l1": float(l1.detach())}
    loss = l1
    if out.mu is not None and out.logvar is not None:
        mu, logvar = out.mu.float(), out.logvar.float()
        kl = (-0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + kl_weight * kl
        metrics["kl"] = float(kl.detach())
    metrics["loss"] = float(loss.detach())
    return loss, metrics
