"""The docs say what runs: every ``fastunc ...`` command shown in README.md, docs/RESULTS.md and
docs/BENCHMARKS.md names a real command (and subcommand) whose ``--help`` works and whose ``--options`` exist;
every ``python scripts/NAME.py`` names a script that has the options shown; every local link and every
``bench/...`` raw file exists; README ≤ 200 lines and RESULTS ≤ 400 (issue 39).

One parser is built in-process (no subprocess per command), so the whole file takes a few seconds.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from fastunc.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "RESULTS.md", ROOT / "docs" / "BENCHMARKS.md"]
LINKED_DOCS = DOCS + [ROOT / "docs" / "DESIGN.md", ROOT / "docs" / "FORMATS.md"]


_FENCE = re.compile(r"```[^\n]*\n(.*?)```", re.S)
_SPAN = re.compile(r"`([^`\n]+(?:\n[^`\n]+)*)`")
_PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.\.\.)?$|^\[.*\]$")
_OPTION = re.compile(r"(?<![\w\-\[])(--?[a-zA-Z][a-zA-Z0-9\-]*)")


def _code_texts(path: Path) -> list[str]:
    """Code shown in a markdown file: each line of a fenced block, and each inline span (joined over line breaks)."""
    text = path.read_text(encoding="utf-8")
    out = []
    for block in _FENCE.findall(text):
        out.extend(block.splitlines())
    prose = _FENCE.sub("", text)
    out.extend(" ".join(span.split()) for span in _SPAN.findall(prose))
    return out


def _commands(texts: list[str], prog: str) -> list[str]:
    """The shell commands starting with ``prog`` (split at ``&&``, ``;``, ``|``; ``#`` comments dropped)."""
    cmds = []
    for t in texts:
        t = t.split(" # ")[0]
        for part in re.split(r"&&|;|\|(?=\s)", t):
            part = part.strip().rstrip("`,.")
            if part.startswith(prog + " ") or part == prog:
                cmds.append(part)
    return cmds


def _fastunc_commands() -> list[tuple[str, str]]:
    return [(p.name, c) for p in DOCS for c in _commands(_code_texts(p), "fastunc")]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


@pytest.fixture(scope="module")
def parser():
    return build_parser()


def test_the_docs_show_commands():
    cmds = [c for _, c in _fastunc_commands()]
    assert any(c.startswith("fastunc demo") for c in cmds)
    # the quickstart and the one-line-per-command list are in the README
    readme = [c for name, c in _fastunc_commands() if name == "README.md"]
    shown = {c.split()[1] for c in readme if len(c.split()) > 1}
    for command in ("demo-scene", "fit", "eval", "candidates", "render", "scr", "localize", "select", "pipeline",
                    "demo", "sweep", "view", "export", "bench-kernels"):
        assert command in shown, f"README shows no `fastunc {command}` line"


def test_every_fastunc_command_in_the_docs_exists_with_its_options(parser):
    top = _subcommands(parser)
    checked, problems = set(), []
    for doc, cmd in _fastunc_commands():
        words = cmd.replace("[", " ").replace("]", " ").split()[1:]
        words = [w for w in words if w not in ("-v", "-vv", "--verbose")]
        if not words or _PLACEHOLDER.match(words[0]):
            continue  # `fastunc COMMAND --help`, `fastunc -v ...`
        path, sub = [words[0]], top.get(words[0])
        if sub is None:
            problems.append(f"{doc}: `{cmd}`: unknown command {words[0]!r}")
            continue
        subsub = _subcommands(sub)
        if subsub:
            if len(words) < 2 or words[1] not in subsub:
                problems.append(f"{doc}: `{cmd}`: unknown or missing subcommand of {words[0]!r}")
                continue
            path.append(words[1])
            sub = subsub[words[1]]
        known = _options(sub)
        for opt in _OPTION.findall(" ".join(words[len(path):])):
            if opt not in known:
                problems.append(f"{doc}: `{cmd}`: `fastunc {' '.join(path)}` has no option {opt}")
        key = tuple(path)
        if key not in checked:  # its --help runs (argparse exits 0 after printing it)
            checked.add(key)
            with pytest.raises(SystemExit) as e:
                parser.parse_args([*path, "--help"])
            if e.value.code != 0:
                problems.append(f"`fastunc {' '.join(path)} --help` exited {e.value.code}")
    assert not problems, "\n".join(problems)
    assert len(checked) >= 15


def test_every_script_in_the_docs_exists_with_its_options():
    problems = []
    for doc in DOCS:
        for cmd in _commands(_code_texts(doc), "python"):
            m = re.match(r"python3? (scripts/[\w]+\.py)(.*)", cmd)
            if not m:
                continue
            script = ROOT / m.group(1)
            if not script.is_file():
                problems.append(f"{doc.name}: `{cmd}`: no {m.group(1)}")
                continue
            source = script.read_text(encoding="utf-8")
            for mod in re.findall(r"(?:from|import) fastunc\.(\w+)", source):  # a script's parser may live there
                if (ROOT / "fastunc" / f"{mod}.py").is_file():
                    source += (ROOT / "fastunc" / f"{mod}.py").read_text(encoding="utf-8")
            for opt in _OPTION.findall(m.group(2).replace("[", " ").replace("]", " ")):
                if f'"{opt}"' not in source and f"'{opt}'" not in source:
                    problems.append(f"{doc.name}: `{cmd}`: {m.group(1)} has no option {opt}")
    assert not problems, "\n".join(problems)


def test_length_limits():
    assert len((ROOT / "README.md").read_text(encoding="utf-8").splitlines()) <= 200
    assert len((ROOT / "docs" / "RESULTS.md").read_text(encoding="utf-8").splitlines()) <= 400


def test_bench_files_and_local_links_exist():
    problems = []
    for doc in LINKED_DOCS:
        text = doc.read_text(encoding="utf-8")
        for raw in set(re.findall(r"(?<![\w/.])(?:docs/)?bench/[\w.\-]+\.(?:json|md|png|txt)", text)):
            rel = raw[len("docs/"):] if raw.startswith("docs/") else raw
            if not (ROOT / "docs" / rel).is_file():
                problems.append(f"{doc.name}: {raw} does not exist")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            local = target.split("#")[0]
            if not (doc.parent / local).exists():
                problems.append(f"{doc.name}: link {target} does not exist")
    assert not problems, "\n".join(problems)
