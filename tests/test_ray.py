"""``executor=ray`` on a local 2-CPU cluster (one per module): the bytes of a local run, a killed actor
retried without duplicates or losses, a bad instance reported with its key while the others finish, and
resume; a killed driver resumed; ``progress`` honoured; evaluation on Ray equal to a local evaluation, a
failed batch named by its sample ids, then resumed."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray==2.60.0')")

from hoi.config import load_config  # noqa: E402
from hoi.jobs.failures import InstanceFailures  # noqa: E402
from render.config import RenderConfig  # noqa: E402
from render.pipeline import render_dataset  # noqa: E402
from render.run_folder import read_manifest  # noqa: E402

SMALL = ["instances=6", "views=1", "resolution=[32,24]", "contact_sheet=false"]


def _cfg(out: Path, *extra: str) -> RenderConfig:
    return load_config(RenderConfig, None, [f"out={out}", *SMALL, *extra])


def _files(folder: Path) -> dict[str, bytes]:
    """Every output file but config.yaml (it names the executor)."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.startswith("config")
    }


def _actor_pids() -> set[int]:
    """PIDs of the render actors (Ray titles an actor's process ``ray::RenderActor…``)."""
    pids = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().startswith(b"ray::RenderActor"):
                    pids.add(int(d.name))
            except OSError:
                pass
    return pids


@pytest.fixture(scope="module")
def cluster():
    ray.init(
        address="local",  # a cluster of its own, even where `ray start` runs one on this node
        num_cpus=2,
        object_store_memory=80 * 1024**2,
        include_dashboard=False,
        log_to_driver=False,
    )
    yield
    ray.shutdown()


def _wait(condition, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return condition()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local")
    assert render_dataset(_cfg(out), progress=False)["instances"] == 6
    return out


def test_killed_actor_is_retried_and_bytes_equal_a_local_run(cluster, local_run, tmp_path):
    out = tmp_path / "ray"
    result: dict = {}

    def drive():
        try:
            result["summary"] = render_dataset(_cfg(out, "executor=ray"), progress=False)
        except BaseException as err:  # re-raised below, in the test's thread
            result["error"] = err

    driver = threading.Thread(target=drive)
    driver.start()
    deadline = time.monotonic() + 90
    while not read_manifest(out / "manifest.jsonl") and time.monotonic() < deadline and driver.is_alive():
        time.sleep(0.05)
    before = _actor_pids()
    assert len(before) == 2 and driver.is_alive(), "no running actors to kill"
    victim = min(before)
    os.kill(victim, signal.SIGKILL)  # mid-run: at least one instance is still queued on each actor
    restarted = set()
    while driver.is_alive() and not restarted:
        restarted = _actor_pids() - before
        time.sleep(0.05)
    driver.join(timeout=120)
    assert "error" not in result, result.get("error")
    assert restarted, "the killed actor was not restarted"
    ids = [e["instance_id"] for e in read_manifest(out / "manifest.jsonl")]
    assert ids == [f"{i:06d}" for i in range(6)]  # each once: nothing lost, nothing duplicated
    assert result["summary"]["new_instances"] == 6
    a, b = _files(local_run), _files(out)
    assert a.keys() == b.keys() and len(a) > 30
    assert [k for k in a if a[k] != b[k]] == []
    assert not list(out.glob(".*.tmp"))


def test_bad_instance_is_named_the_others_finish_then_resume(cluster, local_run, tmp_path, capfd):
    src = tmp_path / "src"
    shutil.copytree(local_run, src)
    good = (src / "000003" / "instance.json").read_bytes()
    (src / "000003" / "instance.json").write_text("{not json")
    out = tmp_path / "rerender"
    cfg = _cfg(out, "executor=ray", "source=dataset", f"root={src}")
    with pytest.raises(InstanceFailures, match="000003") as info:
        render_dataset(cfg, progress=True)
    err = capfd.readouterr().err  # progress on: the cluster line and the failure, named, on the driver
    assert "ray: 2 RenderActor(s) on a cluster of 2 CPU(s)" in err
    assert "ray: 000003 failed: " in err and "render dataset" in err
    assert list(info.value.failed) == ["000003"]
    assert "instance.json" in info.value.failed["000003"]  # the error names the file
    done = [e["instance_id"] for e in read_manifest(out / "manifest.jsonl")]
    assert done == ["000000", "000001", "000002", "000004", "000005"]
    assert info.value.summary["instances"] == 5 and not (out / "000003").exists()
    (src / "000003" / "instance.json").write_bytes(good)  # fixed: a resume renders only that one
    summary = render_dataset(cfg, progress=False)
    assert (summary["new_instances"], summary["skipped"], summary["instances"]) == (1, 5, 6)
    err = capfd.readouterr().err  # progress off: neither the executor's lines nor the bar
    assert "ray: " not in err and "render dataset" not in err, err


_DRIVER = """
import sys
from hoi.config import load_config
from render.pipeline import render_dataset
from render.config import RenderConfig  # noqa: E402
render_dataset(load_config(RenderConfig, None, sys.argv[1:]), progress=False)
"""


def test_killed_driver_resumes_without_duplicates(cluster, local_run, tmp_path):
    """The driver (its own process, on this module's cluster) is SIGKILLed after its first instance; its
    actors go with it, and a new driver renders only the rest: each instance once, the local bytes."""
    out = tmp_path / "ray"
    address = ray.get_runtime_context().gcs_address
    argv = [f"out={out}", *SMALL, "executor=ray", f"ray_address={address}"]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, *argv], cwd=root, env=env)
    try:
        started = _wait(lambda: read_manifest(out / "manifest.jsonl") or driver.poll() is not None, 240)
        assert started and driver.poll() is None, "the driver ended before it could be killed"
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
    finally:
        if driver.poll() is None:
            driver.kill()
    before = [e["instance_id"] for e in read_manifest(out / "manifest.jsonl")]
    assert 1 <= len(before) < 6, before  # killed mid-run
    assert _wait(lambda: not _actor_pids(), 60), "the dead driver's actors are still running"
    summary = render_dataset(_cfg(out, "executor=ray"), progress=False)
    assert (summary["skipped"], summary["new_instances"]) == (len(before), 6 - len(before))
    ids = [e["instance_id"] for e in read_manifest(out / "manifest.jsonl")]
    assert ids == [f"{i:06d}" for i in range(6)]  # each once
    a, b = _files(local_run), _files(out)
    assert a.keys() == b.keys() and [k for k in a if a[k] != b[k]] == []
    assert not list(out.glob(".*.tmp"))


