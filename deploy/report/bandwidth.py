"""End-of-run bandwidth report: table, JSON and a PNG of bytes per env step per topic."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from protocol.keys import IMAGE, Link, parse_data_key
from protocol.meter import BandwidthMeter, format_table


def raw_image_bytes(meter: BandwidthMeter) -> int:
    """Bytes the raw camera images took on their onboard topics."""
    total = 0
    for rates in meter.rates():
        parsed = parse_data_key(rates.key)
        if parsed is not None and parsed.stream is IMAGE:
            total += rates.total_bytes
    return total


def report_figures(meter: BandwidthMeter) -> dict[str, Any]:
    """Totals per link, and how many times fewer bytes the network carries than raw images would."""
    figures: dict[str, Any] = dict(meter.summary())
    raw = raw_image_bytes(meter)
    network = meter.total_bytes(Link.NETWORK)
    figures["raw_image_bytes"] = raw
    figures["raw_image_bytes_per_step"] = raw / meter.env_steps if meter.env_steps else 0.0
    figures["raw_images_to_network_ratio"] = raw / network if network else 0.0
    figures["topics"] = {
        r.key: {"link": r.link.value, "total_bytes": r.total_bytes, "messages": r.total_messages,
                "bytes_per_step": r.bytes_per_step, "size_mean_bytes": r.size_mean}
        for r in meter.rates()
    }
    return figures


def write_report(meter: BandwidthMeter, folder: str | Path, title: str = "bandwidth",
                 sender_totals: dict[str, tuple[int, int]] | None = None) -> dict[str, Any]:
    """Writes ``<title>.txt``, ``<title>.json`` and ``<title>.png`` into ``folder``; ``sender_totals``
    (key -> (bytes, messages) since each sender started, from their traffic reports) go into the JSON."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figures = report_figures(meter)
    if sender_totals:
        figures["sender_totals"] = {key: {"total_bytes": nbytes, "messages": messages}
                                    for key, (nbytes, messages) in sorted(sender_totals.items())}
    lines = [
        format_table(meter.rates()),
        "",
        f"env steps: {meter.env_steps}",
        f"onboard bytes/step: {figures['onboard_bytes_per_step']:.0f}",
        f"network bytes/step: {figures['network_bytes_per_step']:.0f}",
        f"raw images would be {figures['raw_images_to_network_ratio']:.1f}x the network bytes",
    ]
    (folder / f"{title}.txt").write_text("\n".join(lines) + "\n")
    (folder / f"{title}.json").write_text(json.dumps(figures, indent=2) + "\n")
    plot_bytes_per_step(meter, folder / f"{title}.png")
    return figures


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
