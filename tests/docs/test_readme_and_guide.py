"""README.md and docs/user_guide.md against the real ``prex``: every command line they show parses,
every flag a command's section names is in that command's ``--help``, the guide's ``prex hil``
table is the command's output (``-m slow``), and the README's table names the run it comes from.

``test_user_guide.py`` runs the guide's marked examples; this file checks the prose around them.
"""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from prex_ctrl.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
GUIDE = (ROOT / "docs" / "user_guide.md").read_text()
COMMANDS = ("hil", "wind", "run", "layers", "replay", "tune", "survey", "emulate", "monitor")


def command_lines(text: str) -> list[str]:
    """The ``prex ...`` lines of the shell/console code blocks (prompt and comments removed)."""
    lines = []
    for kind, block in re.findall(r"```(bash|console|sh)\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.strip()
            if kind == "console" and not line.startswith("$ "):
                continue  # the command's output
            line = line.removeprefix("$ ")
            line = re.sub(r"^\S*/?\.venv/bin/", "", line)
            if line.startswith("prex ") or line == "prex":
                lines.append(line.split("  #")[0].split(" # ")[0].strip().removesuffix(" &").strip())
    return lines


def help_text(command: str) -> str:
    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices[command]  # the real parser, not a copy
    return sub.format_help()


@pytest.mark.parametrize("doc", ["README.md", "docs/user_guide.md"])
def test_every_command_line_shown_parses(doc):
    text = (ROOT / doc).read_text()
    lines = command_lines(text)
    assert lines, f"{doc}: no prex command lines found"
    for line in lines:
        argv = shlex.split(line)[1:]
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"{doc}: `{line}` is refused by the parser (exit {exc.code})")


def sections(text: str) -> dict[str, str]:
    """The guide's text per command: from its ``### `prex NAME` `` heading to the next heading."""
    out = {}
    for match in re.finditer(r"^### `prex (\w+)`.*?$(.*?)(?=^##)", text, flags=re.S | re.M):
        out[match.group(1)] = match.group(2)
    return out


def test_every_flag_a_command_section_names_is_in_its_help():
    found = sections(GUIDE)
    assert set(found) >= {"wind", "layers", "replay", "tune", "survey", "run"}, sorted(found)
    for command, text in found.items():
        # flags of other commands named in passing ("as for `prex layers`") are written with it
        own = re.sub(r"`prex (?!%s\b)\w+[^`]*`" % command, "", text)
        flags = set(re.findall(r"`(--[a-z][a-z0-9-]*)", own))
        helped = help_text(command)
        missing = sorted(f for f in flags if f not in helped)
        assert not missing, f"prex {command}: the guide names {missing}, its --help does not"


def test_readme_commands_table_names_real_commands_and_flags():
    rows = re.findall(r"^\| `prex (\w+)([^`]*)` \|", README, flags=re.M)
    assert {name for name, _ in rows} == set(COMMANDS)
    for name, rest in rows:
        for flag in re.findall(r"--[a-z][a-z0-9-]*", rest):
            assert flag in help_text(name), f"README: prex {name} {flag} is not in its --help"


def test_the_readme_table_names_the_run_it_comes_from_and_the_guide_agrees():
    caption = re.search(r"(\d+) s of sky, seed (\d+),\s+statistics after ([0-9.]+) s \(`python "
                        r"(benchmarks/bench_closed_loop.py) --seconds (\d+)`\)", README)
    assert caption, "README: the closed-loop table's caption no longer says which run it is"
    assert caption.group(1) == caption.group(5)
    done = subprocess.run([sys.executable, str(ROOT / caption.group(4)), "--help"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "--seconds" in done.stdout
    # The guide does not claim the README's table for its own (shorter) command.
    assert "the default 15 s gives" not in GUIDE
    assert f"{caption.group(1)} s of sky per mode from `python {caption.group(4)} --seconds {caption.group(5)}`" \
        in " ".join(GUIDE.split())


def guide_hil_table() -> tuple[str, list[str]]:
    match = re.search(r"```text\n(bright \(vlti_gravity\), residual OPD per baseline:\n.*?)```\n\n\(that is the "
                      r"first table of `(prex hil[^`]*)`", GUIDE, flags=re.S)
    assert match, "the guide's prex hil table or its command is missing"
    return match.group(1).strip(), shlex.split(match.group(2))[1:]


def test_the_guide_table_is_the_shape_the_command_prints():
    from prex_ctrl.hil.in_process import format_table  # noqa: F401 - the table's printer exists

    table, argv = guide_hil_table()
    args = build_parser().parse_args(argv)
    assert args.command == "hil" and args.config is None
    seconds = re.search(r"statistics after [0-9.]+ s of (\d+) s", table).group(1)
    assert float(seconds) == args.seconds


@pytest.mark.slow
def test_the_guide_table_is_the_command_output():
    table, argv = guide_hil_table()
    done = subprocess.run([sys.executable, "-m", "prex_ctrl", *argv, "--quiet"], capture_output=True,
                          text=True, timeout=1800)
    assert done.returncode == 0, done.stderr
    assert table in done.stdout