# --- evaluation on Ray ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def eval_run(tmp_path_factory) -> dict:
    """A tiny rendered set (2 instances × 2 views) and a run folder with an untrained tiny StackFLOW."""
    from dataclasses import replace

    from eval_fixtures import make_tiny_setup

    from hoi.config import save_config
    from train.fit.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
    from train.fit.run import TrainRunConfig

    root = tmp_path_factory.mktemp("eval")
    setup = make_tiny_setup(root)
    run = root / "run"
    (run / "checkpoints").mkdir(parents=True)
    cfg = TrainRunConfig(model=setup["model_cfg"], latent=setup["latent"], body="anny")
    cfg = replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=64)))
    save_config(cfg, run / "config.yaml")
    state = {"format_version": CHECKPOINT_FORMAT, "model": setup["model"].state_dict()}
    save_checkpoint(run / "checkpoints" / "last.pt", state)
    return {"data": setup["data"], "checkpoint": run / "checkpoints" / "last.pt"}


def _rows(out: Path) -> dict[str, dict]:
    from train.eval.results import SAMPLES_FILE, read_rows

    return read_rows(out / SAMPLES_FILE)


def _same_row(a: dict, b: dict) -> None:
    """Equal but for the timings; Chamfer values to float noise (the actors run one torch thread)."""
    assert {k: v for k, v in a.items() if k not in ("seconds", "init", "post")} == {
        k: v for k, v in b.items() if k not in ("seconds", "init", "post")
    }
    for stage in ("init", "post"):
        for align in ("hoi", "none"):
            for part in ("human", "object"):
                assert b[stage][align][part] == pytest.approx(a[stage][align][part], rel=1e-4), (stage, a, b)


