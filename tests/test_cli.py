"""One command-line style (hoi/cli.py): every task's flags are its dataclass's fields, the module entry points
take the same flags as their tasks, and a bad value is one ``error:`` line naming the flag or key."""

from __future__ import annotations

import copy
import dataclasses
import os
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import invoke  # noqa: E402

import tasks  # noqa: E402
import train.cli  # noqa: E402
import train.demo.run  # noqa: E402
from hoi.cli import DEBUG_HELP  # noqa: E402
from hoi.config import field_comments  # noqa: E402
from train.fit.run import TrainTask  # noqa: E402

PLAIN = {"lint", "format"}  # the two tasks without flags
COLLECTION = invoke.Collection.from_module(tasks)
DERIVED = sorted(set(COLLECTION.task_names) - PLAIN)
TINY = ROOT / "configs" / "train" / "cpu_tiny.yaml"


def expected_names(flags) -> set[str]:
    """The flags a task must have, from ``dataclasses.fields`` of its dataclass (Python names)."""
    hints = typing.get_type_hints(flags.cls)  # Annotated[...] stripped
    nested = {n for n, tp in hints.items() if dataclasses.is_dataclass(tp)}
    names = {f.name for f in dataclasses.fields(flags.cls)} - nested - {flags.set_target}
    names |= set(flags.extra) | {"debug"}
    if flags.config_file:
        names |= {"config", "set_"}
    if flags.set_target is not None:
        names.add("set_")
    return names


def option(name: str) -> str:
    name = name.strip("_").replace("_", "-")
    return f"-{name}" if len(name) == 1 else f"--{name}"  # invoke makes `k` a short flag, -k


def fresh(task) -> invoke.Task:
    """A copy of ``task`` with its help texts as ``config_task`` gave them: invoke's ``get_arguments`` hands
    each out once (pops it), so another test's call would leave the task itself without them."""
    task = copy.copy(task)
    flags = getattr(task, "flags", None)
    task.help = {f.name: f.help for f in flags.flags} | {"debug": DEBUG_HELP} if flags else dict(task.help)
    return task


def arguments(task) -> list:
    return fresh(task).get_arguments()


def listed_options(help_text: str) -> set[str]:
    """The flags that a help page defines (its option lines, not flags named inside help texts)."""
    found = set()
    for line in help_text.splitlines():
        m = re.match(r"^ {2}(?:-h, )?(--(?:\[no-\])?[a-z][a-z0-9-]*|-[a-z]\b)", line)
        if m:
            found.add(m.group(1).replace("[no-]", ""))
    return found - {"--help"}


def invoke_help(name: str, capsys) -> str:
    capsys.readouterr()
    namespace = invoke.Collection(*(fresh(COLLECTION[n]) for n in COLLECTION.task_names))
    invoke.Program(namespace=namespace, binary="invoke").run(["invoke", "--help", name], exit=False)
    return capsys.readouterr().out


def _squeeze(text: str) -> str:
    return re.sub(r"\s+", "", text)


# --- flags derive from the dataclasses --------------------------------------------------------------------


def test_every_task_but_the_plain_ones_has_derived_flags():
    assert set(DERIVED) == {
        "test", "bench", "render", "merge", "convert", "latent", "pca", "train",
        "evaluate", "reconstruct", "ablate", "keypoints", "demo", "prepare", "train-coords", "correspondences",
        "import-official", "calibrate-observations",
    }  # fmt: skip
    for name in PLAIN:
        assert not hasattr(COLLECTION[name], "flags"), name


@pytest.mark.parametrize("name", DERIVED)
def test_task_flags_are_the_dataclass_fields(name):
    task = COLLECTION[name]
    flags = task.flags
    args = {a.name: a for a in arguments(task)}
    assert set(args) == expected_names(flags)
    hints = typing.get_type_hints(flags.cls)
    for f in dataclasses.fields(flags.cls):
        if f.name not in args:
            continue
        arg = args[f.name]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        assert arg.positional == required, f.name  # invoke: a required flag is also positional
        if not flags.config_file and hints[f.name] is bool:  # a switch: --resume, --quick, --silhouette
            assert arg.kind is bool and arg.default == f.default, f.name
        if (
            not flags.config_file
            and typing.get_origin(hints[f.name]) is tuple
            and ... in typing.get_args(hints[f.name])
        ):
            assert arg.kind is list, f.name  # repeatable: --data A --data B
    if "set_" in args:
        assert args["set_"].kind is list


