"""Networks of the actor-encoder (the paper's Figure "actor-encoder").

Two image encoders, each with its decoder for the on-line autoencoder:

- ``ConvEncoder`` (the paper's): stride-2 convolutions with batch normalisation between them,
  a linear layer to D features. Decoded by ``ConvDecoder``, the mirror image in transposed
  convolutions (``decoder="deconv"``) or in nearest upsampling + convolution
  (``decoder="upsample"``, cheaper on a CPU and free of checkerboard artefacts).
- ``KeypointEncoder`` (a deep spatial autoencoder): convolutions keep a quarter of the
  resolution, and each of D/2 feature maps is turned by a spatial softmax into the expected
  image coordinates (x, y) of what it responds to. A small coloured target such as the person
  becomes two numbers that move with it. ``KeypointDecoder`` draws a Gaussian blob at each
  keypoint and paints them over a learned background image, so what the background cannot
  explain (the things that move) is exactly what the keypoints must track.

The actor reads the encoder's features f(v) through the abstract observation. ``ActorHead``
maps the abstract observation (vector obs, f(v), received messages) to the bounded extended
action (actuator command, message), both in [-1, 1].
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from agents.config import AgentConfig
from common.nn import RunningNorm  # the running norm shared with the critic (re-exported)

NORMS = ("batch", "group", "none")
DECODERS = ("deconv", "upsample")


def conv_out(size: int) -> int:
    """Spatial size after a 3x3, stride 2, padding 1 convolution."""
    return (size - 1) // 2 + 1


def feature_norm(kind: str, channels: int) -> nn.Module:
    """Normalisation between convolution layers: batch (running statistics move on every
    training-mode pass, whatever the step size), group (none: eval = train) or none."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(math.gcd(channels, 8), channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"norm={kind!r}: must be one of {NORMS}")


def as_float_image(image: torch.Tensor) -> torch.Tensor:
    """uint8 in [0,255] or float in [0,1] -> float in [0,1]."""
    return image.float() / 255.0 if image.dtype == torch.uint8 else image


class ConvEncoder(nn.Module):
    """Image (uint8 or float in [0,1], shape (B,C,H,W)) -> features in (-1,1)^D."""

    def __init__(self, image_shape: tuple[int, int, int], feature_dim: int, channels: int,
                 layers: int, norm: str = "batch") -> None:
        super().__init__()
        c, h, w = image_shape
        mods: list[nn.Module] = []
        self.sizes = [(h, w)]
        self.norm_kind = norm
        in_c = c
        for _ in range(layers):
            mods.append(nn.Conv2d(in_c, channels, 3, stride=2, padding=1))
            mods.append(feature_norm(norm, channels))
            mods.append(nn.ReLU())
            in_c = channels
            h, w = conv_out(h), conv_out(w)
            self.sizes.append((h, w))
        self.conv = nn.Sequential(*mods)
        self.flat_shape = (channels, h, w)
        self.fc = nn.Linear(channels * h * w, feature_dim)
        self.norm = nn.LayerNorm(feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.conv(as_float_image(image)).flatten(1)
        return torch.tanh(self.norm(self.fc(x)))


class _Resize(nn.Module):
    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__()
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, size=self.size, mode="nearest")


