"""The README's and docs' relative links lead somewhere: every linked file exists and every #anchor is a
heading of the file it names (GitHub's heading slugs), so moving a section cannot leave a dead link; and every
``python run.py ...`` command they print composes with the current conf/ (a renamed or removed setting fails
here, not for the reader who copies the command)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code or not line.startswith("#"):
            continue
        s = slug(line.lstrip("#"))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def test_slug_follows_github() -> None:
    assert slug(" Session 22: the 54.9-minute pipeline shipped as `method=ours_fast`, and run again") == (
        "session-22-the-549-minute-pipeline-shipped-as-methodours_fast-and-run-again")
    assert slug("Sim-to-real robustness (issue 7)") == "sim-to-real-robustness-issue-7"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(doc: Path) -> None:
    dead = []
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        if not path.exists():
            dead.append(f"{target} (no file {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path})")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            dead.append(f"{target} (no heading #{anchor} in {path.relative_to(ROOT)})")
    assert not dead, f"{doc.relative_to(ROOT)}: dead links: " + "; ".join(dead)


RUN = re.compile(r"python run\.py([^`\n|#;&)]*)")


def run_commands(text: str) -> list[list[str]]:
    """The overrides of every concrete ``python run.py`` command in a Markdown text: continuation lines joined;
    commands with placeholders (``<s>``, ``...``, ``method=M``) and the docs' examples of a user's own method file
    (``# conf/method/<name>.yaml: python run.py ...``) left out; a -m sweep's lists taken at their first value."""
    text = re.sub(r"\\\n\s*", " ", text)
    out = []
    for m in RUN.finditer(text):
        line_start = text.rfind("\n", 0, m.start()) + 1
        raw = m.group(1)
        if "<" in raw or "..." in raw or re.search(r"=[A-Z]\b", raw) or "conf/method/" in text[line_start:m.start()]:
            continue
        tokens = shlex.split(raw)
        sweep = "-m" in tokens or "--multirun" in tokens
        overrides = []
        for t in tokens:
            if "=" not in t or t.startswith(("hydra.", "hydra/")):  # Hydra's own settings: not in conf/
                continue
            key, _, value = t.partition("=")
            if sweep and "," in value and not value.startswith(("[", "{")):
                value = value.split(",")[0]
            overrides.append(f"{key}={value}")
        out.append(overrides)
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_documented_run_commands_compose(doc: Path) -> None:
    from hydra import compose, initialize_config_dir

    failed = []
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for overrides in run_commands(doc.read_text()):
            try:
                compose("config", overrides=overrides)
            except Exception as err:  # hydra's errors: unknown key, missing config group option, bad value
                failed.append(f"python run.py {' '.join(overrides)}: {str(err).splitlines()[0]}")
    assert not failed, f"{doc.relative_to(ROOT)}: commands that no longer compose: " + "; ".join(failed)


def test_run_commands_are_found_and_cleaned() -> None:
    text = ("`python run.py method=ours scenario=dense` and\n```bash\npython run.py -m method=orca_f,apf_f \\\n"
            "  scenario=sparse,dense hydra/launcher=parallel \"distill.stages=[[0,0],[5,2]]\"\n"
            "python run.py method=<m>  # a placeholder\n  # conf/method/mine.yaml: python run.py method=mine\n```\n")
    assert run_commands(text) == [["method=ours", "scenario=dense"],
                                  ["method=orca_f", "scenario=sparse", "distill.stages=[[0,0],[5,2]]"]]
    assert sum(len(run_commands(d.read_text())) for d in DOCS) > 100  # the docs' commands are really read
