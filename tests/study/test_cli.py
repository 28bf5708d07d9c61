"""skillmemo-study: every study is a subcommand listed in --help, each subcommand's --help works,
a bad value is refused with the field named (exit 2, nothing written), the main study's command
(no subcommand) parses as before, and study/README.md and study/__init__.py list every module."""

import subprocess
import sys
from pathlib import Path

import pytest

from skillmemo.protocol.config import config_from_args
from skillmemo.study import cli
from skillmemo.study.experiment import PRESETS, ExperimentConfig

STUDY = Path(cli.__file__).parent


def test_help_lists_every_study_with_one_line(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert set(cli.STUDIES) == {"curve", "memory-check", "fewshot", "fewshot-study", "prechecks", "objective", "selffill"}
    for name, (_, line) in cli.STUDIES.items():
        [hit] = [x for x in lines if x.split()[:1] == [name]]  # exactly one line names it
        assert line in hit
    assert any(x.split()[:1] == ["(none)"] for x in lines)  # the main study, no subcommand
    assert "--preset" in out and "--out" in out  # and the main study's own flags


def test_help_through_the_installed_entry_point():
    exe = Path(sys.executable).parent / "skillmemo-study"
    if not exe.exists():
        pytest.skip("skillmemo-study is not installed in this environment")
    p = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and all(f"  {name} " in p.stdout for name in cli.STUDIES)


@pytest.mark.parametrize("name", sorted(cli.STUDIES))
def test_each_subcommand_help_exits_0(name, capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main([name, "--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: skillmemo-study {name}")


@pytest.mark.parametrize("argv, field", [
    (["fewshot", "--mechanisms", "replay-task,nope"], "FewShotConfig.mechanisms=('replay-task', 'nope') names 'nope'"),
    (["fewshot", "--closed-loop", "auto,regent,bogus"], "FewShotConfig.closed_loop=('auto', 'regent', 'bogus') names 'auto'"),
    (["fewshot", "--closed-loop-k", "2"], "FewShotConfig.closed_loop_k=2 must be one of [0, 1, 3, 10]"),
    (["fewshot", "--steps", "0"], "FewShotConfig.steps=0 must be >= 1"),
    (["prechecks", "--layouts", "paper,x"], "PrecheckStudyConfig.layouts=('paper', 'x') names 'x'"),
    (["prechecks", "--variants", "base,nope"], "PrecheckStudyConfig.variants=('base', 'nope') names 'nope'"),
    (["prechecks", "--episodes", "0"], "PrecheckStudyConfig.episodes=0 must be >= 1"),
    (["fewshot-study", "--pairs", "apple->pot"], "FewShotStudyConfig.pairs=('apple->pot',) names 'apple->pot'"),
    (["objective", "--stage", "report", "--blocks", "0"], "ObjectiveStudyConfig.blocks=0"),
])
def test_bad_value_names_the_field_and_writes_nothing(argv, field, tmp_path, capsys):
    work, out = tmp_path / "w", tmp_path / "o"
    assert cli.main([*argv, "--work", str(work), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"skillmemo-study {argv[0]}: error: {field}" in err
    assert not work.exists() and not out.exists()


def test_unknown_study_is_refused_with_the_list(capsys):
    assert cli.main(["fewshots", "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert "unknown study 'fewshots'" in err and all(name in err for name in cli.STUDIES)


def test_the_main_command_parses_as_before():
    name, args = cli.parse_args(["--out", "runs/quick"])  # README: skillmemo-study --out runs/quick
    assert name is None and args.out == "runs/quick" and args.preset == "quick" and not args.report_only
    assert config_from_args(ExperimentConfig, args, **PRESETS[args.preset].to_dict()) == PRESETS["quick"]
    name, args = cli.parse_args(["--preset", "smoke", "--out", "runs/smoke"])  # what the tests run
    assert config_from_args(ExperimentConfig, args, **PRESETS[args.preset].to_dict()) == PRESETS["smoke"]
    name, args = cli.parse_args(["--preset", "paper", "--out", "runs/paper", "--train-steps", "40"])
    cfg = config_from_args(ExperimentConfig, args, **PRESETS[args.preset].to_dict())
    assert name is None and cfg.train_steps == 40 and cfg.to_dict() == {**PRESETS["paper"].to_dict(), "train_steps": 40}


def test_subcommand_defaults_are_the_former_flag_defaults():
    from skillmemo.study.research.fewshot import KS, MECHANISMS, FewShotConfig
    from skillmemo.study.research.prechecks import LAYOUTS, VARIANTS, PrecheckStudyConfig

    name, args = cli.parse_args(["fewshot"])
    assert name == "fewshot" and (args.work, args.out) == ("runs/fewshot", "results/fewshot")
    assert config_from_args(FewShotConfig, args) == FewShotConfig(
        mechanisms=tuple(MECHANISMS), steps=2000, val_episodes=20, closed_loop=("auto",), closed_loop_k=3, val_offset=0,
        finetune=True, seed=0)
    _, args = cli.parse_args(["fewshot", "--no-finetune", "--closed-loop", "m-regent-goal,regent", "--val-offset", "20"])
    c = config_from_args(FewShotConfig, args)
    assert (c.finetune, c.closed_loop, c.val_offset) == (False, ("m-regent-goal", "regent"), 20)
    assert 3 in KS
    _, args = cli.parse_args(["prechecks"])
    assert config_from_args(PrecheckStudyConfig, args) == PrecheckStudyConfig(
        variants=tuple(VARIANTS), layouts=tuple(LAYOUTS), steps=2000, episodes=20, seed=0)


def test_readme_and_package_docstring_list_every_module():
    import skillmemo.study as pkg

    modules = sorted(_relative(f) for f in STUDY.rglob("*.py") if f.stem != "__init__")  # research.fewshot, ...
    table = [ln for ln in (STUDY / "README.md").read_text().splitlines() if ln.startswith("| `")]
    assert sorted(ln.split("`")[1] for ln in table) == sorted(f"{m.replace('.', '/')}.py" for m in modules)  # one row each
    listed = [ln.split("`")[1] for ln in pkg.__doc__.splitlines() if ln.startswith("* :mod:`.")]
    assert sorted(listed) == [f".{m}" for m in modules]


def _relative(f) -> str:
    """A study module's dotted name under skillmemo.study (``research.fewshot``)."""
    return ".".join(f.relative_to(STUDY).with_suffix("").parts)


def test_the_product_study_imports_no_research_study():
    """The research studies (study/research/) may use the product study; the product never uses them
    (the subcommand table in cli.py names them as strings, imported only when one is run)."""
    import ast

    bad = []
    for f in sorted(STUDY.glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = ("." * node.level) + (node.module or "")
                names = [a.name for a in node.names]
                if mod in (".research", "skillmemo.study.research") or mod.startswith((".research.", "skillmemo.study.research.")) \
                        or (mod in (".", "skillmemo.study") and "research" in names):
                    bad.append(f"{f.name}:{node.lineno} imports {mod}")
            elif isinstance(node, ast.Import):
                bad += [f"{f.name}:{node.lineno} imports {a.name}" for a in node.names if a.name.startswith("skillmemo.study.research")]
    assert not bad, "\n".join(bad)


def test_every_study_module_is_a_subcommand():
    """A module with its own main(argv) is a study (or a separate entry point, fleet); each study is in STUDIES."""
    with_main = sorted(_relative(f) for f in STUDY.rglob("*.py") if "\ndef main(" in f.read_text())
    assert sorted({m for m, _ in cli.STUDIES.values()} | {"cli", "fleet"}) == with_main
