"""The README's two commands are the ones a user runs, so CI must run the test command exactly as written."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    """The shell lines of the README's "Two commands" block, comments dropped."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Two commands", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_ci_runs_the_readme_test_command_verbatim():
    install_and_serve, install_and_test = readme_commands()
    assert install_and_serve.endswith("&& uss-serve")
    assert install_and_test.endswith("&& pytest")
    ci = (ROOT / ".ci" / "run").read_text()
    assert install_and_test in ci


def test_the_test_install_names_the_server_package_itself():
    # ./export and ./sim require uss-serve; pip resolves that from the local "." only when "." is named on
    # its own (".[test]" alone does not satisfy it on a fresh machine).
    _, install_and_test = readme_commands()
    assert " . " in f" {install_and_test} "
