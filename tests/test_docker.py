"""docker/ agrees with the package: extras, entry points, modules, flags, mounted files, configs.

No Docker engine runs here, so the images are not built; this checks everything they name."""

import importlib.util
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
EXTRAS = set(PYPROJECT["project"]["optional-dependencies"]) | {"core"}


def dockerfile(name):
    text = (DOCKER / name).read_text()
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]


@pytest.mark.parametrize("name,extras,entry", [
    ("memd.Dockerfile", {"core"}, "skillmemo-memd"),
    ("robot.Dockerfile", {"policy", "sim"}, "skillmemo-robot"),
])
def test_dockerfiles(name, extras, entry):
    lines = dockerfile(name)
    run = [ln for ln in lines if ln.startswith("RUN ")]
    assert len(run) == 1 and "bash scripts/setup.sh" in run[0]  # the README's install step
    for r in run:
        m = re.search(r"EXTRAS=(\S+)", r)
        assert m and set(m.group(1).split(",")) <= EXTRAS and set(m.group(1).split(",")) == extras
    for ln in lines:
        if ln.startswith("COPY "):
            for src in ln.split()[1:-1]:
                assert (ROOT / src).exists(), src
    copied = {ln.split()[1] for ln in lines if ln.startswith("COPY ")}
    # setuptools installs every package-dir folder, so the image must hold each of them
    assert set(PYPROJECT["tool"]["setuptools"]["package-dir"].values()) <= copied
    [ep] = [ln for ln in lines if ln.startswith("ENTRYPOINT")]
    argv = __import__("json").loads(ep.split(None, 1)[1])
    if argv[0] in SCRIPTS:
        mod = SCRIPTS[argv[0]].split(":")[0]
    else:
        assert argv[:2] == ["python", "-m"]
        mod = argv[2]
    assert importlib.util.find_spec(mod) is not None, mod
    assert entry in argv


def test_memd_image_command_parses():
    from skillmemo.memory_server.daemon import parse_args

    [cmd] = [ln for ln in dockerfile("memd.Dockerfile") if ln.startswith("CMD")]
    argv = __import__("json").loads(cmd.split(None, 1)[1])
    argv = [str(DOCKER / "zenoh" / "memd.json5") if a.endswith("memd.json5") else a for a in argv]
    cfg = parse_args(argv)
    assert cfg.data == "/var/lib/skillmemo" and cfg.zenoh.mode is None  # the mode comes from the config file


def test_compose_services_and_mounts():
    yaml = pytest.importorskip("yaml")
    c = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    assert set(c["services"]) == {"memd", "robot-1", "robot-2"}
    assert c["networks"]["fleet"]["internal"] is True
    for name, svc in c["services"].items():
        assert svc["networks"] == ["fleet"]
        assert (ROOT / svc["build"]["dockerfile"]).is_file()
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src.startswith("./zenoh/") and not src.endswith("users.txt"):
                assert (DOCKER / src).is_file(), src
    from skillmemo.study.fleet import build_parser

    for r in ("robot-1", "robot-2"):
        args = build_parser().parse_args(c["services"][r]["command"])
        assert args.robot_id == r and args.config == "/run/skillmemo/robot.json5"
        mounted = {v.split(":")[1]: v.split(":")[0] for v in c["services"][r]["volumes"]}
        assert mounted["/run/skillmemo/robot.json5"] == f"./zenoh/{r}.json5"
    offsets = [build_parser().parse_args(c["services"][r]["command"]).seed_offset for r in ("robot-1", "robot-2")]
    assert len(set(offsets)) == 2  # each robot its own seeds


@pytest.mark.parametrize("name", ["memd", "robot-1", "robot-2", "operator"])
def test_zenoh_configs_parse(name):
    zenoh = pytest.importorskip("zenoh")
    zenoh.Config.from_json5((DOCKER / "zenoh" / f"{name}.json5").read_text())


def test_users_example_matches_robot_configs():
    users = dict(ln.split(":", 1) for ln in (DOCKER / "zenoh" / "users.example.txt").read_text().split())
    for name, user in (("robot-1", "robot-1"), ("robot-2", "robot-2"), ("operator", "lab-admin")):
        text = (DOCKER / "zenoh" / f"{name}.json5").read_text()
        assert f'user: "{user}", password: "{users[user]}"' in text
