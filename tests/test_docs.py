"""The documentation cannot drift: every rl-train line of the README and the docs composes and validates, every
rl-eval, rl-export and rl-report line uses options that the command's --help shows, the architecture page names
every module of the package, and the testing page every test module."""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from rl_cli.config.schema import validate

from .conftest import REPO, compose_cfg

PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def command_lines(command: str) -> list[tuple[str, str]]:
    """(page, line) for every line of a fenced block that runs ``command``, comments and placeholders kept out."""
    found = []
    for page in PAGES:
        fence = False
        for line in page.read_text().replace("\\\n", " ").splitlines():  # continuation lines joined
            if line.startswith("```"):
                fence = not fence
                continue
            text = line.split(" #", 1)[0].strip()
            if fence and (text.startswith(command + " ") or text == command):
                found.append((page.relative_to(REPO).as_posix(), text))
    return found


RL_TRAIN_LINES = command_lines("rl-train")


def test_the_pages_show_rl_train_lines():
    assert len(RL_TRAIN_LINES) >= 10


@pytest.mark.parametrize(("page", "line"), RL_TRAIN_LINES)
def test_every_rl_train_line_of_the_docs_composes_and_validates(page, line):
    words = shlex.split(line)[1:]
    overrides = [w for w in words if w not in ("-m", "--multirun") and not w.startswith("--")
                 and not w.startswith(("hydra.", "hydra/")) and "<" not in w]
    if any(w in ("--cfg", "--help") for w in words):
        overrides = [w for w in overrides if w not in ("job", "hydra", "all")]
    if "-m" in words or "--multirun" in words:  # a sweep: each of its first values stands for the job
        overrides = [re.sub(r"=([^,]*),.*", r"=\1", w) if "=" in w and "[" not in w else w for w in overrides]
    validate(compose_cfg(overrides))


def test_the_architecture_page_names_every_module_once():
    text = (REPO / "docs" / "contributing" / "architecture.md").read_text()
    package = REPO / "rl_cli"
    for path in sorted(package.rglob("*.py")):
        if path.name == "__init__.py" and path.parent != package and path.parent.parent != package / "algorithms":
            continue  # a subpackage's own __init__ is named by the subpackage
        name = path.name if path.parent.parent != package / "algorithms" else f"{path.parent.name}/"
        assert name in text, f"docs/contributing/architecture.md does not name {path.relative_to(REPO)}"
    for folder in sorted(p for p in package.iterdir() if p.is_dir() and (p / "__init__.py").exists()):
        assert f"{folder.name}/" in text, f"docs/contributing/architecture.md does not name rl_cli/{folder.name}/"


def test_the_testing_page_names_every_test_module():
    text = (REPO / "docs" / "contributing" / "testing.md").read_text()
    for path in sorted((REPO / "tests").glob("test_*.py")):
        assert f"`{path.name}`" in text, f"docs/contributing/testing.md does not name tests/{path.name}"


OTHER_COMMANDS = ("rl-eval", "rl-export", "rl-report")


@functools.cache
def help_text(command: str) -> str:
    result = subprocess.run([str(Path(sys.executable).parent / command), "--help"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, f"{command} --help: exit {result.returncode}: {result.stderr[-500:]}"
    return result.stdout


@pytest.mark.parametrize(("page", "line"), [pl for c in OTHER_COMMANDS for pl in command_lines(c)])
def test_every_other_command_line_of_the_docs_uses_options_its_help_shows(page, line):
    """rl-eval and rl-export take key=value (their --help ends with the keys), rl-report takes --options."""
    words = shlex.split(line)
    shown = help_text(words[0])
    if words[0] == "rl-report":
        unknown = [w.split("=")[0] for w in words[1:] if w.startswith("--") and w.split("=")[0] not in shown]
    else:
        keys = {item.split("=")[0] for item in shown.split("keys:", 1)[1].replace(",", " ").split()}
        unknown = [w.split("=")[0] for w in words[1:] if "=" in w and w.split("=")[0] not in keys]
    assert not unknown, f"{page}: `{line}` uses {unknown}, which `{words[0]} --help` does not show"


def test_the_pages_show_every_other_command():
    assert {c for c in OTHER_COMMANDS if command_lines(c)} == set(OTHER_COMMANDS)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_user_pages_state_what_is_true_now_without_dated_measurements(page):
    """Dated measurements go to benchmarks/JOURNAL.md (one entry each, with commit and CPU kind); a page that
    quotes a date is carrying a log."""
    dates = re.findall(r"\b20\d\d-\d\d-\d\d\b", page.read_text())
    assert not dates, f"{page.relative_to(REPO)} quotes {dates}: move the measurement to benchmarks/JOURNAL.md"


CPU_KINDS = r"AuthenticAMD-AVX2|AuthenticAMD-AVX512|GenuineIntel-AVX512 \((?:no )?AMX\)"  # cpu_kind()'s names
COMMIT = r"[^·]*(?:[0-9a-f]{7}|commit not recorded)[^·]*"
JOURNAL_HEADING = re.compile(rf"^## (20\d\d-\d\d-\d\d) · ({CPU_KINDS}) · ({COMMIT}) · \S.*$")


def test_every_journal_entry_has_its_date_cpu_kind_and_commit_newest_first():
    headings = [line for line in (REPO / "benchmarks" / "JOURNAL.md").read_text().splitlines()
                if line.startswith("## ")]
    assert len(headings) >= 20
    bad = [h for h in headings if not JOURNAL_HEADING.match(h)]
    assert not bad, f"journal entries without date · CPU kind · commit · what: {bad[:3]}"
    dates = [JOURNAL_HEADING.match(h).group(1) for h in headings]
    assert dates == sorted(dates, reverse=True), "benchmarks/JOURNAL.md is newest first"


def test_rl_train_help_lists_the_groups_a_user_chooses_and_its_examples_compose():
    """The groups are conf/'s folders (not the typed schemas behind them), and every example line of the header
    composes and validates, as the pages' lines do."""
    shown = help_text("rl-train")
    listed = re.findall(r"^([\w/]+): ", shown.split("== Configuration groups ==")[1].split("== Config ==")[0], re.M)
    groups = sorted(p.name for p in (REPO / "conf").iterdir() if p.is_dir() and p.name != "hydra")
    assert listed == groups
    examples = [line.split("  ")[1].strip() for line in shown.splitlines() if line.startswith("  rl-train ")]
    assert len(examples) >= 3
    for line in examples:
        test_every_rl_train_line_of_the_docs_composes_and_validates("rl-train --help", line)