@pytest.mark.parametrize("name", DERIVED)
def test_invoke_help_lists_every_flag_with_its_field_comment(name, capsys):
    task = COLLECTION[name]
    text = invoke_help(name, capsys)
    assert listed_options(text) == {option(n) for n in expected_names(task.flags)}
    flagged = {a.name for a in arguments(task)} | {task.flags.set_target}  # --set's help is its target's
    for field, comment in field_comments(task.flags.cls).items():
        if comment and field in flagged:
            assert _squeeze(comment) in _squeeze(text), (field, comment)


# --- the module entry points take the same flags ------------------------------------------------------------


@pytest.fixture(scope="module")
def subprocesses():
    """`invoke --help train`, `python -m train.cli train --help` and a bad key, run side by side."""
    inv = Path(sys.executable).with_name("invoke")
    env = {k: v for k, v in os.environ.items() if k != "STACKFLOW_DEBUG"}
    commands = {
        "invoke": [str(inv) if inv.exists() else "invoke", "--help", "train"],
        "module": [sys.executable, "-m", "train.cli", "train", "--help"],
        "bad": [sys.executable, "-m", "train.cli", "train", "--config", str(TINY), "--set", "trainer.nope=1"],
    }
    procs = {
        k: subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k, cmd in commands.items()
    }
    return {k: (p.wait(timeout=300), *p.communicate()) for k, p in procs.items()}


def test_train_cli_help_lists_the_invoke_flags(subprocesses):
    rc_i, out_i, err_i = subprocesses["invoke"]
    rc_m, out_m, err_m = subprocesses["module"]
    assert rc_i == 0 and rc_m == 0, (err_i, err_m)
    expected = {option(n) for n in expected_names(tasks.train.flags)}
    assert listed_options(out_i) == listed_options(out_m) == expected
    assert {"--config", "--data", "--out", "--resume", "--set", "--debug"} == expected


def test_train_cli_bad_key_is_one_error_line_naming_it(subprocesses):
    rc, _, err = subprocesses["bad"]
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and "trainer.nope" in lines[0], err


def _argparse_help(main, argv, capsys) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 0
    return capsys.readouterr().out


def test_pca_and_demo_modules_list_the_invoke_flags(capsys):
    for task, main, argv in [
        (tasks.pca, train.cli.main, ["pca", "--help"]),
        (tasks.demo, train.demo.run.main, ["--help"]),
    ]:
        from_module = listed_options(_argparse_help(main, argv, capsys))
        from_invoke = listed_options(invoke_help(task.name, capsys))
        assert from_module == from_invoke == {option(n) for n in expected_names(task.flags)}, task.name


# --- the flags reach the code that runs, the same from invoke and from the module -----------------------------


def test_train_task_and_module_make_the_same_call(monkeypatch):
    calls = []
    monkeypatch.setattr(train.cli, "train_main", lambda *a, **k: calls.append((a, k)))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    tasks.train(
        invoke.Context(), config=str(TINY), data=["suite:/d", "real=behave:/b"], out="run", resume=True,
        set_=["trainer.lr=3e-4,trainer.max_epochs=2"],
    )  # fmt: skip
    argv = ["train", "--config", str(TINY), "--data", "suite:/d", "--data", "real=behave:/b", "--out", "run",
            "--resume", "--set", "trainer.lr=3e-4", "trainer.max_epochs=2"]  # fmt: skip
    assert train.cli.main(argv) == 0
    want = (
        TINY,
        ("suite:/d", "real=behave:/b"),
        Path("run"),
        True,
        ("trainer.lr=3e-4", "trainer.max_epochs=2"),
    )
    assert [a for a, _ in calls] == [want, want]
    assert calls[0][1]["argv"] == sys.argv  # invoke records its own command line
    assert calls[1][1]["argv"] == [sys.executable, "-m", "train.cli", *argv]


def test_torchrun_records_its_command_line(monkeypatch):
    calls = []
    monkeypatch.setattr(train.cli, "train_main", lambda *a, **k: calls.append(k["argv"]))
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert train.cli.main(["train", "--config", str(TINY)]) == 0
    assert calls == [
        ["torchrun", "--nproc-per-node=2", "--nnodes=2", "-m", "train.cli", "train", "--config", str(TINY)]
    ]


