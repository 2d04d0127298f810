"""Files as runs wrote them before later task fields existed, for the tests that read such files back."""

from __future__ import annotations

import re

from simulator.config import TASK_FIELDS_ADDED_LATER


def written_before_the_later_task_fields(toml_text: str) -> str:
    """``toml_text`` (a dumped config holding a [sim] table) without the lines of ``TASK_FIELDS_ADDED_LATER``, as a
    run saved before those fields existed wrote it."""
    for name in TASK_FIELDS_ADDED_LATER:
        toml_text, found = re.subn(rf"\n{name} = [^\n]*\n", "\n", toml_text)
        assert found == 1, f"{name} is not written once in the file"
    return toml_text
