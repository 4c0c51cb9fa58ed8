"""--help at 80 columns keeps every option text whole."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from rolling_bonxai.cli import app

runner = CliRunner()

COMMANDS = [
    [],
    ["demo"],
    ["replay"],
    ["node"],
    ["inspect"],
    ["export"],
    ["import-cpp"],
    ["import-bonxai"],
    ["dump-params"],
    ["store"],
    ["store", "copy"],
]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "top")
def test_help_at_80_columns_is_never_cut(command: list[str]) -> None:
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "80", "NO_COLOR": "1"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output
    assert max(len(line) for line in result.output.splitlines()) <= 80


def test_long_words_in_option_texts_survive() -> None:
    result = runner.invoke(app, ["replay", "--help"], env={"COLUMNS": "80", "NO_COLOR": "1"})
    assert "rolling.storage.full_save_folder_path" in result.output
    assert "--skip-bad" in result.output and "--out-bag" in result.output
