"""The README's Python example runs as written, with its store folder moved to a temp dir."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
EXAMPLE_FOLDER = '"/tmp/my_map"'


def readme_example() -> str:
    """The first ```python block of the README."""
    match = re.search(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    assert match is not None, "the README has no Python example"
    return match.group(1)


def test_the_readme_example_maps_saves_and_answers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = readme_example()
    assert EXAMPLE_FOLDER in code
    store = tmp_path / "my_map"
    exec(compile(code.replace(EXAMPLE_FOLDER, repr(str(store))), str(README), "exec"), {})
    printed = capsys.readouterr().out.split()
    assert int(printed[0]) > 0  # changed cells
    assert "True" in printed  # the first endpoints are occupied
    assert list(store.rglob("*.chunk")), "closing the map saved no chunk"
