"""The autoencoder's reconstruction losses that weigh a few pixels more than the rest (pure torch).

A 10-pixel person in a 96x96 image is 0.1% of a plain mean squared error: an autoencoder that paints the
background and forgets the person loses almost nothing. Both weightings here make such pixels count:
``foreground_weighted_mean`` those unlike the running mean image of the agent's buffer (one city's background),
``rare_colour_weighted_mean`` those whose colour is rare in their own image (no background of any one city).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from agents.networks import random_shift


def foreground_weights(target: torch.Tensor, background: torch.Tensor, foreground_weight: float) -> torch.Tensor:
    """(B,1,H,W) weights of ``target``'s pixels (B,C,H,W): those that differ from the background image by 0.1 or
    more (any channel) weigh 1 + foreground_weight, ramping up from no difference; no gradient."""
    with torch.no_grad():
        difference = (target - background).abs().amax(1, keepdim=True)
        return 1.0 + foreground_weight * (difference / 0.1).clamp(0.0, 1.0)


def foreground_weighted_mean(error: torch.Tensor, target: torch.Tensor, background: torch.Tensor,
                             foreground_weight: float) -> torch.Tensor:
    """Mean of ``error`` (B,C,H,W) weighted by ``foreground_weights``, normalised by the mean weight, so the loss
    keeps the scale of a plain mean."""
    weight = foreground_weights(target, background, foreground_weight)
    return (weight * error).mean() / weight.mean()


COLOUR_LEVELS = 8
"""Levels per channel of the colours ``rare_pixels`` counts."""


def rare_pixels(target: torch.Tensor, rare_share: float) -> torch.Tensor:
    """(B,1,H,W) True where a pixel's colour (each channel at ``COLOUR_LEVELS`` levels) covers less than
    ``rare_share`` of its own image: what is small and unlike its surroundings (the person, the other UAV),
    whatever the city, since no mean image of any one city is involved."""
    b, c, h, w = target.shape
    levels = (target.clamp(0.0, 1.0) * (COLOUR_LEVELS - 1)).round().long()
    places = COLOUR_LEVELS ** torch.arange(c, device=target.device).view(1, c, 1, 1)
    colour = (levels * places).sum(1).view(b, -1)                     # (B, H*W) bin of each pixel
    bins = COLOUR_LEVELS ** c
    offsets = torch.arange(b, device=target.device).view(b, 1) * bins
    counts = torch.bincount((colour + offsets).view(-1), minlength=b * bins).view(b, bins)
    share = counts.gather(1, colour).float() / (h * w)
    return (share < rare_share).view(b, 1, h, w)


def rare_colour_weights(target: torch.Tensor, foreground_weight: float, rare_share: float) -> torch.Tensor:
    """(B,1,H,W) weights of ``target``'s pixels: rare ones (``rare_pixels``) weigh 1 + foreground_weight, the others
    1; no gradient."""
    with torch.no_grad():
        return 1.0 + foreground_weight * rare_pixels(target, rare_share).float()


def rare_colour_weighted_mean(error: torch.Tensor, target: torch.Tensor, foreground_weight: float,
                              rare_share: float) -> torch.Tensor:
    """Mean of ``error`` (B,C,H,W) weighted by ``rare_colour_weights``, normalised by the mean weight, so the loss
    keeps the scale of a plain mean."""
    weight = rare_colour_weights(target, foreground_weight, rare_share)
    return (weight * error).mean() / weight.mean()


def backward_in_parts(errors: Callable[[slice], torch.Tensor], batch: int, micro_batch: int, entries: int,
                      weight: torch.Tensor | None) -> torch.Tensor:
    """Back-propagate a batch's (weighted) mean squared error ``micro_batch`` samples at a time; the loss, detached.

    ``errors(part)`` computes the squared errors of the samples ``part`` with their graph, ``entries`` is the whole
    batch's count of them and ``weight`` its (B,1,H,W) pixel weights (None: a plain mean). The whole loss is
    sum(weight * error) / entries / mean weight; each part adds its own sum on that scale, the gradient of every
    error the whole batch's, and its gradient into the parameters' ``.grad``. So the sum is the whole batch's
    gradient up to float rounding, in the working memory of ``micro_batch`` samples (the keypoint autoencoder's
    activations: ~4.5 MB per 96x96 image)."""
    mean_weight = None if weight is None else weight.mean()
    total = torch.zeros(())
    for start in range(0, batch, micro_batch):
        part = slice(start, start + micro_batch)
        error = errors(part)
        loss = error.sum() / entries if weight is None else (weight[part] * error).sum() / entries / mean_weight
        loss.backward()
        total += loss.detach().cpu()
    return total


def pixel_weights(reconstruction: str, target: torch.Tensor, background: torch.Tensor, foreground_weight: float,
                  rare_share: float, shifts: torch.Tensor | None = None, pad: int = 0,
                  input_width: int = 0) -> torch.Tensor | None:
    """The (B,1,H,W) pixel weights of ``AgentConfig.reconstruction`` for ``target``: ``rare_colour_weights``,
    ``foreground_weights`` against ``background`` (the running mean image; shifted as the inputs were, ``pad`` > 0,
    in the target's pixels: the keypoint decoder's target is half the ``input_width``), or None for a plain mean
    (``mse``, or no mean image yet)."""
    if reconstruction == "rare":
        return rare_colour_weights(target, foreground_weight, rare_share)
    if reconstruction == "mse" or background.shape != target.shape[1:]:
        return None
    if pad:
        scale = target.shape[-1] / input_width
        target_pad = round(pad * scale)
        scaled = ((shifts - pad).float() * scale).round().long() + target_pad
        background = random_shift(background, scaled.clamp(0, 2 * target_pad), target_pad)
    return foreground_weights(target, background, foreground_weight)
