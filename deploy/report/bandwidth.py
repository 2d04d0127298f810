"""End-of-run bandwidth report: table, JSON and a PNG of bytes per env step per topic.

The raw-images ratio (raw image bytes / network bytes) holds at the run's own image sizes, which the report
names; beside it, what the ratio would be at the paper's sizes: the network bytes per step do not grow with the
images (only features cross the network), so it is the paper's raw image bytes per step over the same network
bytes per step. A team of K seekers and M observers carries K front cameras and M top cameras (``CameraCounts``):
the raw bytes of both ratios count every one of them.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from deploy.config import load_toml
from protocol.keys import IMAGE, Link, parse_data_key
from protocol.meter import BandwidthMeter, format_table
from simulator.config import PRESET_IMAGE_SIZES

log = logging.getLogger("l2c.report")

ImageSizes = dict[str, tuple[int, int, int]]
"""Camera name -> (C, H, W) of its uint8 images."""

CameraCounts = dict[str, int]
"""Camera name -> how many agents of the team carry it (a name left out: one)."""

CAMERA_CHANNELS = {"front": 3, "top": 3}
"""A seeker's (UAV 1's) front camera sends 3 stacked grayscale frames, an observer's (UAV 2's) top camera RGB
(``simulator.env``)."""

PAPER_IMAGE_SIZES: ImageSizes = {
    camera: (CAMERA_CHANNELS[camera], PRESET_IMAGE_SIZES["paper"][f"{camera}_height"],
             PRESET_IMAGE_SIZES["paper"][f"{camera}_width"]) for camera in CAMERA_CHANNELS}
"""The paper's cameras: front 3x100x200, top 3x200x200."""


def image_pixel_bytes(sizes: ImageSizes, counts: CameraCounts | None = None) -> int:
    """Bytes of one uint8 image of every camera of the team (one env step's raw images, headers left out)."""
    counts = counts or {}
    return sum(counts.get(camera, 1) * math.prod(shape) for camera, shape in sizes.items())


PAPER_RAW_IMAGE_BYTES_PER_STEP = image_pixel_bytes(PAPER_IMAGE_SIZES)
"""180,000: one frame of both cameras of the two-agent task at the paper's sizes."""


def run_camera_counts(sim: Mapping[str, Any]) -> CameraCounts:
    """How many front cameras (seekers) and top cameras (observers) a run's simulator settings carry."""
    return {"front": int(sim.get("seekers", 1)), "top": int(sim.get("observers", 1))}


def run_image_sizes(sim: Mapping[str, Any]) -> ImageSizes | None:
    """The cameras' sizes for a run's simulator settings (a ``SimConfig`` as a mapping, e.g. the ``[sim]`` table of
    its config.toml), None for a run without cameras."""
    if sim.get("observation", "camera") != "camera":
        return None
    preset = PRESET_IMAGE_SIZES[sim.get("preset", "default")]
    return {camera: (channels, int(sim.get(f"{camera}_height") or preset[f"{camera}_height"]),
                     int(sim.get(f"{camera}_width") or preset[f"{camera}_width"]))
            for camera, channels in CAMERA_CHANNELS.items()}


def saved_run_cameras(folder: str | Path) -> tuple[ImageSizes | None, CameraCounts | None]:
    """The run's camera sizes and how many of each camera its team carries, from the config.toml ``l2c up`` saved
    in its folder; (None, None) when the file is missing or unreadable (a run without cameras: sizes None)."""
    path = Path(folder) / "config.toml"
    try:
        sim = load_toml(path).get("sim", {})
        return run_image_sizes(sim), run_camera_counts(sim)
    except (OSError, ValueError, KeyError, TypeError) as err:
        log.warning("no image sizes for the bandwidth report (%s): %s", path, err)
        return None, None


def sizes_text(sizes: ImageSizes | None, counts: CameraCounts | None = None) -> str:
    """``front 3x48x96 + top 3x96x96``, ``2 x front 3x48x96 + 2 x top 3x96x96`` for two of each ("unknown" without
    sizes; a camera no agent carries is left out)."""
    if not sizes:
        return "unknown"
    counts = counts or {}
    return " + ".join(("" if counts.get(camera, 1) == 1 else f"{counts[camera]} x ")
                      + f"{camera} {'x'.join(str(d) for d in shape)}"
                      for camera, shape in sizes.items() if counts.get(camera, 1) > 0)


def raw_image_bytes(meter: BandwidthMeter) -> int:
    """Bytes the raw camera images took on their onboard topics."""
    total = 0
    for rates in meter.rates():
        parsed = parse_data_key(rates.key)
        if parsed is not None and parsed.stream is IMAGE:
            total += rates.total_bytes
    return total


