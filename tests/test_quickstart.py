"""The README's quick starts, run as written: each ```` ```sh quickstart-NAME ```` block of README.md, one
command per line through bash, with the environment variables its prose asks for pointing at data this test
writes in the datasets' real layouts (tests/dataset_fixtures.py) and at fake SMPL-H / SMPL-X files
(tests/body_fixtures.py). Each block must end with an evaluation summary of the trained model.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from body_fixtures import write_fake_smplh, write_fake_smplx
from dataset_fixtures import (
    BEHAVE_SEQUENCE,
    INTERCAP_FRAMES,
    INTERCAP_SIZE,
    write_behave_fixture,
    write_intercap_fixture,
)

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BLOCK = re.compile(r"^```sh quickstart-([a-z]+)\n(.*?)^```", re.M | re.S)
VARIABLES = re.compile(r"\$\{?([A-Z_][A-Z0-9_]*)")

pytestmark = pytest.mark.e2e  # several minutes in all; `invoke test --fast` skips them


def quickstarts(text: str) -> dict[str, list[str]]:
    """{name: the block's commands, one per non-empty line} of every quick-start block in a README text."""
    return {name: [line for line in body.splitlines() if line.strip()] for name, body in BLOCK.findall(text)}


def run_block(commands: list[str], env: dict[str, str], *, timeout: int = 900) -> None:
    """Each command through ``bash -c`` from the repository root, as a user would paste it; stops at the first
    failure with its command and the end of its output."""
    for command in commands:
        done = subprocess.run(
            ["bash", "-c", command], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )
        assert done.returncode == 0, (
            f"{command}\n--- exit {done.returncode}:\n{(done.stdout + done.stderr)[-3000:]}"
        )


def _environment(**paths: Path) -> dict[str, str]:
    return {**os.environ, **{k: str(v) for k, v in paths.items()}}


def _summary(folder: Path) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["samples"] > 0 and (folder / "report.html").is_file()
    return summary


def test_the_readme_has_the_three_quick_starts_and_names_every_variable_it_uses():
    text = README.read_text()
    blocks = quickstarts(text)
    assert sorted(blocks) == ["behave", "intercap", "own"]
    for name, commands in blocks.items():
        assert all(c.startswith("./run ") for c in commands), name
        for variable in {v for c in commands for v in VARIABLES.findall(c)}:
            assert f"export {variable}=" in text or re.search(rf"export [^\n]*\b{variable}=", text), variable


def test_the_block_reader_reads_commands_as_written():
    text = "x\n```sh quickstart-own\n./run a --out $OUT/x\n\n./run b\n```\n```bash\nnot this\n```\n"
    assert quickstarts(text) == {"own": ["./run a --out $OUT/x", "./run b"]}


def test_quickstart_own_renders(tmp_path):
    run_block(quickstarts(README.read_text())["own"], _environment(OUT=tmp_path))
    assert _summary(tmp_path / "run" / "eval" / "paper")["samples"] <= 4  # --limit 4


def test_quickstart_behave(tmp_path):
    root = write_behave_fixture(tmp_path / "behave", variants={"stackflow"})  # OpenPose, EPro-PnP, mask_full
    # The fixture's one sequence serves as the training split too, so that the training render has frames.
    (root / "split.json").write_text(json.dumps({"train": [BEHAVE_SEQUENCE], "test": [BEHAVE_SEQUENCE]}))
    models = tmp_path / "models"
    write_fake_smplh(models, seed=3)
    env = _environment(BEHAVE_ROOT=root, SMPLH_DIR=models, OUT=tmp_path / "out")
    run_block(quickstarts(README.read_text())["behave"], env)
    _summary(tmp_path / "out" / "behave_run" / "eval" / "paper")
    official = _summary(tmp_path / "out" / "behave_run" / "eval" / "official")
    assert official["samples"] == 2 and official["missing"]["count"] == 4  # the frame without derived files


def test_quickstart_intercap(tmp_path):
    root = write_intercap_fixture(tmp_path / "intercap", variants={"stackflow"})
    (root / "intercap_split.json").write_text(json.dumps({"train": ["01_01_0"], "test": ["01_01_0"]}))
    # StackFLOW's person masks of camera 1, above the object (the fixture's cover it: nothing visible).
    person = np.zeros(INTERCAP_SIZE[::-1], np.uint8)
    person[200:590, 760:1160] = 255
    for frame in INTERCAP_FRAMES:
        path = root / "mask" / "01" / "01" / "Seg_0" / "Frames_Cam1" / "mask" / f"{frame}_person.jpg"
        assert path.is_file() and cv2.imwrite(str(path), person)
    models = tmp_path / "models"
    write_fake_smplx(models, seed=5)
    env = _environment(INTERCAP_ROOT=root, SMPLX_DIR=models, OUT=tmp_path / "out")
    run_block(quickstarts(README.read_text())["intercap"], env)
    _summary(tmp_path / "out" / "intercap_run" / "eval" / "paper")
    official = _summary(tmp_path / "out" / "intercap_run" / "eval" / "official")
    # camera 1's first frame has every file; its second lacks OpenPose, cameras 2-6 have no masks
    assert official["samples"] == 1 and official["missing"]["count"] == 11
