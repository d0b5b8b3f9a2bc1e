"""``executor=ray`` on a local 2-CPU cluster: the bytes of a local run, a killed actor retried without
duplicates or losses, a bad instance reported with its key while the others finish, and resume."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray==2.60.0')")

from hoi.config import load_config  # noqa: E402
from render.pipeline import RenderConfig, read_manifest, render_dataset  # noqa: E402
from render.ray_executor import InstanceFailures  # noqa: E402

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
    ray.init(num_cpus=2, object_store_memory=80 * 1024**2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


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


def test_bad_instance_is_named_the_others_finish_then_resume(cluster, local_run, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(local_run, src)
    good = (src / "000003" / "instance.json").read_bytes()
    (src / "000003" / "instance.json").write_text("{not json")
    out = tmp_path / "rerender"
    cfg = _cfg(out, "executor=ray", "source=dataset", f"root={src}")
    with pytest.raises(InstanceFailures, match="000003") as info:
        render_dataset(cfg, progress=False)
    assert list(info.value.failed) == ["000003"]
    assert "instance.json" in info.value.failed["000003"]  # the error names the file
    done = [e["instance_id"] for e in read_manifest(out / "manifest.jsonl")]
    assert done == ["000000", "000001", "000002", "000004", "000005"]
    assert info.value.summary["instances"] == 5 and not (out / "000003").exists()
    (src / "000003" / "instance.json").write_bytes(good)  # fixed: a resume renders only that one
    summary = render_dataset(cfg, progress=False)
    assert (summary["new_instances"], summary["skipped"], summary["instances"]) == (1, 5, 6)
