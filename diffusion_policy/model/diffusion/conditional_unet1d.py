"""Conditional 1-D temporal U-Net (Chi et al.): residual conv blocks modulated by FiLM.

The conditioning vector is [diffusion-step embedding, global observation features]. Because the
FiLM projection is linear in that concatenation, the observation part and the step part can be
computed separately: ``film_for_steps`` does it once per sampling call, and ``forward_film`` runs
the denoiser with those precomputed scales and biases (same math, no per-step projection).
A plain torch module: CPU speed-ups are applied from outside (``diffusion_policy.accel``).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8):
        super().__init__(nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_channels), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; the first one's output is modulated as ``scale * h + bias`` (FiLM)."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int = 5,
                 n_groups: int = 8, cond_predict_scale: bool = True):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(in_channels, out_channels, kernel_size, n_groups),
                                     Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)])
        self.out_channels = out_channels
        self.cond_predict_scale = cond_predict_scale
        self.cond_linear = nn.Linear(cond_dim, out_channels * (2 if cond_predict_scale else 1))
        self.residual_conv = (nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels
                              else nn.Identity())

    def film(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, cond_dim) -> (B, 2C, 1) [scale; bias] (or (B, C, 1) bias only)."""
        return self.cond_linear(F.mish(cond)).unsqueeze(-1)

    def forward_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        if self.cond_predict_scale:
            scale, bias = film[:, :self.out_channels], film[:, self.out_channels:]
            out = torch.addcmul(bias, scale, out)
        else:
            out = out + film
        return self.blocks[1](out) + self.residual_conv(x)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.forward_film(x, self.film(cond))


class Downsample1d(nn.Conv1d):
    def __init__(self, dim: int):
        super().__init__(dim, dim, 3, 2, 1)


class Upsample1d(nn.ConvTranspose1d):
    def __init__(self, dim: int):
        super().__init__(dim, dim, 4, 2, 1)


class ConditionalUnet1D(nn.Module):
    """(B, T, input_dim) noisy sequence, diffusion step, (B, global_cond_dim) -> (B, T, input_dim)."""

    def __init__(self, input_dim: int, global_cond_dim: int, diffusion_step_embed_dim: int = 256,
                 down_dims: Sequence[int] = (256, 512, 1024), kernel_size: int = 5, n_groups: int = 8,
                 cond_predict_scale: bool = True):
        super().__init__()
        down_dims = [int(d) for d in down_dims]
        all_dims = [int(input_dim)] + down_dims
        dsed = int(diffusion_step_embed_dim)
        self.step_embed_dim = dsed
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed))
        cond_dim = dsed + int(global_cond_dim)
        in_out = list(zip(all_dims[:-1], all_dims[1:]))

        def block(i, o):
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups, cond_predict_scale)

        self.down_modules = nn.ModuleList()
        for ind, (dim_in, dim_out) in enumerate(in_out):
            last = ind == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                block(dim_in, dim_out), block(dim_out, dim_out),
                Downsample1d(dim_out) if not last else nn.Identity()]))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up_modules = nn.ModuleList()
        for dim_in, dim_out in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([
                block(dim_out * 2, dim_in), block(dim_in, dim_in), Upsample1d(dim_in)]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, kernel_size, n_groups),
                                        nn.Conv1d(start, int(input_dim), 1))
        self.res_blocks = [m for m in self.modules() if isinstance(m, ConditionalResidualBlock1D)]
        self._n_levels = len(in_out)

    def _cond(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        if timesteps.dim() == 0:
            timesteps = timesteps[None]
        timesteps = timesteps.to(global_cond.device).expand(global_cond.shape[0])
        return torch.cat([self.diffusion_step_encoder(timesteps), global_cond], dim=-1)

    def film_for_steps(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> list[list[torch.Tensor]]:
        """Precompute every block's FiLM for a fixed list of ``S`` timesteps: ``[S][n_blocks]`` tensors
        of shape (B, 2C, 1). Splits each FiLM linear into its step part (S rows) and observation part
        (B rows) so neither is recomputed per denoising step."""
        step_emb = F.mish(self.diffusion_step_encoder(timesteps.to(global_cond.device)))  # (S, dsed)
        obs = F.mish(global_cond)  # (B, G)
        d = self.step_embed_dim
        per_block = []
        for blk in self.res_blocks:
            w, b = blk.cond_linear.weight, blk.cond_linear.bias
            step_part = step_emb @ w[:, :d].T  # (S, 2C)
            obs_part = torch.addmm(b, obs, w[:, d:].T)  # (B, 2C)
            per_block.append((step_part[:, None, :] + obs_part[None]).unsqueeze(-1))  # (S, B, 2C, 1)
        return [[f[s] for f in per_block] for s in range(timesteps.shape[0])]

    def forward_film(self, sample: torch.Tensor, films: Sequence[torch.Tensor]) -> torch.Tensor:
        """Denoise with precomputed FiLM tensors (one per residual block, in ``res_blocks`` order)."""
        x = sample.transpose(1, 2)
        it = iter(films)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res1.forward_film(x, next(it))
            x = res2.forward_film(x, next(it))
            skips.append(x)
            x = down(x)
        for res in self.mid_modules:
            x = res.forward_film(x, next(it))
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res1.forward_film(x, next(it))
            x = res2.forward_film(x, next(it))
            x = up(x)
        return self.final_conv(x).transpose(1, 2)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor) -> torch.Tensor:
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], dtype=torch.long, device=sample.device)
        cond = self._cond(timestep, global_cond)
        return self.forward_film(sample, [blk.film(cond) for blk in self.res_blocks])
