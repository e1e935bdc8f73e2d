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
    from aero_jax.sweep import cli

    first_screen = "\n".join(README.read_text().splitlines()[:15])
    study = re.search(r"pip install -e \. && python -m aero_jax\.sweep ablations *$", first_screen, flags=re.M)
    assert study, "the first command installs and runs the study, without --force"
    # It needs no --force because its default output is never the committed run.
    default_out = (README.parent / cli.DEFAULT_RESULTS / "ablations").resolve()
    reference = (README.parent / "results" / "reference" / "ablations").resolve()
    assert default_out != reference and (reference / "manifest.json").is_file()
    test_cmd = re.search(r'pip install -e "\.\[test,gym,gymnax\]" && python -m pytest', first_screen)
    assert test_cmd
    ci = (README.parent / ".ci" / "run").read_text()
    assert 'pip install -e ".[test,gym,gymnax]"' in ci and "python -m pytest" in ci


def test_readme_links_point_at_files_that_exist():
    text = README.read_text()
    targets = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t}
    assert targets, "the README links to no files"
    missing = sorted(t for t in targets if t and not (README.parent / t).exists())
    assert not missing, f"README links to missing files: {missing}"
