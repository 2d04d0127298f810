"""l2c bw: per-topic counts from a real subscriber equal what a fake system sent."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from deploy.cli.bw import TopicCounter
from deploy.report.bandwidth import report_figures, write_report
from protocol import keys
from protocol.bus import BusConfig, MeteredPublisher, open_session
from protocol.meter import BandwidthMeter
from protocol.ports import free_port
from protocol.schemas import ImageMessage, ObservationMessage, OutcomeMessage, TrafficMessage

RUN = "bw-test"


def sent_totals(meter: BandwidthMeter, stream: str) -> tuple[int, int]:
    rates = next(r for r in meter.rates() if r.key.endswith(f"/{stream}"))
    return rates.total_bytes, rates.total_messages


def test_counts_and_report_match_the_bytes_sent(tmp_path: Path) -> None:
    port = free_port()
    meter = BandwidthMeter()
    counter = TopicCounter(meter, RUN)
    sent = BandwidthMeter()
    steps = 20
    with (
        open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as monitor,
        open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as system,
    ):
        done = threading.Event()
        expected_messages = 3 * steps + 2  # and two traffic reports

        def on_sample(sample) -> None:
            counter.on_sample(sample)
            if sum(r.total_messages for r in meter.rates()) == expected_messages:
                done.set()

        monitor.declare_subscriber(keys.run_wildcard(RUN), on_sample)
        image_pub = MeteredPublisher(system, keys.data_key(RUN, keys.IMAGE, "uav1"), sent)
        obs_pub = MeteredPublisher(system, keys.data_key(RUN, keys.OBSERVATION, "uav1"), sent)
        outcome_pub = MeteredPublisher(system, keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID), sent)
        for pub in (image_pub, obs_pub, outcome_pub):
            assert pub.wait_matched(10)
        head = {"run": RUN, "episode": 0}
        for step in range(steps):
            image_pub.put(ImageMessage(sender="sim", step=step, image=np.zeros((3, 64, 64), np.uint8), **head))
            obs_pub.put(
                ObservationMessage(
                    sender="uav1",
                    step=step,
                    observation=np.zeros(72, np.float32),
                    previous_action=np.zeros(6, np.float32),
                    **head,
                )
            )
            outcome_pub.put(
                OutcomeMessage(
                    sender="sim",
                    step=step,
                    episode_start=step == 0,
                    reward=0.0,
                    terminated=False,
                    truncated=False,
                    distance=1.0,
                    success=False,
                    collision=None,
                    reason=None,
                    **head,
                )
            )
        # The simulator's own report of its topics, and a forged one: uav1 claiming the simulator's images.
        sim_traffic = {"sim/uav1/image": sent_totals(sent, "image"), "sim/env/outcome": sent_totals(sent, "outcome")}
        sim_report = MeteredPublisher(system, keys.data_key(RUN, keys.SIM_TRAFFIC, keys.ENV_ID))
        forged_report = MeteredPublisher(system, keys.data_key(RUN, keys.AGENT_TRAFFIC, "uav1"))
        assert sim_report.wait_matched(10) and forged_report.wait_matched(10)
        sim_report.put(TrafficMessage(sender="sim", step=steps, sent=sim_traffic, **head))
        forged_report.put(TrafficMessage(sender="uav1", step=steps, sent={"sim/uav1/image": (1, 1)}, **head))
        assert done.wait(10)
    assert counter.sender_totals() == {f"l2c/{RUN}/{topic}": counts for topic, counts in sim_traffic.items()}
    assert counter.bad.counts == {"traffic_foreign_topic": 1}
    assert meter.env_steps == steps
    heard = {r.key: r.total_bytes for r in meter.rates() if not r.key.endswith("/traffic")}
    assert heard == {r.key: r.total_bytes for r in sent.rates()}
    figures = write_report(meter, tmp_path, sender_totals=counter.sender_totals())
    assert figures["sender_totals"][f"l2c/{RUN}/sim/uav1/image"]["total_bytes"] == sim_traffic["sim/uav1/image"][0]
    network = meter.total_bytes(keys.Link.NETWORK)  # the traffic reports are network topics too
    assert figures["network_bytes"] == network > sent.total_bytes(keys.Link.NETWORK)
    assert figures["raw_images_to_network_ratio"] == sent.total_bytes(keys.Link.ONBOARD) / network
    assert json.loads((tmp_path / "bandwidth.json").read_text())["env_steps"] == steps
    assert (tmp_path / "bandwidth.png").stat().st_size > 1000
    assert "network bytes/step" in (tmp_path / "bandwidth.txt").read_text()


def test_cli_runs_for_a_set_duration_and_writes_a_report(tmp_path: Path) -> None:
    port = free_port()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "bw",
            "--run",
            RUN,
            "--duration-s",
            "1",
            "--bus-listen",
            f"tcp/127.0.0.1:{port}",
            "--bus-connect",
            "--report-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "bandwidth.json").read_text())["env_steps"] == 0


def test_the_ratios_are_stated_for_the_watched_runs_team(tmp_path: Path, monkeypatch) -> None:
    """A 2 + 2 team carries two cameras of each kind: the paper-sizes ratio counts all four, as l2c up's report."""
    from deploy.cli.bw import BwConfig, run_cameras

    run_dir = tmp_path / "runs" / RUN
    run_dir.mkdir(parents=True)
    (run_dir / "config.toml").write_text('[sim]\npreset = "default"\nobservation = "camera"\nseekers = 2\n'
                                         'observers = 2\n')
    monkeypatch.chdir(tmp_path)
    sizes, counts = run_cameras(BwConfig(run=RUN))  # found under runs/<run>
    assert counts == {"front": 2, "top": 2} and sizes == {"front": (3, 48, 96), "top": (3, 96, 96)}
    assert run_cameras(BwConfig(run="other")) == (None, None)  # no such folder: one of each assumed
    assert run_cameras(BwConfig(run="other", run_dir=str(run_dir)))[1] == counts
    meter = BandwidthMeter()
    meter.record(keys.data_key(RUN, keys.IMAGE, "uav1"), 3 * 48 * 96)  # onboard
    meter.record(keys.data_key(RUN, keys.OBSERVATION, "uav1"), 1000)  # network
    meter.count_step()
    pair = report_figures(meter)["raw_images_to_network_ratio_at_paper_sizes"]
    team = report_figures(meter, sizes, counts)["raw_images_to_network_ratio_at_paper_sizes"]
    assert pair == 180_000 / 1000 and team == 2 * pair
    assert f"{team:.1f}x at the paper's sizes" in str(TopicCounter(meter, RUN, sizes, counts).table().caption)
