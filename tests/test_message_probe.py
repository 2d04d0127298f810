"""l2c eval --analyse-messages' probe: from the messages to where the person is, scored on held-out episodes."""

from __future__ import annotations

import numpy as np

from deploy.report.messages import probe, probe_lines


def _messages_that_code(target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.tanh(target / 5) + 0.01 * rng.normal(size=target.shape)


def test_messages_that_code_the_offset_beat_the_shuffled_ones() -> None:
    rng = np.random.default_rng(0)
    target = rng.normal(size=(900, 2)) * 5
    episode = np.arange(900) // 30
    fit = probe(_messages_that_code(target, rng), target, episode)
    assert fit["probe_r2_live"] > 0.9 and fit["probe_r2_shuffled"] < 0.1
    assert fit["probe_error_m_live"] < 0.5 * fit["probe_error_m_mean_guess"]


def test_a_message_saturated_in_training_but_not_held_out_does_not_blow_up_the_probe() -> None:
    """A component saturated in every training episode (tanh at 1 in float32: 1.0 or the float below it) that moves
    in the held-out ones: with its training std as its scale (~3e-8) the held-out samples came out ~1e6 away, and
    the fit, which had leant on that noise, with them (R^2 -115 on a real team's messages)."""
    rng = np.random.default_rng(0)
    target = rng.normal(size=(900, 2)) * 5
    episode = np.arange(900) // 30
    held_out = set(np.random.default_rng(0).permutation(np.unique(episode))[:6].tolist())  # as probe() draws them
    at_one = np.where(rng.random(900) < 0.5, np.float32(1.0), np.nextafter(np.float32(1.0), np.float32(0.0)))
    saturated = np.where(np.isin(episode, list(held_out)), 0.97, at_one)[:, None]
    messages = np.hstack([_messages_that_code(target, rng), saturated])
    fit = probe(messages, target, episode)
    assert fit["probe_test_samples"] == 6 * 30  # the held-out episodes are those assumed here
    assert fit["probe_r2_live"] > 0.9, fit


def test_the_console_names_each_probes_target() -> None:
    fit = {"probe_r2_live": 0.5, "probe_error_m_live": 2.0, "probe_r2_shuffled": 0.0, "probe_error_m_mean_guess": 4.0}
    lines = probe_lines({"probe_per_seeker": {"uav1": fit}, "probe_person_in_world": fit,
                         "probe_seekers_in_world": {"uav1": {}}, "message_analysis_png": "m.png"})
    assert [line.split(":")[0] for line in lines] == ["message probe  person's offset from uav1",
                                                       "message probe  person's position on the map",
                                                       "message analysis"]  # a probe with too few samples: no line