class ConvDecoder(nn.Module):
    """Features (B, D) -> reconstructed image in [0,1], shape (B,C,H,W); mirrors the encoder.

    ``kind="deconv"``: transposed convolutions (the paper's); ``"upsample"``: nearest
    upsampling to the mirrored size, then a 3x3 convolution."""

    def __init__(self, encoder: ConvEncoder, image_channels: int, kind: str = "deconv") -> None:
        super().__init__()
        if kind not in DECODERS:
            raise ValueError(f"decoder={kind!r}: must be one of {DECODERS}")
        ch, h, w = encoder.flat_shape
        self.flat_shape = (ch, h, w)
        self.fc = nn.Linear(encoder.fc.out_features, ch * h * w)
        sizes = encoder.sizes  # input size first, smallest last
        mods: list[nn.Module] = []
        n = len(sizes) - 1
        for k in range(n, 0, -1):
            (hi, wi), (ho, wo) = sizes[k], sizes[k - 1]
            out_c = image_channels if k == 1 else ch
            if kind == "deconv":
                op = (ho - (2 * hi - 1), wo - (2 * wi - 1))
                mods.append(nn.ConvTranspose2d(ch, out_c, 3, stride=2, padding=1,
                                               output_padding=op))
            else:
                mods += [_Resize((ho, wo)), nn.Conv2d(ch, out_c, 3, padding=1)]
            if k > 1:
                mods.append(feature_norm(encoder.norm_kind, ch))
                mods.append(nn.ReLU())
        self.deconv = nn.Sequential(*mods)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc(features)).view(-1, *self.flat_shape)
        return torch.sigmoid(self.deconv(x))

    def target(self, image: torch.Tensor) -> torch.Tensor:
        """What the decoder reconstructs: the image itself, in [0,1]."""
        return as_float_image(image)


def _grid(n: int) -> torch.Tensor:
    """Pixel centres of n cells spanning [-1, 1]."""
    return (torch.arange(n, dtype=torch.float32) + 0.5) * (2.0 / n) - 1.0


class KeypointEncoder(nn.Module):
    """Image (B,C,H,W) -> D/2 keypoints (x_1..x_K, y_1..y_K) in [-1,1] (a spatial softmax).

    A stride-2 convolution brings the image to half its resolution, more convolutions at
    that resolution end in K feature maps, and each map's softmax over its
    cells (with a learned temperature) weighs the cell centres: the feature is the expected
    position of what the map responds to. Image right = +x, image down = +y.
    """

    def __init__(self, image_shape: tuple[int, int, int], feature_dim: int, channels: int,
                 layers: int, norm: str = "group", temperature: float = 0.1) -> None:
        super().__init__()
        if feature_dim % 2:
            raise ValueError(f"feature_dim={feature_dim}: the keypoint encoder needs an even "
                             "number (an x and a y per keypoint)")
        c, h, w = image_shape
        self.keypoints = feature_dim // 2
        mods: list[nn.Module] = []
        in_c = c
        depth = max(layers, 3)
        for k in range(depth):
            last = k == depth - 1
            out_c = self.keypoints if last else channels
            first = k == 0   # 5x5, stride 2 to half resolution; then 3x3 at that resolution
            mods.append(nn.Conv2d(in_c, out_c, 5 if first else 3, stride=2 if first else 1,
                                  padding=2 if first else 1))
            if not last:
                mods += [feature_norm(norm, out_c), nn.ReLU()]
            in_c = out_c
        self.conv = nn.Sequential(*mods)
        self.map_size = (conv_out(h), conv_out(w))
        mh, mw = self.map_size
        gy, gx = torch.meshgrid(_grid(mh), _grid(mw), indexing="ij")
        self.register_buffer("grid_x", gx.reshape(-1), persistent=False)
        self.register_buffer("grid_y", gy.reshape(-1), persistent=False)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature)))
        # The mean image of the agent's buffer, subtracted from every input: what never moves
        # (buildings, road markings) cancels, so the maps cannot settle on static edges and
        # find what moves instead. Set by the learner from its images, never by gradients.
        self.register_buffer("input_mean", torch.zeros(c, h, w))

    def forward(self, image: torch.Tensor, input_mean: torch.Tensor | None = None) -> torch.Tensor:
        """``input_mean``: the mean image to subtract in place of the stored one, e.g. (B,C,H,W) shifted
        with randomly shifted training images."""
        mean = self.input_mean if input_mean is None else input_mean
        maps = self.conv(as_float_image(image) - mean).flatten(2)   # (B, K, cells)
        p = torch.softmax(maps / self.log_temperature.exp(), dim=2)
        return torch.cat([p @ self.grid_x, p @ self.grid_y], 1)     # (B, 2K)


