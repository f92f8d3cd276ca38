"""The docs cannot drift from the commands: every `planner COMMAND --flag` that README.md and
docs/*.md show exists in that command's parser, every flag named on its own exists in some
command, and a default the prose states ("`--flag V`, the default", "`--flag V`, N by
default", "`--flag` defaults to `V`") is the parser's. Read from the parser itself
(`planner.cli.build_parser`), so a renamed or removed flag fails here, not in a user's shell."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest
from conftest import ROOT

from planner.cli import build_parser

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: Flags of other programs that the docs name on their own, each with its program.
OTHER_PROGRAMS = {"--non-interactive": "MAVProxy", "--dist": "pytest-xdist"}
FLAG = re.compile(r"--[a-z][a-z0-9-]*")


def _commands() -> dict[str, argparse.ArgumentParser]:
    p = build_parser()
    return next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices


COMMANDS = _commands()
GLOBAL = {"--help", "--version"}


def code_spans(text: str) -> list[tuple[int, str]]:
    """(line number, code): each logical line of a fenced block (continuations joined), then
    each inline `code` span outside the blocks."""
    out = []
    for m in re.finditer(r"```[^\n]*\n(.*?)```", text, re.S):
        first = text[: m.start()].count("\n") + 2
        for k, line in enumerate(m.group(1).replace("\\\n", " ").splitlines()):
            out.append((first + k, line))
    prose = re.sub(r"```.*?```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S)
    for m in re.finditer(r"`([^`\n]+)`", prose):
        out.append((prose[: m.start()].count("\n") + 1, m.group(1)))
    return out


def invocations(code: str) -> list[tuple[str, list[str]]]:
    """The planner commands a piece of code runs: (command, its words up to a comment), for
    `planner CMD ...`, `$P CMD ...` (the README's alias) and a span that starts with a command
    name and a flag (prose such as `serve --sync timer`)."""
    out = []
    for seg in re.split(r"[;&|()]+", code.split(" #")[0]):
        words = seg.split()
        for i, w in enumerate(words[:-1]):
            if (w in ("planner", "$P") or w.endswith("/planner")) and words[i + 1] in COMMANDS:
                out.append((words[i + 1], words[i + 2 :]))
                break
        else:
            if len(words) > 1 and words[0] in COMMANDS and words[1].startswith("--"):
                out.append((words[0], words[1:]))
    return out


def options(cmd: str) -> dict[str, argparse.Action]:
    return {o: a for a in COMMANDS[cmd]._actions for o in a.option_strings}


def problems(text: str) -> list[str]:
    """Every flag the text shows that no command has, or has with another default."""
    found = []
    every = {o for c in COMMANDS for o in options(c)} | GLOBAL
    for line, code in code_spans(text):
        runs = invocations(code)
        for cmd, words in runs:
            known = options(cmd)
            for w in words:
                m = FLAG.match(w)
                if m and m.group(0) not in known and m.group(0) not in GLOBAL:
                    found.append(f"line {line}: `planner {cmd}` has no {m.group(0)}")
        if not runs:
            m = re.fullmatch(r"(--[a-z][a-z0-9-]*)(?:[ =]\S+)?", code.strip())
            if m and m.group(1) not in every and m.group(1) not in OTHER_PROGRAMS:
                found.append(f"line {line}: no planner command has {m.group(1)}")
    found += stated_defaults(text)
    return found


def _default_of(flag: str, cmd: str | None) -> list[str]:
    """The defaults of ``flag`` (of ``cmd``, or of every command that has it), as text."""
    cmds = [cmd] if cmd else [c for c in COMMANDS if flag in options(c)]
    out = []
    for c in cmds:
        a = options(c).get(flag)
        if a is not None:
            d = a.default
            out.append(" ".join(map(str, d)) if isinstance(d, list | tuple) else f"{d:g}" if isinstance(d, float)
                       else str(d))  # fmt: skip
    return out


def stated_defaults(text: str) -> list[str]:
    """Defaults the prose states, against the parser's."""
    found = []
    prose = re.sub(r"\s+", " ", text)
    forms = [
        # `planner CMD ... --flag V ...`, the default  /  `--flag V` (the default)
        (r"`([^`]+)`,? \(?the default\b", lambda m: [(m.group(1), None)]),
        # `--flag V`, N by default  /  `--flag` (N s by default
        (r"`(--[a-z][a-z0-9-]*)(?: [^`]*)?`,? \(?([0-9.]+)(?: s| m)? by default", lambda m: [(m.group(1), m.group(2))]),
        # `--flag` defaults to `V`
        (r"`(--[a-z][a-z0-9-]*)` defaults to `([^`]+)`", lambda m: [(m.group(1), m.group(2))]),
    ]
    for pattern, pick in forms:
        for m in re.finditer(pattern, prose):
            for code, value in pick(m):
                runs = invocations(code) or [(None, code.split())]
                for cmd, words in runs:
                    for i, w in enumerate(words):
                        if not FLAG.fullmatch(w):
                            continue
                        said = value if value is not None else (words[i + 1] if i + 1 < len(words) else None)
                        have = _default_of(w, cmd)
                        if said is not None and have and said not in have:
                            where = f"planner {cmd} " if cmd else ""
                            found.append(f"'{m.group(0)[:70]}': {where}{w} defaults to {' / '.join(have)}, not {said}")
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_flag_the_docs_show_is_the_commands(doc: Path) -> None:
    """A user who copies a command line from the docs gets no "unrecognized arguments", and a
    default the docs state is the one the command uses."""
    assert problems(doc.read_text()) == []


def test_the_checker_catches_what_drifted() -> None:
    """The checker itself, on the kinds of drift found in the docs before it existed: a flag no
    command has, a flag of another command, a stated default that is not the parser's."""
    text = """
```bash
planner serve --mission small --preflight-timeout 90
```
and `planner evaluate --no-such-flag`; `--made-up` too; `planner train --seeds 3 --teacher both`,
the default; `--teacher` defaults to `auto`; `--slot-timeout 30`, 120 s by default.
"""
    got = problems(text)
    assert not any("--preflight-timeout" in g for g in got), got  # serve has it
    assert any("evaluate` has no --no-such-flag" in g for g in got), got
    assert any("no planner command has --made-up" in g for g in got), got
    assert any("--seeds defaults to 2, not 3" in g for g in got), got
    assert any("--teacher defaults to both, not auto" in g for g in got), got
    assert not any("--slot-timeout" in g for g in got), got  # 120 is serve's default
