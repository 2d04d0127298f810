"""bench/teams.py's gathering: --merge keeps the other shapes, the commands and teams.md's hand-written part."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from bench.teams import HAND_WRITTEN, markdown, merge_earlier

ROOT = Path(__file__).resolve().parents[1]


def test_merge_keeps_the_other_shapes_and_the_hand_written_conditions(tmp_path: Path) -> None:
    shutil.copy(ROOT / "bench" / "results" / "teams.json", tmp_path / "teams.json")
    before = json.loads((tmp_path / "teams.json").read_text())
    notes = f"{HAND_WRITTEN}, and what it shows\n\n- written by hand\n"
    (tmp_path / "teams.md").write_text(markdown(before) + "\n" + notes)
    result = {"bench": "teams", "command": "python bench/teams.py --shapes k1_m2 --merge", "shapes": {}}
    hand_written = merge_earlier(result, tmp_path, ["k1_m2"])
    assert hand_written == notes
    assert set(result["shapes"]) == set(before["shapes"]) - {"k1_m2"}
    assert result["earlier_commands"] == [*before.get("earlier_commands", []), before["command"]]
    result["shapes"]["k1_m2"] = before["shapes"]["k1_m2"]  # as if gathered again
    text = markdown(result, hand_written)
    assert text.endswith(notes) and text.count(HAND_WRITTEN) == 1 and "## `k1_m2`" in text


def test_merge_with_no_earlier_file_keeps_nothing(tmp_path: Path) -> None:
    result = {"bench": "teams", "command": "c", "shapes": {}}
    assert merge_earlier(result, tmp_path, ["k2_m2"]) == "" and result == {"bench": "teams", "command": "c",
                                                                          "shapes": {}}
