"""The README and its pages (docs/) against the CLI (issue 32): every `ghost-pipe COMMAND --option` they show
exists, and every command the CLI has is shown in one of them. Read from the click group itself, not from a
list kept here."""

from __future__ import annotations

import re
from pathlib import Path

import click
import pytest

from ghost_pipe.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
PAGES = [README, *sorted((README.parent / "docs").glob("*.md"))]
# One `ghost-pipe ...` invocation: up to the end of a code span, a shell comment, a pipe or `&&`, `;`, a line end.
INVOCATION = re.compile(r"ghost-pipe\s+([a-z][a-z-]*)([^`#\n;&|]*)")
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")


def _options(command: click.Command) -> set[str]:
    names = {"--help"}
    for param in command.params:
        names.update(o for o in (*param.opts, *param.secondary_opts) if o.startswith("--"))
    return names


def _code(text: str) -> list[tuple[str, int]]:
    """(code, line number) for each line of a fenced block and each inline code span: prose that says
    "ghost-pipe job" is not an invocation."""
    out, fenced = [], False
    for number, line in enumerate(text.splitlines(), start=1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            out.append((line, number))
        else:
            out.extend((span, number) for span in re.findall(r"`([^`]+)`", line))
    return out


def _invocations(text: str) -> list[tuple[str, str, int]]:
    """(command, the rest of the invocation, line number) for every `ghost-pipe COMMAND ...` in code."""
    return [(m.group(1), m.group(2), number) for code, number in _code(text) for m in INVOCATION.finditer(code)]


def readme_problems(text: str) -> list[str]:
    commands = main.commands
    problems = []
    for name, rest, line in _invocations(text):
        if name not in commands:
            problems.append(f"README line {line}: `ghost-pipe {name}` is not a command")
            continue
        # --sbatch=--constraint=a100: what follows `=` is the value, not an option of ghost-pipe.
        rest = re.sub(r"=\S*", "", rest)
        for option in OPTION.findall(rest):
            if option not in _options(commands[name]):
                problems.append(f"README line {line}: `ghost-pipe {name}` has no option {option}")
    return problems


def missing_commands(text: str) -> list[str]:
    return sorted(set(main.commands) - {name for name, _, _ in _invocations(text)})


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_command_and_option_a_page_shows_exists(page):
    problems = readme_problems(page.read_text())
    assert not problems, f"{page.name}: " + "\n".join(problems)


def test_every_command_is_in_the_readme_or_its_pages():
    missing = set(main.commands)
    for page in PAGES:
        missing &= set(missing_commands(page.read_text()))
    assert not missing, f"commands neither the README nor docs/ shows: {sorted(missing)}"


def test_the_readme_is_a_page_and_links_only_to_pages_that_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if not target.startswith("http"):
            assert (README.parent / target).exists(), target


def test_the_checks_object_to_a_wrong_option_a_wrong_command_and_a_missing_one():
    text = ("```bash\nghost-pipe run job.toml --no-such-option   # --not-this\nghost-pipe nosuch\n```\n"
            "Prose: ghost-pipe job. `ghost-pipe export JOB --format ply --sbatch=--x`\n")
    assert readme_problems(text) == ["README line 2: `ghost-pipe run` has no option --no-such-option",
                                     "README line 3: `ghost-pipe nosuch` is not a command",
                                     "README line 5: `ghost-pipe export` has no option --sbatch"]
    assert "stream" in missing_commands(text) and "run" not in missing_commands(text)


def test_stream_runs_the_built_in_demo_weights_at_their_training_size(tmp_path):
    """`ghost-pipe stream FOLDER --preset demo`, as the README shows it: the shipped weights (not random ones)
    at 126 x 98, and a full cache that grows by one frame's keys and values per step: 6 global layers x (K, V)
    x 257 tokens x 128 channels, plus the camera head's 1 layer x 4 iterations x (K, V) x 256 channels, in
    float32."""
    from tests.pipeline_support import BUILDING, cli
    result = cli("stream", str(BUILDING), "--preset", "demo", "--max-frames", "3")
    assert result.exit_code == 0, result.output
    assert "built-in demo weights" in result.output and "RANDOM" not in result.output.upper()
    assert "3 frames at 126x98" in result.output
    rows = [cells for cells in map(str.split, result.output.splitlines())
            if len(cells) == 5 and cells[0].endswith(".jpg")]
    per_frame = (6 * 2 * 257 * 128 + 1 * 4 * 2 * 256) * 4 / 2**20
    assert [float(r[2]) for r in rows] == [round(per_frame * k, 1) for k in (1, 2, 3)]