class KeypointDecoder(nn.Module):
    """Keypoints (B, 2K) -> the image at half resolution, in [0,1].

    Each keypoint becomes a Gaussian blob (fixed width) on the encoder's map grid; two
    convolutions turn the K blob maps into colour and opacity at half resolution, painted
    over a learned background image. Reconstructing at half resolution (the target is the
    2x2-averaged image) keeps the decoder cheap and a 10-pixel person still visible.
    """

    def __init__(self, encoder: KeypointEncoder, image_shape: tuple[int, int, int],
                 channels: int, blob_std: float = 0.06) -> None:
        super().__init__()
        c, h, w = image_shape
        self.image_channels = c
        self.out_size = ((h + 1) // 2, (w + 1) // 2)
        mh, mw = encoder.map_size
        self.register_buffer("grid_x", _grid(mw).view(1, 1, 1, mw), persistent=False)
        self.register_buffer("grid_y", _grid(mh).view(1, 1, mh, 1), persistent=False)
        self.blob_std = blob_std
        k = encoder.keypoints
        self.paint = nn.Sequential(
            nn.Conv2d(k, channels, 3, padding=1), nn.ReLU(),
            _Resize(self.out_size), nn.Conv2d(channels, c + 1, 3, padding=1))
        self.background = nn.Parameter(torch.zeros(1, c, *self.out_size))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        k = features.shape[1] // 2
        x = features[:, :k, None, None]
        y = features[:, k:, None, None]
        blobs = torch.exp(-((self.grid_x - x) ** 2 + (self.grid_y - y) ** 2)
                          / (2 * self.blob_std**2))                  # (B, K, mh, mw)
        out = self.paint(blobs)
        colour = torch.sigmoid(out[:, : self.image_channels])
        alpha = torch.sigmoid(out[:, self.image_channels:] - 2.0)  # mostly background at start
        return alpha * colour + (1 - alpha) * torch.sigmoid(self.background)

    def target(self, image: torch.Tensor) -> torch.Tensor:
        """What the decoder reconstructs: the image averaged over 2x2 cells, in [0,1]."""
        return F.adaptive_avg_pool2d(as_float_image(image), self.out_size)


def random_shift(images: torch.Tensor, offsets: torch.Tensor, pad: int) -> torch.Tensor:
    """Each image of ``images`` (B,C,H,W, or one (C,H,W) for every offset) padded by ``pad`` pixels
    (edges repeated) and cropped back to H x W at its row of ``offsets`` (B, 2: rows, columns, each in
    [0, 2*pad]): DrQ's random shift. ``pad`` 0 returns the images unchanged."""
    if pad == 0:
        return images
    batch = images if images.dim() == 4 else images.expand(len(offsets), *images.shape)
    h, w = batch.shape[-2:]
    padded = F.pad(batch.float(), (pad, pad, pad, pad), mode="replicate").to(images.dtype)
    return torch.stack([padded[b, :, int(dy):int(dy) + h, int(dx):int(dx) + w]
                        for b, (dy, dx) in enumerate(offsets.tolist())])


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


def make_autoencoder(image_shape: tuple[int, int, int], feature_dim: int,
                     config: AgentConfig) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The encoder and decoder that ``config.encoder`` names (the classes above)."""
    if config.encoder == "keypoints":
        encoder = KeypointEncoder(image_shape, feature_dim, config.conv_channels, config.conv_layers,
                                  config.encoder_norm)
        return encoder, KeypointDecoder(encoder, image_shape, config.conv_channels)
    encoder = ConvEncoder(image_shape, feature_dim, config.conv_channels, config.conv_layers,
                          config.encoder_norm)
    return encoder, ConvDecoder(encoder, image_shape[0], config.decoder)
