"""The README's offline shell commands run as written (no stub, no network, no training).

Each command is extracted from the README's ``sh`` blocks; the ones that need a vehicle, a
camera, a stub, a prior run's output or minutes of training are the documented skips.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()

#: Offline commands: the README must show them and they must exit 0.
OFFLINE = (
    "companion --help",
    "companion fly --help",
    "companion demo --help",
    "sitl-stub --help",
    "companion predict --image docs/demo/box.png",
    "companion synthesize --box-class 5",
    "companion boxes --out data/boxes --n 200 --seed 7",
    "companion predict --image data/boxes --json",
)


def _readme_commands() -> list[str]:
    cmds = []
    for block in re.findall(r"```sh\n(.*?)```", README, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #", 1)[0].strip()
            if line:
                cmds.append(line)
    return cmds


def test_the_offline_commands_are_in_the_readme():
    # GIVEN the README's sh blocks  THEN every offline command listed here is shown there
    shown = _readme_commands()
    missing = [c for c in OFFLINE if c not in shown]
    assert not missing, missing


@pytest.mark.parametrize("command", OFFLINE)
def test_readme_offline_command_runs(command, tmp_path):
    # GIVEN a scratch copy of what the commands read (the demo photo), run in a scratch folder
    (tmp_path / "docs" / "demo").mkdir(parents=True)
    (tmp_path / "docs" / "demo" / "box.png").write_bytes((REPO / "docs" / "demo" / "box.png").read_bytes())
    if command.endswith("data/boxes --json"):  # needs the boxes rendered by the command before it
        subprocess.run([sys.executable, "-m", "companion.cli", "boxes", "--out", "data/boxes", "--n", "20",
                        "--seed", "7"], cwd=tmp_path, check=True, capture_output=True, timeout=300)
    argv = shlex.split(command)
    module = {"companion": "companion.cli", "sitl-stub": "sitl_stub"}[argv[0]]
    # WHEN it runs as written
    proc = subprocess.run([sys.executable, "-m", module, *argv[1:]], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)})
    # THEN it exits 0 without a traceback, and prints something
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert proc.stdout.strip()
    if command == "companion synthesize --box-class 5":  # the flight's configuration, certified
        assert "result: PASS" in proc.stdout and "motor lag 0.03 s" in proc.stdout and "lookahead" in proc.stdout
    if command.startswith("companion predict --image docs"):
        assert re.search(r"box\.png\s+5\s", proc.stdout)


def test_help_shows_each_default_once_and_no_docstring_markup():
    # WHEN the fly and demo help are printed
    for sub in ("fly", "demo", "synthesize", "predict"):
        text = subprocess.run([sys.executable, "-m", "companion.cli", sub, "--help"], capture_output=True,
                              text=True, timeout=60).stdout
        # THEN no option states its default twice, and no reST markup leaks
        options = re.split(r"\n  (?=-)", text.split("options:", 1)[1])
        twice = [o.split()[0] for o in options if len(re.findall(r"(?<![{,])\bdefault\b(?![,}])", o.lower().replace("default: default", "default: x"))) > 1]
        assert not twice, (sub, twice)
        assert "(default: None)" not in text, sub
        assert "``" not in text and "::\n" not in text, sub
    demo = subprocess.run([sys.executable, "-m", "companion.cli", "demo", "--help"], capture_output=True,
                          text=True, timeout=60).stdout
    assert "idob-misclassified" in demo.split("--modes", 1)[1]


def test_subcommand_error_prints_the_subcommands_usage():
    proc = subprocess.run([sys.executable, "-m", "companion.cli", "demo", "--bogus"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("usage: companion demo") and "--bogus" in proc.stderr


def test_stub_help_has_no_markup_and_its_command_is_optional():
    # WHEN the stub's help is printed
    text = subprocess.run([sys.executable, "-m", "sitl_stub", "--help"], capture_output=True, text=True,
                          timeout=60).stdout
    # THEN no reST markup leaks, no default is shown as None, and `bench` reads as optional
    assert "``" not in text and "--------" not in text and "\n:\n" not in text
    assert "(default: None)" not in text
    usage = text.split("\n\n", 1)[0]
    assert "[bench]" in usage and "{bench}" not in usage


# ----------------------------------------------------------------------------- figures and their sources
#: The user's guide's length limit (its history lives in docs/).
GUIDE_MAX_LINES = 250
#: A quoted figure: a number with a unit, a percentage or a ratio, or any decimal number.
_FIGURE = re.compile(r"(?<![\w.-])\d+(?:\.\d+)?\s?(?:mm|cm|ms|s|m|%|x|kg|Hz|MB|GB|N|flights/s|msg/s|runs/s)(?![\w])"
                     r"|(?<![\w.-])\d+\.\d+(?![\w.])")
#: What makes a block's figures reproducible: a link into docs/, or a command in a code span.
_SOURCE = re.compile(r"\]\((?:\.\./)?docs/[^)]*\)|\]\((?!https?:)[\w.-]+\.md[^)]*\)"
                     r"|`(?:companion|sitl-stub|python -m (?:bench|pytest|companion)|python bench/)[^`]*`")


def _guide_blocks(text: str) -> list[tuple[int, str]]:
    """(first line number, text) of each paragraph, list or table outside code blocks and headings."""
    blocks, current, start, fenced = [], [], 0, False
    for n, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
            line = ""
        if fenced or line.startswith("#") or not line.strip():
            if current:
                blocks.append((start, "\n".join(current)))
            current = []
            continue
        if not current:
            start = n
        current.append(line)
    if current:
        blocks.append((start, "\n".join(current)))
    return blocks


def unsourced_figures(text: str) -> list[str]:
    """Figures in ``text`` whose block neither links to docs/ nor names a command, nor follows a
    caption (a block ending in ':') that does."""
    missing, previous = [], ""
    for start, block in _guide_blocks(text):
        # figures inside code spans are commands and flags, and a link's target is not a figure
        plain = re.sub(r"`[^`]*`", "", re.sub(r"\]\([^)]*\)", "]", block))
        plain = re.sub(r"Python \d+\.\d+", "Python", plain)
        figures = _FIGURE.findall(plain)
        caption = previous.rstrip().endswith(":") and _SOURCE.search(previous)
        if figures and not (_SOURCE.search(block) or caption):
            missing.append(f"line {start}: {', '.join(figures[:4])} in {block[:80]!r}")
        previous = block
    return missing


GUIDES = [REPO / "README.md"]


@pytest.mark.parametrize("path", GUIDES, ids=lambda p: p.name)
def test_every_figure_in_the_guide_is_made_by_a_command_or_points_to_a_doc(path):
    text = path.read_text()
    # GIVEN the guide THEN it is short, every figure sits in a block that names the command that
    # makes it or links to the doc that dates it, and every doc it links to exists
    assert len(text.splitlines()) <= GUIDE_MAX_LINES
    assert not unsourced_figures(text), unsourced_figures(text)
    for target in re.findall(r"\]\(((?:docs/)?[\w./-]+\.(?:md|png))(?:#[^)]*)?\)", text):
        assert (path.parent / target).is_file() or (REPO / target).is_file(), target


def test_the_figure_check_catches_an_unsourced_figure_and_accepts_a_sourced_one():
    # GIVEN blocks with figures, with and without a source
    bare = "The drone dips 8.9 mm at the grasp.\n"
    linked = "The drone dips 8.9 mm at the grasp ([results](docs/results.md)).\n"
    command = "`companion demo` measures a dip of 8.9 mm.\n"
    captioned = "From `companion demo`:\n\n| run | dip |\n|---|---|\n| cdob | 8.9 mm |\n"
    plain = "Python 3.11, two terminals, port 14540 (`--speed 2`).\n"
    # THEN only the bare one is reported
    assert unsourced_figures(bare) and not unsourced_figures(linked)
    assert not unsourced_figures(command) and not unsourced_figures(captioned) and not unsourced_figures(plain)
    assert unsourced_figures("A ratio of 0.70 at the median.\n")


def test_the_guide_shows_the_offline_commands_and_the_two_setup_commands_first():
    text = README
    shown = [line.split("  #", 1)[0].strip() for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S)
             for line in block.splitlines() if line.strip()]
    assert [c for c in OFFLINE if c not in shown] == []
    assert shown[0].endswith("companion demo") and shown[1].endswith("python -m pytest -q")