def test_defaults_of_the_train_options():
    assert tasks.train.flags.build({}) == TrainTask()
    assert train.cli.TRAIN_FLAGS is tasks.train.flags


def test_evaluate_flags_reach_evaluate_main(monkeypatch, capsys):
    seen = {}
    monkeypatch.setattr(tasks, "evaluate_main", lambda **k: seen.update(k) or {"samples": 0})
    monkeypatch.setattr(tasks, "format_summary", lambda s: "table")
    tasks.evaluate(
        invoke.Context(), "run/checkpoints/last.pt", "suite:test", limit="3", batch_size="16", silhouette=True,
        set_=["steps=5", "lr=0.1,w_offset=[1,2]"], executor="ray", address="auto", without=["keypoints"],
        split_file="splits/intercap.json", keypoints="detect",
    )  # fmt: skip
    assert seen == dict(
        checkpoint=Path("run/checkpoints/last.pt"), data="suite:test", recipe="paper", silhouette=True,
        observations="auto", without=("keypoints",), limit=3, out=None, device="cpu", batch_size=16,
        executor="ray", address="auto", overrides=("steps=5", "lr=0.1", "w_offset=[1,2]"),
        split_file=Path("splits/intercap.json"), keypoints="detect", body_model_dir=None, simulation=None,
    )  # fmt: skip
    with pytest.raises(invoke.Exit, match="--without"):
        tasks.evaluate(invoke.Context(), "run/checkpoints/last.pt", "suite:test", without=["masks"])
    assert "recipe paper + silhouette" in capsys.readouterr().out


def test_demo_task_and_module_build_the_same_config(monkeypatch, tmp_path):
    configs = []
    monkeypatch.setattr(tasks, "run_demo", configs.append)
    monkeypatch.setattr(train.demo.run, "run_demo", configs.append)
    out = tmp_path / "demo: it's here"  # a folder name, not YAML
    tasks.demo(invoke.Context(), quick=True, out=str(out), set_=["train_steps=3"])
    assert train.demo.run.main(["--quick", "train_steps=3", "--out", str(out)]) == 0
    assert train.demo.run.main(["--quick", "--set", "train_steps=3", "--out", str(out)]) == 0
    assert configs[0] == configs[1] == configs[2]
    quick = train.demo.config.load_demo_config(quick=True, overrides=["train_steps=3"])
    assert configs[0] == dataclasses.replace(quick, out=out) and quick.train_steps == 3
    tasks.demo(invoke.Context(), quick=True, seeds="3")
    assert train.demo.run.main(["--quick", "--seeds", "3"]) == 0
    assert configs[3] == configs[4] and configs[3].seeds == 3 and quick.seeds == 1


# --- errors name the flag ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "flags", "named"),
    [
        ("evaluate", dict(checkpoint="c.pt", data="suite:d", limit="0"), "--limit: 0 is out of range"),
        (
            "evaluate",
            dict(checkpoint="c.pt", data="suite:d", recipe="best"),
            "--recipe: 'best' is not one of",
        ),
        ("ablate", dict(checkpoint="c.pt", data="suite:d", limit="x"), "--limit: expected an integer"),
        (
            "reconstruct",
            dict(checkpoint="c", image="i.jpg", object_="ball", intrinsics="1,2,3"),
            "--intrinsics",
        ),
        ("convert", dict(src="a", out="b", shard_size="0"), "--shard-size: 0 is out of range"),
        ("keypoints", dict(images="", out="o"), "--images: an empty path"),
        ("merge", dict(out=" "), "--out: an empty path"),
        ("demo", dict(set_=["train_stepz=3"]), "train_stepz"),
        ("train", dict(config=str(TINY), set_=["trainer.nope=1"]), "trainer.nope: unknown key"),
    ],
)
def test_a_bad_value_is_one_error_line_naming_the_flag(name, flags, named, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("STACKFLOW_DEBUG", raising=False)
    with pytest.raises(invoke.Exit) as info:
        getattr(tasks, name)(invoke.Context(), **flags)
    assert info.value.code == 2
    assert info.value.message.startswith("error: ") and "\n" not in info.value.message
    assert named in info.value.message, info.value.message
    assert list(tmp_path.iterdir()) == []


def test_a_missing_required_flag_names_it():
    with pytest.raises(invoke.Exit, match="--data: required"):
        tasks.evaluate(invoke.Context(), checkpoint="c.pt")
