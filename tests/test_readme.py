"""The README's examples run as written, and its first screen gives the two commands."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_jax_example_runs():
    blocks = python_blocks(README.read_text())
    assert blocks, "the README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)  # noqa: S102 - our own README
    assert namespace["rewards"].shape == (3, 4096)


def test_first_screen_has_the_two_commands_and_ci_runs_the_test_one():
    first_screen = "\n".join(README.read_text().splitlines()[:15])
    assert "python -m aero_jax.sweep ablations" in first_screen
    if (README.parent / "results" / "ablations" / "manifest.json").exists():
        # The committed study is there: without --force the first command would be refused.
        assert "python -m aero_jax.sweep ablations --force" in first_screen
    test_cmd = re.search(r'pip install -e "\.\[test,gym\]" && python -m pytest', first_screen)
    assert test_cmd
    ci = (README.parent / ".ci" / "run").read_text()
    assert 'pip install -e ".[test,gym]"' in ci and "python -m pytest" in ci
