"""bench/teams.py's gathering: --merge keeps the other shapes, a named shape's other seeds, the commands and
teams.md's hand-written part."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from bench.teams import (
    HAND_WRITTEN,
    entries_of,
    keep_earlier_seeds,
    markdown,
    merge_earlier,
    merge_seeds,
    seed_entries,
    shape_figures,
)

ROOT = Path(__file__).resolve().parents[1]


def test_merge_keeps_the_other_shapes_and_the_hand_written_conditions(tmp_path: Path) -> None:
    shutil.copy(ROOT / "bench" / "results" / "teams.json", tmp_path / "teams.json")
    before = json.loads((tmp_path / "teams.json").read_text())
    notes = f"{HAND_WRITTEN}, and what it shows\n\n- written by hand\n"
    (tmp_path / "teams.md").write_text(markdown(before) + "\n" + notes)
    result = {"bench": "teams", "command": "python bench/teams.py --shapes k1_m2 --merge", "shapes": {}}
    hand_written = merge_earlier(result, tmp_path)
    assert hand_written == notes
    assert result["shapes"] == before["shapes"]
    assert result["earlier_commands"] == [*before.get("earlier_commands", []), before["command"]]
    result["shapes"]["k1_m2"] = before["shapes"]["k1_m2"]  # as if gathered again
    text = markdown(result, hand_written)
    assert text.endswith(notes) and text.count(HAND_WRITTEN) == 1 and "## `k1_m2`" in text


def test_merge_with_no_earlier_file_keeps_nothing(tmp_path: Path) -> None:
    result = {"bench": "teams", "command": "c", "shapes": {}}
    assert merge_earlier(result, tmp_path) == "" and result == {"bench": "teams", "command": "c",
                                                                          "shapes": {}}


ARCHIVE = ROOT / "bench" / "results" / "archive" / "teams"
LATER_KEYS = ("per_seed", "commit_per_seed", "commands")
"""What a shape object of teams.json holds since it keeps per-seed entries; an older one lacks them."""


def committed_seeds(shape: str) -> list[dict]:
    return entries_of(shape, json.loads((ROOT / "bench" / "results" / "teams.json").read_text())["shapes"][shape])


def older_form(figures: dict) -> dict:
    """A shape object as teams.json wrote it before per-seed entries: one commit and one command."""
    older = {k: v for k, v in figures.items() if k not in LATER_KEYS}
    older["commit"], older["command"] = figures["commit_per_seed"][0], figures["commands"][0]
    return older


def test_a_shapes_earlier_seed_stays_beside_the_new_ones() -> None:
    """k2_m2's seed 0 as the committed teams.json holds it and seed 1 as its runner's archived headline.json gives
    it: one shape of both seeds, each with its own commit, pooled over 200 episodes."""
    seed0 = next(e for e in committed_seeds("k2_m2") if e["seed"] == 0)
    headline = json.loads((ARCHIVE / "k2_m2_seed1.headline_out.json").read_text())
    new = seed_entries(headline, ["python", "bench/headline.py", "--seeds", "1"])
    merged = shape_figures("k2_m2", merge_seeds([seed0], new), 100_000)
    assert merged["seeds"] == [0, 1]
    assert merged["final_success_rate_per_seed"] == [seed0["final_live"]["success_rate"],
                                                     headline["final_success_rate_per_seed"][0]]
    assert merged["final_success_rate_zero_messages_per_seed"][1] == \
        headline["final_success_rate_zero_messages_per_seed"][0]
    pooled = merged["final_success_rate_pooled"]
    assert pooled["episodes"] == seed0["final_live"]["episodes"] + headline["final_success_rate_pooled"]["episodes"]
    assert pooled["successes"] == seed0["final_live"]["successes"] + \
        headline["final_success_rate_pooled"]["successes"]
    assert merged["commit"] is None and merged["commit_per_seed"] == [seed0["commit"], headline["commit"]]
    assert merged["rss_mb_total_max"] == max(seed0["rss_mb_total_max"], headline["rss_mb_total_max"])
    # seed 0 left no network report and seed 1 did: the median is seed 1's alone
    assert seed0["network_bytes_per_step"] is None
    assert merged["network_bytes_per_step"] == headline["network_bytes_per_step"]
    assert [t["pass"] for t in merged["targets"]] == [False, False, False]  # 0.60 is 24 points above its zeroed
    text = markdown({"bench": "teams", "command": "c", "shapes": {"k2_m2": merged}})
    assert f"`{seed0['commit']}` |" in text and f"`{headline['commit']}` |" in text


def test_an_older_shape_of_one_seed_splits_into_that_seeds_entry() -> None:
    seed0 = next(e for e in committed_seeds("k2_m2") if e["seed"] == 0)
    older = older_form(shape_figures("k2_m2", [seed0], 100_000))
    assert entries_of("k2_m2", older) == [seed0]


def test_a_seed_run_again_replaces_its_earlier_figures() -> None:
    earlier = [{"seed": 0, "x": "old"}, {"seed": 2, "x": "old"}]
    assert merge_seeds(earlier, [{"seed": 1, "x": "new"}, {"seed": 2, "x": "new"}]) == [
        {"seed": 0, "x": "old"}, {"seed": 1, "x": "new"}, {"seed": 2, "x": "new"}]


def test_an_older_shape_of_several_seeds_is_not_split() -> None:
    """Its RSS and commands are the run's, not one seed's: merging into it would misattribute them."""
    older = older_form(shape_figures("k2_m2", committed_seeds("k2_m2"), 100_000))
    assert len(older["seeds"]) > 1
    with pytest.raises(ValueError, match="gather all of them again"):
        entries_of("k2_m2", older)


def test_seeds_of_one_commit_gathered_by_two_calls_still_name_it() -> None:
    seeds = committed_seeds("k2_m2")[:2]
    same = [{**e, "commit": "abc1234", "command": f"python bench/headline.py --seeds {e['seed']}"} for e in seeds]
    text = markdown({"bench": "teams", "command": "c", "shapes": {"k2_m2": shape_figures("k2_m2", same, 100_000)}})
    assert "Commit `abc1234`, 100,000 env steps per seed; the runner's commands" in text
    assert all(f"python bench/headline.py --seeds {e['seed']}" in text for e in seeds)


def test_gathering_every_earlier_seed_again_keeps_nothing_of_the_older_object() -> None:
    """An older object of several seeds cannot be split, and need not be when all its seeds come again."""
    seeds = committed_seeds("k2_m2")
    older = older_form(shape_figures("k2_m2", seeds, 100_000))
    assert keep_earlier_seeds("k2_m2", older, seeds) == seeds
    assert keep_earlier_seeds("k2_m2", None, seeds[1:]) == seeds[1:]
    with pytest.raises(ValueError, match="gather all of them again"):
        keep_earlier_seeds("k2_m2", older, seeds[1:])
    newer = shape_figures("k2_m2", seeds, 100_000)
    assert keep_earlier_seeds("k2_m2", newer, seeds[1:]) == seeds