def report_figures(meter: BandwidthMeter, image_sizes: ImageSizes | None = None,
                   camera_counts: CameraCounts | None = None) -> dict[str, Any]:
    """Totals per link, and how many times fewer bytes the network carries than raw images would: at the run's
    image sizes (``image_sizes``, when known) and at the paper's, for the team's cameras (``camera_counts``; one
    of each by default)."""
    figures: dict[str, Any] = dict(meter.summary())
    raw = raw_image_bytes(meter)
    network = meter.total_bytes(Link.NETWORK)
    figures["raw_image_bytes"] = raw
    figures["raw_image_bytes_per_step"] = raw / meter.env_steps if meter.env_steps else 0.0
    figures["raw_images_to_network_ratio"] = raw / network if network else 0.0
    figures["image_sizes"] = (sizes_text(image_sizes, camera_counts) if image_sizes
                              else ("none (no camera)" if not raw else "unknown"))
    figures["paper_image_sizes"] = sizes_text(PAPER_IMAGE_SIZES, camera_counts)
    paper_raw = image_pixel_bytes(PAPER_IMAGE_SIZES, camera_counts)
    figures["paper_raw_image_bytes_per_step"] = paper_raw
    per_step = figures["network_bytes_per_step"]
    # Only a run with cameras sends features for images; a ground-truth run's network bytes say nothing about them.
    figures["raw_images_to_network_ratio_at_paper_sizes"] = paper_raw / per_step if raw and per_step else None
    figures["topics"] = {
        r.key: {"link": r.link.value, "total_bytes": r.total_bytes, "messages": r.total_messages,
                "bytes_per_step": r.bytes_per_step, "size_mean_bytes": r.size_mean}
        for r in meter.rates()
    }
    return figures


def write_report(meter: BandwidthMeter, folder: str | Path, title: str = "bandwidth",
                 sender_totals: dict[str, tuple[int, int]] | None = None,
                 image_sizes: ImageSizes | None = None, camera_counts: CameraCounts | None = None) -> dict[str, Any]:
    """Writes ``<title>.txt``, ``<title>.json`` and ``<title>.png`` into ``folder``; ``sender_totals``
    (key -> (bytes, messages) since each sender started, from their traffic reports) go into the JSON;
    ``image_sizes`` and ``camera_counts``: the run's cameras, named beside its raw-images ratio."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figures = report_figures(meter, image_sizes, camera_counts)
    if sender_totals:
        figures["sender_totals"] = {key: {"total_bytes": nbytes, "messages": messages}
                                    for key, (nbytes, messages) in sorted(sender_totals.items())}
    lines = [
        format_table(meter.rates()),
        "",
        f"env steps: {meter.env_steps}",
        f"onboard bytes/step: {figures['onboard_bytes_per_step']:.0f}",
        f"network bytes/step: {figures['network_bytes_per_step']:.0f}",
        ratio_text(figures),
    ]
    (folder / f"{title}.txt").write_text("\n".join(lines) + "\n")
    (folder / f"{title}.json").write_text(json.dumps(figures, indent=2) + "\n")
    plot_bytes_per_step(meter, folder / f"{title}.png")
    return figures


def ratio_text(figures: dict[str, Any]) -> str:
    """The raw-images ratio with the image sizes it holds at, and the ratio at the paper's sizes."""
    text = (f"raw images would be {figures['raw_images_to_network_ratio']:.1f}x the network bytes "
            f"(at this run's image sizes: {figures['image_sizes']})")
    if figures["raw_images_to_network_ratio_at_paper_sizes"] is not None:
        text += (f"; at the paper's ({figures['paper_image_sizes']}, "
                 f"{figures['paper_raw_image_bytes_per_step']:,} B/step) "
                 f"{figures['raw_images_to_network_ratio_at_paper_sizes']:.1f}x")
    return text


def plot_bytes_per_step(meter: BandwidthMeter, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in meter.rates() if r.total_bytes > 0]
    rows.sort(key=lambda r: r.bytes_per_step)
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(rows) + 1.8))
    colours = ["tab:orange" if r.link is Link.ONBOARD else "tab:blue" for r in rows]
    labels = ["/".join(r.key.split("/")[2:]) for r in rows]
    ax.barh(labels, [max(r.bytes_per_step, 1e-3) for r in rows], color=colours)
    ax.set_xscale("log")
    ax.set_xlabel("bytes per env step (log scale)")
    ax.set_title("Bytes per env step per topic (orange: onboard link, blue: network)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