def test_evaluate_on_ray_equals_local_names_a_failed_batch_and_resumes(cluster, eval_run, tmp_path):
    from train.eval.evaluate import evaluate_main

    ckpt = eval_run["checkpoint"]
    kw = dict(recipe="paper", overrides=["stages=1", "steps=3"], batch_size=2, progress=False)
    local = evaluate_main(ckpt, f"suite:{eval_run['data']}", out=tmp_path / "local", **kw)
    want = _rows(tmp_path / "local")
    assert local["samples"] == 4 and len(want) == 4
    # A copy of the set with one unreadable image: its batch (the second: 000001/k00, k01) fails, named.
    src = tmp_path / "src"
    shutil.copytree(eval_run["data"], src)
    bad = next((src / "000001").glob("k01*color*"))
    good = bad.read_bytes()
    bad.write_bytes(b"not an image")
    out = tmp_path / "ray"
    with pytest.raises(InstanceFailures, match="000001/k01") as info:
        evaluate_main(ckpt, src, out=out, executor="ray", **kw)
    assert sorted(info.value.failed) == ["000001/k00", "000001/k01"]
    assert bad.name in info.value.failed["000001/k01"]  # the error names the file
    got = _rows(out)
    assert sorted(got) == ["000000/k00", "000000/k01"]
    bad.write_bytes(good)  # fixed: the rerun evaluates only the failed batch
    summary = evaluate_main(ckpt, src, out=out, executor="ray", **kw)
    got = _rows(out)
    assert summary["samples"] == 4 and sorted(got) == sorted(want)
    assert len((out / "samples.jsonl").read_text().splitlines()) == 4  # nothing twice
    for sid in want:
        _same_row(want[sid], got[sid])
    assert summary["all"]["post"]["hoi"]["object"]["mean"] == pytest.approx(
        local["all"]["post"]["hoi"]["object"]["mean"], rel=1e-4
    )


@pytest.mark.parametrize("kind", ["behave", "intercap", "behave-ext"])
def test_real_test_split_on_ray_equals_local_and_lists_the_same_missing(cluster, tmp_path, kind):
    """`invoke evaluate --data behave:ROOT|intercap:ROOT|behave-ext:ROOT --executor ray`: the actors open the
    test split themselves (InterCap's from a split file outside the root, which they are told of; BEHAVE-Ext's
    with the ground-truth SMPL-H of the run's model folder); the rows equal a local run's, and the summary lists
    the same samples as missing."""
    from dataclasses import replace

    import torch
    from eval_fixtures import behave_ext_setup, behave_setup, intercap_setup, save_run_checkpoint

    from train.eval.evaluate import evaluate_main
    from train.fit.run import TrainRunConfig

    b = {"behave": behave_setup, "intercap": intercap_setup, "behave-ext": behave_ext_setup}[kind](tmp_path)
    body = {"behave": "smplh", "intercap": "smplx", "behave-ext": "smplh"}[kind]
    cfg = TrainRunConfig(model=b["tiny"], latent=b["latent"], body=body, body_model_dir=b["models"])
    cfg = replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=64)))
    ckpt = save_run_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", b["model"], cfg)
    kw = dict(recipe="paper", overrides=["stages=1", "steps=2"], batch_size=2, progress=False)
    if kind == "intercap":
        kw["split_file"] = (b["root"] / "intercap_split.json").rename(tmp_path / "split.json")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the actors run: a random network's mode moves by more than float noise
    try:
        local = evaluate_main(ckpt, f"{kind}:{b['root']}", out=tmp_path / "local", **kw)
    finally:
        torch.set_num_threads(threads)
    ray = evaluate_main(ckpt, f"{kind}:{b['root']}", out=tmp_path / "ray", executor="ray", **kw)
    want, got = _rows(tmp_path / "local"), _rows(tmp_path / "ray")
    n, n_missing = {"behave": (4, 4), "intercap": (1, 11), "behave-ext": (4, 2)}[kind]
    assert local["samples"] == ray["samples"] == n and sorted(got) == sorted(want)
    for sid in want:
        _same_row(want[sid], got[sid])
    assert ray["missing"] == local["missing"] and local["missing"]["count"] == n_missing


def test_prepare_on_ray_writes_the_bytes_of_a_local_run(cluster, tmp_path):
    """`invoke prepare --executor ray`: the actors render and write the views; the files equal a local run's
    byte for byte, and the summaries list the same views and ratios."""
    import shutil

    from dataset_fixtures import write_behave_fixture

    from render.prepare import PrepareTask, prepare

    local = write_behave_fixture(tmp_path / "local")
    shutil.copytree(local, tmp_path / "ray")
    here = prepare(PrepareTask(data=f"behave:{local}", split="test"), progress=False)
    there = prepare(
        PrepareTask(data=f"behave:{tmp_path / 'ray'}", split="test", executor="ray"), progress=False
    )
    assert here["rendered"] == there["rendered"] == 8 and here["visible_ratio"] == there["visible_ratio"]
    files = sorted(p.relative_to(local) for p in (local / "object_coor_maps").rglob("k*.*"))
    assert len(files) == 16
    for rel in files:
        assert (local / rel).read_bytes() == (tmp_path / "ray" / rel).read_bytes(), rel
