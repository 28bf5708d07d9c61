"""The README's snippets are executed or checked, so they stay true."""

import re
import shlex
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def blocks(lang):
    return re.findall(rf"```{lang}\n(.*?)```", README, re.S)


@pytest.mark.parametrize("code", blocks("python"))
def test_python_snippets_run(code):
    exec(compile(code, "README.md", "exec"), {})


# the parts whose README snippets run as they are (the others need a checkpoint or demos)
PART_READMES = ("protocol/README.md", "memory_server/README.md")


@pytest.mark.parametrize("readme", PART_READMES)
def test_part_readme_snippets_run(readme):
    text = (Path(__file__).resolve().parent.parent / readme).read_text()
    codes = re.findall(r"```python\n(.*?)```", text, re.S)
    assert codes
    for code in codes:
        exec(compile(code, readme, "exec"), {})


def test_fleet_config_is_the_shipped_and_tested_file():
    zenoh = pytest.importorskip("zenoh")
    [conf] = blocks("json5")
    root = Path(__file__).resolve().parent.parent
    assert conf == (root / "docker" / "zenoh" / "memd.json5").read_text()
    zenoh.Config.from_json5(conf)


def test_cli_lines_parse(tmp_path):
    from skillmemo.memory_server.cli import build_parser
    from skillmemo.memory_server.daemon import parse_args

    p = build_parser()
    seen = 0
    for block in blocks("bash"):
        for line in block.splitlines():
            line = line.split("#")[0].strip()
            if line.startswith(".venv/bin/"):
                line = line[len(".venv/bin/"):]
            if line.startswith("skillmemo-sim "):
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
    assert "bash scripts/setup.sh && .venv/bin/skillmemo-study --out runs/smoke" in README
    assert (root / "scripts" / "setup.sh").is_file()
    # .ci/run runs the README's test command exactly: the line after "bash scripts/setup.sh && "
    [test_cmd] = [ln.split(" && ", 1)[1] for ln in README.splitlines()
                  if ln.startswith("bash scripts/setup.sh && .venv/bin/python -m pytest")]
    ci = (root / ".ci" / "run").read_text().splitlines()
    assert "bash scripts/setup.sh" in ci and test_cmd in ci, (test_cmd, ci)
