"""The ablation (train/eval/ablate.py) on the tiny rendered set, and the evaluation report
(train/eval/report.py)."""

from __future__ import annotations

import json

import pytest
from eval_fixtures import make_tiny_setup

from train.eval.ablate import ROWS, ablate
from train.eval.evaluate import EvalConfig, evaluate
from train.eval.results import SAMPLES_FILE

FAST = dict(crop_size=64, chamfer_samples=1000, batch_size=4, limit=2)
# Few steps; a tiny silhouette so the silhouette row stays cheap.
STEPS = ["stages=1", "steps=2", "silhouette_resolution=24", "silhouette_spp=1", "silhouette_steps=1"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_tiny_setup(tmp_path_factory.mktemp("ablate"))


def test_ablation_rows_and_files(setup, tmp_path):
    results = ablate(setup["model"], setup["dataset"], EvalConfig(**FAST), tmp_path, overrides=STEPS)
    assert list(results) == list(ROWS)
    for name, summary in results.items():
        assert summary["samples"] == 2, name
        assert ("post" in summary["all"]) == (name != "none"), name
    # 'none' is the network mode: the same numbers as every other row's starting point.
    mode = results["none"]["all"]["init"]
    for name in ("both", "release"):
        assert results[name]["all"]["init"] == mode
    # The rows really differ: switching the 2D–3D term off changes the result.
    assert results["offset"]["all"]["post"] != results["both"]["all"]["post"]
    assert results["both_silhouette"]["silhouette"] and not results["both"]["silhouette"]
    md = (tmp_path / "ablation.md").read_text()
    for label, *_ in ROWS.values():
        assert label in md
    data = json.loads((tmp_path / "ablation.json").read_text())
    assert list(data["rows"]) == list(ROWS) and data["overrides"] == STEPS
    html = (tmp_path / "report.html").read_text()
    assert "Post-optimisation ablation" in html and "both + silhouette" in html
    # Each row's samples, in its own folder.
    assert all(len((tmp_path / n / SAMPLES_FILE).read_text().splitlines()) == 2 for n in ROWS)


def test_eval_report(setup, tmp_path):
    from train.eval.evaluate import postopt_config
    from train.eval.report import report_samples, write_eval_report

    cfg = EvalConfig(
        **{**FAST, "limit": 3}, recipe="paper", postopt=postopt_config("paper", False, STEPS[:2])
    )
    evaluate(setup["model"], setup["dataset"], cfg, out=tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.jsonl").write_text(
        "".join(json.dumps({"step": i, "total": 1.0 / (i + 1)}) + "\n" for i in range(5))
    )
    html, md = write_eval_report(tmp_path, run_dir=run)
    text = md.read_text()
    rows = [json.loads(line) for line in (tmp_path / SAMPLES_FILE).read_text().splitlines()]
    recs = report_samples(rows)
    # The README table's "optim √, all" object cell is the mean of the per-sample post values.
    mean = sum(r["post"]["hoi"]["object"] for r in rows) / len(rows)
    assert f"{mean:.2f} ±" in text
    assert len(recs) == 3 and recs[0]["object_cm_aligned"] == rows[0]["post"]["hoi"]["object"]
    for label in ("best", "median", "worst"):
        assert (tmp_path / f"{label}_human.ply").is_file() and (tmp_path / f"{label}_object.glb").is_file()
    assert len(list(tmp_path.glob("overlay_*.png"))) == 3
    assert (tmp_path / "loss_curves.png").is_file() and (tmp_path / "errors_hist.png").is_file()
    page = html.read_text()
    assert "Reconstruction error" in page and "viewer3d" in page
    # Overlays are the input's height (192 × 144 renders) with a square side view beside it.
    import cv2

    panel = cv2.imread(str(next(tmp_path.glob("overlay_*.png"))))
    assert panel.shape == (144, 192 + 144, 3)


def test_ablate_main_loads_a_run(setup, tmp_path, capsys):
    from dataclasses import replace

    from hoi.config import save_config
    from train.eval.ablate import ablate_main
    from train.fit.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
    from train.fit.run import TrainRunConfig

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    cfg = TrainRunConfig(model=setup["model_cfg"], latent=setup["latent"], body="anny")
    save_config(
        replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=64))), run / "config.yaml"
    )
    ckpt = run / "checkpoints" / "last.pt"
    save_checkpoint(ckpt, {"format_version": CHECKPOINT_FORMAT, "model": setup["model"].state_dict()})
    results = ablate_main(ckpt, f"suite:{setup['data']}", 1, overrides=STEPS[:2], rows=("none", "coor"))
    assert list(results) == ["none", "coor"] and results["coor"]["samples"] == 1
    assert (run / "eval" / "ablation" / "ablation.md").is_file()
    printed = capsys.readouterr().out
    assert "no optimisation" in printed and "L_2D-3D only" in printed
    with pytest.raises(ValueError, match="unknown rows"):
        ablate_main(ckpt, setup["data"], 1, rows=("both", "typo"))


def test_eval_report_in_headless_browser(setup, tmp_path):
    """The evaluation page in headless chromium (offline): no console error, every image decoded, the 3D
    view with the best / median / worst meshes."""
    from test_report import _browser, _errors, _wait_for_viewer

    from train.eval.evaluate import postopt_config
    from train.eval.report import write_eval_report

    cfg = EvalConfig(**FAST, recipe="paper", postopt=postopt_config("paper", False, STEPS[:2]))
    evaluate(setup["model"], setup["dataset"], cfg, out=tmp_path)
    html, _ = write_eval_report(tmp_path)
    with _browser(tmp_path / "browser") as browser:
        browser.get(html.as_uri())
        state = _wait_for_viewer(browser, 30)
        assert state is not None, "the 3D view never finished loading"
        images = browser.execute_script(
            "return Array.from(document.images).map(i => [i.complete, i.naturalWidth])"
        )
        # histogram + three overlays (two samples: best, median and worst are drawn from them)
        assert len(images) == 4 and all(done and width > 0 for done, width in images), images
        assert state["ready"] and state["meshes"] == 6
        assert _errors(browser) == []
