"""Networks of the actor-encoder (the paper's Figure "actor-encoder").

The convolution stack ``ConvEncoder`` is shared by the autoencoder (with ``ConvDecoder``) and
the actor: the actor reads the encoder's features f(v) through the abstract observation.
Batch normalisation sits between the convolution layers. ``ActorHead`` maps the abstract
observation (vector obs, f(v), received messages) to the bounded extended action
(actuator command, message), both in [-1, 1].
"""

from __future__ import annotations

import torch
from torch import nn

from common.nn import RunningNorm  # the running norm shared with the critic (re-exported)


def conv_out(size: int) -> int:
    """Spatial size after a 3x3, stride 2, padding 1 convolution."""
    return (size - 1) // 2 + 1


class ConvEncoder(nn.Module):
    """Image (uint8 or float in [0,1], shape (B,C,H,W)) -> features in (-1,1)^D."""

    def __init__(self, image_shape: tuple[int, int, int], feature_dim: int, channels: int,
                 layers: int) -> None:
        super().__init__()
        c, h, w = image_shape
        mods: list[nn.Module] = []
        self.sizes = [(h, w)]
        in_c = c
        for k in range(layers):
            mods.append(nn.Conv2d(in_c, channels, 3, stride=2, padding=1))
            mods.append(nn.BatchNorm2d(channels))
            mods.append(nn.ReLU())
            in_c = channels
            h, w = conv_out(h), conv_out(w)
            self.sizes.append((h, w))
            del k
        self.conv = nn.Sequential(*mods)
        self.flat_shape = (channels, h, w)
        self.fc = nn.Linear(channels * h * w, feature_dim)
        self.norm = nn.LayerNorm(feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image
        x = self.conv(x).flatten(1)
        return torch.tanh(self.norm(self.fc(x)))


class ConvDecoder(nn.Module):
    """Features (B, D) -> reconstructed image in [0,1], shape (B,C,H,W); mirrors the encoder."""

    def __init__(self, encoder: ConvEncoder, image_channels: int) -> None:
        super().__init__()
        ch, h, w = encoder.flat_shape
        self.flat_shape = (ch, h, w)
        self.fc = nn.Linear(encoder.fc.out_features, ch * h * w)
        sizes = encoder.sizes  # input size first, smallest last
        mods: list[nn.Module] = []
        n = len(sizes) - 1
        for k in range(n, 0, -1):
            (hi, wi), (ho, wo) = sizes[k], sizes[k - 1]
            out_c = image_channels if k == 1 else ch
            op = (ho - (2 * hi - 1), wo - (2 * wi - 1))
            mods.append(nn.ConvTranspose2d(ch, out_c, 3, stride=2, padding=1, output_padding=op))
            if k > 1:
                mods.append(nn.BatchNorm2d(ch))
                mods.append(nn.ReLU())
        self.deconv = nn.Sequential(*mods)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc(features)).view(-1, *self.flat_shape)
        return torch.sigmoid(self.deconv(x))


class ActorHead(nn.Module):
    """Abstract observation (B, obs_dim) -> (action in [-1,1]^(A+K), pre-tanh output).

    The abstract observation is concat(vector obs, f(v), received messages); only the vector
    part (the first ``vector_dim`` entries) is normalised by running statistics.
    """

    def __init__(self, obs_dim: int, vector_dim: int, out_dim: int, hidden: int,
                 layers: int, normalize: bool = True) -> None:
        super().__init__()
        self.vector_dim = vector_dim
        self.norm = RunningNorm(vector_dim) if (normalize and vector_dim > 0) else None
        mods: list[nn.Module] = []
        d = obs_dim
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        self.body = nn.Sequential(*mods)
        self.out = nn.Linear(d, out_dim)
        nn.init.uniform_(self.out.weight, -3e-3, 3e-3)
        nn.init.zeros_(self.out.bias)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        if self.norm is None:
            return obs
        return torch.cat([self.norm(obs[:, : self.vector_dim]), obs[:, self.vector_dim:]], 1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pre = self.out(self.body(self.normalize(obs)))
        return torch.tanh(pre), pre
