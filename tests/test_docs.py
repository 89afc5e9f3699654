"""The README and docs/ stay true to the code: links resolve, every `marlrefine ...` command
shown parses with the CLI's own parser, and the configs, policies and examples it names exist."""

import argparse
import re
import shlex
from pathlib import Path

import pytest

from marlrefine.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
SUBCOMMANDS = sorted(next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices)
SUBCOMMAND = rf"(\.venv/bin/)?marlrefine ({'|'.join(SUBCOMMANDS)}) "
PAGES = [ROOT / "README.md", ROOT / "BENCHMARKS.md", *sorted((ROOT / "docs").rglob("*.md"))]


def shown_commands(text: str) -> list[str]:
    """`marlrefine ...` lines of fenced blocks, and inline `marlrefine ...` code spans (which may
    wrap across lines); synopsis lines with placeholders (CONFIG, [--flag]) are not commands."""
    commands = []
    for block in re.findall(r"```(?:bash|sh)?\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            if re.match(SUBCOMMAND, line):
                commands.append(line)
    without_blocks = re.sub(r"```.*?```", "", text, flags=re.S)
    for span in re.findall(r"`([^`]+)`", without_blocks):
        span = " ".join(span.split())
        if re.match(SUBCOMMAND, span):
            commands.append(span)
    return [c for c in commands if not re.search(r"(?<![\w./-])[A-Z][A-Z_:]*(?![\w-])|[\[|]", c)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    text = re.sub(r"`[^`]*`", "", re.sub(r"```.*?```", "", page.read_text(), flags=re.S))
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to missing {target}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_commands_shown_parse_and_name_files_that_exist(page):
    parser = build_parser()
    for command in shown_commands(page.read_text()):
        argv = shlex.split(command)[1:]
        try:
            parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"{page.relative_to(ROOT)}: `{command}` does not parse")
        for arg in argv:
            if re.match(r"(configs|policies|examples)/", arg):
                assert (ROOT / arg).exists(), f"{page.relative_to(ROOT)}: `{command}` names missing {arg}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_scripts_and_files_named_exist(page):
    for path in re.findall(r"\b((?:benchmarks|examples|configs)/[\w-]+\.(?:py|toml))\b", page.read_text()):
        assert (ROOT / path).exists(), f"{page.relative_to(ROOT)} names missing {path}"


def test_the_pages_show_commands_at_all():
    """The extraction finds what it should (so the test above cannot pass by finding nothing)."""
    readme = shown_commands((ROOT / "README.md").read_text())
    assert ".venv/bin/marlrefine run configs/gridworld.toml --out runs/gw" in readme
    shown = [c for p in PAGES for c in shown_commands(p.read_text())]
    assert len(shown) >= 20
    # every subcommand of the CLI is shown, and so parsed, somewhere in the docs
    assert {shlex.split(c)[1] for c in shown} == set(SUBCOMMANDS) >= {"certify", "check-env", "import", "export"}
