"""The README as a user's page: its size, its first screen, its commands against .ci/run and the command line, no lab
notebook in it, and every link of it and of docs/ resolving."""

from __future__ import annotations

import re
import shlex

import pytest

from tests.doc_helpers import REPO, doc_block

README = (REPO / "README.md").read_text(encoding="utf-8")
#: the README's size limit (the issue's goal is 40 kB; past 45 kB this test fails)
MAX_BYTES = 45_000
DOCS = sorted((REPO / "docs").glob("*.md"))


def _blocks(text: str, lang: str) -> list[str]:
    """Every ```lang block of ``text``."""
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(text: str) -> set[str]:
    """The anchors of a Markdown page's headings (fenced blocks skipped; repeated headings get -1, -2, ...)."""
    seen: dict[str, int] = {}
    anchors = set()
    for heading in re.findall(r"^#{1,6} (.+)$", re.sub(r"```.*?```", "", text, flags=re.S), flags=re.M):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        anchors.add(slug if n == 0 else f"{slug}-{n}")
        seen[slug] = n + 1
    return anchors


def test_the_readme_stays_under_its_size_limit():
    size = len(README.encode("utf-8"))
    assert size <= MAX_BYTES, f"README.md is {size} bytes (limit {MAX_BYTES}): move reference material to docs/"


def test_the_first_screen_says_what_it_is_shows_a_picture_and_the_status():
    first = README[:README.index("## Install and quick start")]
    assert len(first.encode("utf-8")) < 4500, "the first screen grew: keep it to what it is, a picture, the status"
    picture = re.search(r"!\[[^\]]+\]\(([^)]+)\)", first)
    assert picture and not picture.group(1).startswith(("http", "/")), "a picture by a relative path"
    assert (REPO / picture.group(1)).is_file(), picture.group(1)
    assert "arxiv.org/abs/2106.04195" in first
    for claim in ("2 CPU cores", "No GPU has run it yet", "not yet DIS", "still behind Farneback",
                  "far from the paper's −30 %", "worse than zero flow"):
        assert claim in first, claim


def test_the_install_runs_without_test_extras_and_the_test_command_is_ci_s():
    install = doc_block("README.md", "bash", where=lambda b: b.strip().endswith("distillflow run"),
                        what="installing and running `distillflow run`")
    assert "pip install -q -e ." in install and "[test]" not in install
    assert README.index(install) < README.index("## Python API")
    tests = doc_block("README.md", "bash", where=lambda b: "-m pytest" in b, what="running the tests")
    assert README.index(tests) < README.index("## Python API")
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    commands = [ln for ln in ci if ln.strip() and not ln.startswith(("#", "set ", "cd ", "export "))]
    assert [ln.strip() for ln in tests.strip().splitlines()] == [ln.strip() for ln in commands], \
        "README's test command and .ci/run differ: keep them identical"


def test_no_commit_hashes_machine_load_notes_or_suite_times_in_the_readme():
    hashes = [w for w in re.findall(r"\b[0-9a-f]{7,40}\b", README) if re.search(r"\d", w) and re.search(r"[a-f]", w)]
    assert not hashes, f"commit hashes in README.md (they belong in docs/results.md): {hashes}"
    for note in ("load average", "heavy load", "under load", "suite takes", "Intel Xeon", "AMD EPYC"):
        assert note.lower() not in README.lower(), note


def test_the_readme_cites_the_paper():
    bib = doc_block("README.md", "bibtex", where=lambda b: "@article" in b, what="with the paper's @article")
    for field in ("Learning by Distillation: A Self-Supervised Learning Framework for Optical Flow Estimation",
                  "Liu, Pengpeng", "Lyu, Michael R.", "King, Irwin", "Xu, Jia",
                  "IEEE Transactions on Pattern Analysis and Machine Intelligence", "2106.04195"):
        assert field in bib, field
    assert bib.count("{") == bib.count("}")


def test_every_distillflow_command_the_readme_shows_parses():
    """Each `distillflow ...` line of the README's bash blocks is accepted by the command's parser (not run)."""
    from distillflow.orchestrator.cli import build_parser

    parser = build_parser()
    lines = []
    for block in _blocks(README, "bash"):
        text = block.replace("\\\n", " ")
        lines += [ln.split("#", 1)[0] if " #" in ln else ln for ln in text.splitlines()]
    commands = [shlex.split(ln.strip()) for ln in lines if ln.strip().startswith("distillflow ")]
    assert len(commands) >= 8, commands
    for argv in commands:
        try:
            parser.parse_args(argv[1:])
        except SystemExit as exc:
            pytest.fail(f"README command does not parse ({exc}): {shlex.join(argv)}")


@pytest.mark.parametrize("page", [REPO / "README.md", *DOCS], ids=lambda p: p.name)
def test_every_local_link_and_anchor_resolves(page):
    text = page.read_text(encoding="utf-8")
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", prose):
        if re.match(r"[a-z]+:", target):
            continue  # https:, mailto:
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(target)
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text(encoding="utf-8")):
            broken.append(target)
    assert not broken, f"{page.relative_to(REPO)}: links that lead nowhere: {broken}"


def test_what_left_the_readme_is_in_docs():
    """The reference sections that moved out are each a page of docs/, and the README points at each."""
    for page, heading in (("guarantees.md", "# Guarantees"), ("limits.md", "# Limits"),
                          ("cluster.md", "## Running on a cluster"), ("data.md", "## The paper's data protocols"),
                          ("data.md", "## Pseudo-label shards"), ("gpu.md", "## Projection of the `paper` preset"),
                          ("results.md", "## Results summary"), ("development.md", "# Development")):
        text = (REPO / "docs" / page).read_text(encoding="utf-8")
        assert re.search(rf"^{re.escape(heading)}", text, flags=re.M), (page, heading)
        assert f"](docs/{page}" in README, page


def test_the_quick_start_infer_and_eval_lines_run_as_written(tmp_path):
    """The quick start's `distillflow infer` and `distillflow eval` lines, run as written in a folder holding
    runs/demo and the two frames they name (the `run` lines are the pipeline tests' business)."""
    import subprocess
    import sys

    import cv2

    from tests.test_api import _checkpoint, _frames

    block = doc_block("README.md", "bash", where=lambda b: "distillflow run --preset tiny" in b,
                      what="of the quick start")
    lines = [shlex.split(ln.split(" #", 1)[0]) for ln in block.strip().splitlines()]
    runnable = [a for a in lines if a[:2] in (["distillflow", "infer"], ["distillflow", "eval"])]
    assert len(runnable) == 2, lines
    _checkpoint(tmp_path / "runs" / "demo" / "student")
    (tmp_path / "runs" / "demo" / "config.yaml").write_text("preset: demo\n")
    infer = runnable[0]
    frames = [a for a in infer if a.endswith(".png") and infer[infer.index(a) - 1] not in ("--vis", "--confidence")]
    for name, img in zip(frames, _frames()):
        cv2.imwrite(str(tmp_path / name), img[..., ::-1])
    for argv in runnable:
        proc = subprocess.run([sys.executable, "-m", "distillflow", *argv[1:]], cwd=tmp_path, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, (argv, proc.stderr)
    written = [infer[infer.index(flag) + 1] for flag in ("-o", "--vis", "--confidence") if flag in infer]
    assert len(written) == 3 and all((tmp_path / w).stat().st_size > 0 for w in written), written
