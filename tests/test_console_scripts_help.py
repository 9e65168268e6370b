"""Every console script of the four packages answers --help with a description that is whole sentences.

The scripts are read from the packages' pyproject.toml files, so a new one is covered without touching this file.
"""

import importlib
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["pyproject.toml", "clients/pyproject.toml", "sim/pyproject.toml", "export/pyproject.toml"]


def console_scripts() -> dict[str, str]:
    scripts = {}
    for name in PACKAGES:
        project = tomllib.loads((ROOT / name).read_text())["project"]
        scripts.update(project.get("scripts", {}))
    return scripts


def description(help_text: str) -> str:
    """The paragraph after the usage block: argparse prints usage, a blank line, the description, a blank line."""
    paragraphs = re.split(r"\n\s*\n", help_text.strip())
    return " ".join(paragraphs[1].split())


@pytest.mark.parametrize("script", sorted(console_scripts()))
def test_help_describes_the_command_in_whole_sentences(script, capsys):
    module, function = console_scripts()[script].split(":")
    with pytest.raises(SystemExit) as exit_info:
        getattr(importlib.import_module(module), function)(["--help"])
    assert exit_info.value.code == 0
    text = description(capsys.readouterr().out)
    assert not text.startswith(("options:", "positional arguments:")), f"{script} --help has no description"
    assert text.endswith((".", ")")), f"{script} --help's description stops mid-sentence: {text[-80:]!r}"
