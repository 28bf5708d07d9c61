"""The snippets of the README and of the guides in docs/ are executed or checked, so they stay
true, and every relative link in them (and in the part READMEs) reaches a file and a heading."""

import importlib.util
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
# the README and the guides: (name, text)
DOCS = [("README.md", README)] + [(f"docs/{f.name}", f.read_text()) for f in sorted((ROOT / "docs").glob("*.md"))]


def blocks(lang):
    """(doc, code) of every ```lang block of the README and the guides."""
    return [(name, code) for name, text in DOCS for code in re.findall(rf"```{lang}\n(.*?)```", text, re.S)]


def test_the_guides_have_their_snippets():
    assert {name for name, _ in blocks("python")} >= {"docs/memory-daemon.md"}
    assert [name for name, _ in blocks("json5")] == ["docs/fleet.md"]


@pytest.mark.parametrize("doc,code", blocks("python"))
def test_python_snippets_run(doc, code):
    exec(compile(code, doc, "exec"), {})


# the parts whose README snippets run as they are (the others need a checkpoint or demos)
PART_READMES = ("protocol/README.md", "client/README.md", "memory_server/README.md")


@pytest.mark.parametrize("readme", PART_READMES)
def test_part_readme_snippets_run(readme):
    text = (Path(__file__).resolve().parent.parent / readme).read_text()
    codes = re.findall(r"```python\n(.*?)```", text, re.S)
    assert codes
    for code in codes:
        exec(compile(code, readme, "exec"), {})


def test_fleet_config_is_the_shipped_and_tested_file():
    zenoh = pytest.importorskip("zenoh")
    [(_, conf)] = blocks("json5")
    root = ROOT
    assert conf == (root / "docker" / "zenoh" / "memd.json5").read_text()
    zenoh.Config.from_json5(conf)


def test_cli_lines_parse(tmp_path):
    from skillmemo.memory_server.cli import build_parser
    from skillmemo.memory_server.daemon import parse_args

    p = build_parser()
    seen = 0
    for _, block in blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():  # continuation lines joined
            line = line.split("#")[0].strip()
            if line.startswith(".venv/bin/"):
                line = line[len(".venv/bin/"):]
            if line.startswith("torchrun ") and " -m skillmemo.policy_client " in line:
                line = "skillmemo-policy " + line.split(" -m skillmemo.policy_client ", 1)[1]
            if line.startswith("skillmemo-policy "):
                if importlib.util.find_spec("torch") is None:  # the core-only install: the policy part is absent
                    continue
                from skillmemo.policy_client.cli import build_parser as policy_parser

                policy_parser().parse_args(shlex.split(line)[1:])
                seen += 1
            elif line.startswith("skillmemo-sim "):
                from skillmemo.sim_bridge.cli import build_parser as sim_parser

                sim_parser().parse_args(shlex.split(line)[1:])
                seen += 1
            elif line.startswith("skillmemo-mem "):
                p.parse_args(shlex.split(line)[1:])
                seen += 1
            elif line.startswith("skillmemo-study "):
                from skillmemo.study.cli import parse_args as study_args

                study_args(shlex.split(line)[1:])  # the main study or any subcommand
                seen += 1
            elif line.startswith("skillmemo-robot "):
                from skillmemo.study.fleet import build_parser as fleet_parser

                fleet_parser().parse_args(shlex.split(line)[1:])
                seen += 1
            elif line.startswith("skillmemo-memd"):
                argv = shlex.split(line)[1:]
                conf = tmp_path / "any.json5"
                conf.write_text("{}")  # the README's config files live on the user's machine; any valid one parses
                argv = [a if not a.endswith(".json5") else str(conf) for a in argv]
                parse_args(argv)
                seen += 1
    assert seen >= 10


def test_fresh_machine_commands_point_at_real_files():
    root = Path(__file__).resolve().parent.parent
    assert "bash scripts/setup.sh && .venv/bin/skillmemo-study --out runs/quick" in README
    assert (root / "scripts" / "setup.sh").is_file()
    # .ci/run runs the README's test command exactly: the line after "bash scripts/setup.sh && "
    [test_cmd] = [ln.split(" && ", 1)[1] for ln in README.splitlines()
                  if ln.startswith("bash scripts/setup.sh && .venv/bin/python -m pytest")]
    ci = (root / ".ci" / "run").read_text().splitlines()
    assert "bash scripts/setup.sh" in ci and test_cmd in ci, (test_cmd, ci)


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(text: str) -> set[str]:
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # a '# comment' in a code block is no heading
    return {_anchor(m) for m in re.findall(r"^#{1,6} (.+)$", text, re.M)}


LINKED = ["README.md", *(f"docs/{f.name}" for f in sorted((ROOT / "docs").glob("*.md"))),
          *(str(f.relative_to(ROOT)) for f in sorted(ROOT.glob("*/README.md")))]


@pytest.mark.parametrize("doc", LINKED)
def test_relative_links_reach_a_file_and_heading(doc):
    """Every relative link of the README, the guides and the part READMEs names a file or folder
    that exists, and its #anchor a heading of that file (text moved between files keeps its links)."""
    src = ROOT / doc
    text = re.sub(r"```.*?```", "", src.read_text(), flags=re.S)
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (src.parent / path).resolve() if path else src
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest.read_text()):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{doc}: " + "; ".join(bad)
