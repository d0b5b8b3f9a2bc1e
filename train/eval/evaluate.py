"""The evaluator (docs/method.md §8): inference, optional post-optimisation, Chamfer metrics, per-sample JSONL.

``evaluate(model, data, observations, cfg, out=DIR)`` runs, for every sample of a rendered suite dataset
(or of a list of prepared :class:`EvalSample`), in batches:

1. inference: the network mode and the closed-form object pose (:meth:`train.model.stackflow.StackFlow.predict`);
2. post-optimisation (``cfg.recipe`` = ``paper`` | ``release``; ``none`` skips it) against the
   observations (:mod:`train.eval.observations`: simulated for rendered sets, or real files; with
   ``cfg.keypoints`` ``detect`` the keypoints are the offline detector's, :mod:`train.eval.keypoints`);
3. metrics: Chamfer in cm for the body and the object, HOI-aligned and not (:func:`hoi.metrics.hoi_chamfer`),
   for the mode (``init``) and the optimised result (``post``).

Each sample's row is appended to ``DIR/samples.jsonl`` and fsynced, so an interrupted run resumes where it
stopped (rows already there are skipped). ``DIR/summary.json`` holds mean ± std over all samples and over
those with visible ratio > ``visible_threshold``, per object, and the seconds per image of inference,
post-optimisation and its silhouette renders; with detected keypoints on a suite dataset, their error against
its GT BODY_25 (``keypoint_detector``). GT meshes of a suite dataset: the body model posed with the
GT camera-frame instance and the dataset's own template under the GT object pose.

:func:`evaluate_on_ray` (``invoke evaluate --executor ray``) runs the same batches as jobs on Ray actors that
each hold the model once (:mod:`hoi.jobs.ray_pool`); the driver writes the rows, so resume is the same.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from hoi.body.proxy import body_proxy
from hoi.config import ConfigError, PositiveInt, config_to_dict, load_config
from hoi.datasets.masks import read_image
from hoi.datasets.suite import SuiteDataset
from hoi.instance import pose_body
from hoi.io.atomic import atomic_write_bytes, atomic_write_json
from hoi.io.bounds import read_json
from hoi.io.paths import input_folder
from hoi.jobs.failures import InstanceFailures
from hoi.jobs.ray_pool import PoolActor, map_on_actors
from hoi.metrics import hoi_chamfer
from train.data.sample import KINDS
from train.eval.behave_ext_test import behave_ext_test_set
from train.eval.behave_test import behave_test_set
from train.eval.checkpoint import check_device, load_model, model_only, run_config
from train.eval.intercap_test import intercap_test_set
from train.eval.keypoints import LazyBody25Detector, detector_record
from train.eval.observations import (
    Observations,
    SimulationConfig,
    real_observations,
    simulated_observations,
)
from train.eval.postopt import TERMS, PostOptConfig, postoptimise
from train.eval.real_test import RealTestSet
from train.eval.report import write_eval_report
from train.eval.results import (
    MESH_DIR,
    SAMPLES_FILE,
    SUMMARY_FILE,
    append_row,
    mesh_file,
    read_rows,
    summarise,
    truncate_torn_tail,
)
from train.eval.samples import (
    OBSERVATION_FILES,
    EvalConfig,
    EvalSample,
    ObservationTerm,
    crop_input,
    used_terms,
)

__all__ = [
    "EvalActor",
    "EvalConfig",
    "EvalSample",
    "EvaluateTask",
    "SuiteTestSet",
    "check_observation_files",
    "eval_set_spec",
    "evaluate",
    "evaluate_main",
    "evaluate_on_ray",
    "open_test_set",
    "postopt_config",
    "sample_id",
    "suite_root",
    "suite_sample_ids",
    "suite_samples",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "eval"
CONFIG_FILE = "eval_config.json"
# The real datasets' official test splits, by data kind (the README's quick starts list their layouts).
REAL_TEST_SETS = {"behave": behave_test_set, "intercap": intercap_test_set, "behave-ext": behave_ext_test_set}


def suite_root(data: str | Path, task: str) -> Path:
    """The folder of a test set given as ``suite:DIR`` (or ``DIR``); another source kind is refused, naming
    what ``task`` reads."""
    return eval_set_spec(data, task, ("suite",))[1]


def eval_set_spec(data: str | Path, task: str, kinds=("suite", *REAL_TEST_SETS)) -> tuple[str, Path]:
    """(kind, folder) of a test set ``kind:DIR`` (a bare ``DIR`` is a suite dataset); a kind ``task`` does
    not read is refused, naming those it reads."""
    text = str(data)
    kind, sep, rest = text.partition(":")
    if not (sep and kind in (*KINDS, *REAL_TEST_SETS)):
        kind, rest = "suite", text
    if kind not in kinds:
        reads = " or ".join(f"{k}:DIR" for k in kinds)
        raise ValueError(
            f"--data {text}: {task} reads {reads} (suite: a dataset written by `invoke render`), not {kind}: "
            "sources; render or convert the test set to a suite folder first"
        )
    return kind, input_folder(rest, "--data")


def postopt_config(recipe: str, silhouette: bool = False, overrides=()) -> PostOptConfig:
    """The recipe's YAML (``configs/eval/<recipe>.yaml``) + ``key=value`` overrides."""

    path = CONFIG_DIR / f"{recipe}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no post-optimisation config for recipe {recipe!r}")
    try:
        return load_config(PostOptConfig, path, [f"silhouette={str(silhouette).lower()}", *overrides])
    except ConfigError as err:  # a key the overrides set (the file's keys name the file): say the flag
        if str(err).startswith(f"{path}:") or not getattr(err, "key", ""):
            raise
        raise ConfigError(f"--set {err}") from err


def simulation_config(
    overrides=(), path: str | Path | None = None
) -> tuple[SimulationConfig, tuple[str, ...]]:
    """(the simulated observations' settings: the YAML ``path`` (e.g. from ``invoke calibrate-observations``)
    then the ``observations.KEY=VALUE`` overrides; the other overrides): ``--set observations.keypoint_noise_px=4``
    reaches :class:`SimulationConfig`, the rest the recipe's YAML."""
    prefix = "observations."
    own = [o[len(prefix) :] for o in overrides if o.startswith(prefix)]
    rest = tuple(o for o in overrides if not o.startswith(prefix))
    if path is not None and not Path(path).is_file():
        raise FileNotFoundError(
            f"--simulation {path} does not exist (invoke calibrate-observations writes one)"
        )
    try:
        return load_config(SimulationConfig, path, own), rest
    except (ConfigError, ValueError) as err:  # name the flag's key, as the user wrote it
        text = str(err).removeprefix("defaults: ")
        if path is not None and text.startswith(f"{path}:"):
            raise
        raise ConfigError(f"--set {text if text.startswith(prefix) else prefix + text}") from err


def suite_sample_ids(dataset, limit: int | None = None) -> list[tuple[str, int]]:
    """``(instance id, view)`` of the first ``limit`` views of a suite dataset, in its order."""
    ids = [(key, view) for key in dataset.instance_ids() for view in dataset.views(key)]
    return ids if limit is None else ids[:limit]


def sample_id(key: str, view: int) -> str:
    return f"{key}/k{view:02d}"


def suite_samples(dataset, body, object_names, cfg: EvalConfig, *, skip=frozenset(), ids=None):
    """Yield :class:`EvalSample` for every view of a :class:`hoi.datasets.suite.SuiteDataset` (or for
    ``ids``, ``(instance id, view)`` pairs; default :func:`suite_sample_ids` with ``cfg.limit``).

    Sample id ``<instance>/k<view>``. ``real`` observations read ``k<view>_keypoints.json`` (OpenPose) and
    ``k<view>_epropnp.pkl`` next to the view (each unless ``cfg.without`` names it; :func:`evaluate` checks
    first that they are there), and the rendered masks as they are. With ``cfg.keypoints`` ``detect``, the
    keypoints, simulated or real, are the offline detector's instead (:func:`_detected_keypoints`).
    """
    templates = dataset.templates()
    detector = LazyBody25Detector()
    for key, view in suite_sample_ids(dataset, cfg.limit) if ids is None else ids:
        if sample_id(key, view) not in skip:
            yield _suite_sample(dataset, templates, key, view, body, object_names, cfg, detector)


def _detected_keypoints(ann, image: np.ndarray, cfg: EvalConfig, detector) -> np.ndarray | None:
    """BODY_25 (25, 3) pixels of ``detector`` on the RGB image (H, W, 3) inside the GT HOI box (known, as
    the protocol assumes), where ``keypoints: detect`` and the keypoint term runs; else None."""
    used = "keypoints" in used_terms(cfg) and (cfg.observations != "simulated" or cfg.simulation.keypoints)
    if cfg.keypoints != "detect" or not used:
        return None
    return detector(image[:, :, ::-1], box=ann.hoi_box)


def _suite_sample(
    dataset, templates, key: str, view: int, body, object_names, cfg: EvalConfig, detector
) -> EvalSample:

    ann = dataset.view(key, view)
    inst = ann.instance
    if inst.object_name not in object_names:
        raise KeyError(
            f"{dataset.root}/{key}: object {inst.object_name!r} is not in the model's {list(object_names)}"
        )
    tpl = templates.get(inst.object_name)
    image = read_image(dataset.view_path(key, view, "color"))
    inputs = crop_input(image, ann.hoi_box, ann.K, cfg)
    inputs["object_label"] = torch.tensor(list(object_names).index(inst.object_name))
    use = {term: term not in cfg.without for term in OBSERVATION_FILES}
    detected = _detected_keypoints(ann, image, cfg, detector)
    if cfg.observations in ("simulated", "predicted"):
        predicted = cfg.observations == "predicted"
        sim = replace(
            cfg.simulation, keypoints=cfg.simulation.keypoints and use["keypoints"],
            grid=cfg.simulation.grid and use["correspondences"] and not predicted,
        )  # fmt: skip
        obs = simulated_observations(dataset, key, view, sim, tpl.vertices, keypoints=detected)
        if predicted and use["correspondences"]:  # the coordinate network's, read as a real file is
            grid = real_observations(
                ann.K, correspondences=_observation_file(dataset, key, view, "correspondences")
            )
            obs = replace(obs, x2d=grid.x2d, x3d=grid.x3d, w2d=grid.w2d)
    else:
        files = {t: _observation_file(dataset, key, view, t) if use[t] else None for t in OBSERVATION_FILES}
        obs = real_observations(
            ann.K,
            keypoints=files["keypoints"] if detected is None else detected,
            correspondences=files["correspondences"],
            person_mask=dataset.view_path(key, view, "person_mask"),
            object_mask=dataset.view_path(key, view, "object_mask"),
            image_size=(ann.width, ann.height),
        )
    record = None if detected is None else detector_record(detected, ann.body25_2d, ann.person_box)
    R_obj, t_obj = inst.object_pose()
    return EvalSample(
        sample_id=sample_id(key, view),
        object_name=inst.object_name,
        inputs=inputs,
        observations=obs,
        gt_human=pose_body(body, inst).vertices,
        gt_object=tpl.vertices @ R_obj.T + t_obj,
        object_vertices=tpl.vertices,
        object_faces=tpl.faces,
        visible_ratio=float(ann.visible_ratio),
        instance=inst,
        image_path=str(dataset.view_path(key, view, "color")),
        keypoint_detector=record,
    )


def _observation_file(dataset, key: str, view: int, term: str) -> Path:
    return dataset.view_path(key, view, "params").parent / OBSERVATION_FILES[term].format(view=view)


def check_observation_files(dataset, ids: list[tuple[str, int]], cfg: EvalConfig) -> None:
    """With real observations, every sample of ``ids`` must have its file of each term not in
    ``cfg.without`` (detected keypoints need none): a term dropped for some samples only, or for all, would
    change what the table means without a word. Raises FileNotFoundError naming the first missing file and
    the count."""
    if cfg.observations not in ("real", "predicted"):
        return
    for term in OBSERVATION_FILES:  # not file_terms(cfg): ablate checks with its network-mode row's config
        if term in cfg.without or (term == "keypoints" and cfg.keypoints == "detect"):
            continue
        missing = [p for key, view in ids if not (p := _observation_file(dataset, key, view, term)).is_file()]
        if missing:
            raise FileNotFoundError(
                f"{missing[0]}: no such file, and {len(missing)} of the {len(ids)} samples lack their {term} "
                f"file ({OBSERVATION_FILES[term].replace('{view:02d}', '<view>')} beside each view); "
                + (
                    "write them (invoke correspondences --checkpoint COORDS_RUN --data suite:DIR)"
                    if cfg.observations == "predicted"
                    else "add them"
                )
                + f", or evaluate without that term: --without {term}"
            )


class SuiteTestSet:
    """A suite dataset as a test set: sample ids ``<instance>/k<view>`` in dataset order, each built on demand
    (the interface :class:`train.eval.real_test.RealTestSet` shares)."""

    missing = None  # every view of a suite dataset is evaluable

    def __init__(self, dataset: SuiteDataset | str | Path):
        self.dataset = dataset if isinstance(dataset, SuiteDataset) else SuiteDataset(dataset)
        self.templates = self.dataset.templates()
        self.name = f"suite:{Path(self.dataset.root).resolve()}"  # what eval_config.json records
        self.detector = LazyBody25Detector()  # keypoints: detect (BGR image, box → BODY_25 (25, 3) pixels)

    def sample_ids(self, limit: int | None = None) -> list[str]:
        return [sample_id(key, view) for key, view in suite_sample_ids(self.dataset, limit)]

    def check(self, ids: list[str], cfg: EvalConfig) -> None:
        check_observation_files(self.dataset, [_key_view(sid) for sid in ids], cfg)

    def sample(self, sid: str, body, object_names, cfg: EvalConfig) -> EvalSample:
        key, view = _key_view(sid)
        return _suite_sample(self.dataset, self.templates, key, view, body, object_names, cfg, self.detector)


def _key_view(sid: str) -> tuple[str, int]:
    key, view = sid.rsplit("/k", 1)
    return key, int(view)


def open_test_set(data, cfg: EvalConfig):
    """The test set ``data`` names: a test set as it is, a :class:`SuiteDataset`, ``behave:ROOT``,
    ``intercap:ROOT``, ``behave-ext:ROOT``, or a suite folder (``suite:DIR`` or ``DIR``)."""
    if isinstance(data, (SuiteTestSet, RealTestSet)):
        return data
    if isinstance(data, SuiteDataset):
        return SuiteTestSet(data)
    kind, path = eval_set_spec(data, "evaluate")
    return REAL_TEST_SETS[kind](path, cfg) if kind in REAL_TEST_SETS else SuiteTestSet(path)


def _collate(samples: list[EvalSample], device) -> tuple[dict, Observations]:
    batch = {k: torch.stack([s.inputs[k] for s in samples]).to(device) for k in samples[0].inputs}
    return batch, Observations.stack([s.observations for s in samples]).to(device)


def _chamfer(rec_h, rec_o, s: EvalSample, body_faces, cfg: EvalConfig) -> dict:
    out = {}
    for align in ("hoi", "none"):
        r = hoi_chamfer(
            rec_h, rec_o, s.gt_human, s.gt_object, body_faces, s.object_faces, gt_human_faces=s.gt_human_faces,
            gt_object_faces=s.gt_object_faces, alignment=align, samples=cfg.chamfer_samples, seed=cfg.chamfer_seed,
        )  # fmt: skip
        out[align] = {"human": r.human_cm, "object": r.object_cm}
    return out


def _object_vertices(params: dict, i: int, s: EvalSample) -> np.ndarray:
    R = params["R_obj"][i].double().cpu().numpy()
    t = params["t_obj"][i].double().cpu().numpy()
    return s.object_vertices @ R.T + t


def _check_same_settings(
    out: Path, cfg: EvalConfig, pcfg: PostOptConfig | None, test_set: str | None
) -> None:
    """``OUT/eval_config.json`` records the settings and the test set; resuming with others would mix two
    evaluations."""

    settings = json.loads(json.dumps(config_to_dict(replace(cfg, postopt=pcfg, limit=None)), default=str))
    if test_set is not None:
        settings["test_set"] = test_set
    path = out / CONFIG_FILE
    if path.is_file() and (out / SAMPLES_FILE).is_file():
        before = read_json(path)
        if "test_set" not in before or test_set is None:  # an older folder, or samples given: not recorded
            before.pop("test_set", None)
            settings.pop("test_set", None)
        # A setting an older version did not record ran at its default then.
        defaults = json.loads(json.dumps(config_to_dict(EvalConfig()), default=str))
        for key in set(settings) - set(before):
            if settings[key] == defaults.get(key):
                before[key] = settings[key]
        if before != settings:
            keys = sorted(k for k in set(before) | set(settings) if before.get(k) != settings.get(k))
            raise ValueError(
                f"{out}: holds an evaluation with other settings ({', '.join(keys)} differ); "
                f"use another --out or delete {out / SAMPLES_FILE}"
            )
    atomic_write_json(path, settings)


def _resolved_postopt(cfg: EvalConfig) -> PostOptConfig | None:
    if cfg.recipe == "none":
        return None
    pcfg = cfg.postopt if cfg.postopt is not None else postopt_config(cfg.recipe, cfg.silhouette)
    return replace(pcfg, recipe=cfg.recipe, silhouette=cfg.silhouette or pcfg.silhouette)


def _open_out(out: Path, cfg: EvalConfig, pcfg, test=None) -> tuple[Path, dict[str, dict]]:
    """Check a resume's settings (and test set) and cut a torn row; returns ``samples.jsonl``'s path and its
    rows."""
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / SAMPLES_FILE
    _check_same_settings(out, cfg, pcfg, None if test is None else test.name)
    truncate_torn_tail(rows_path)
    return rows_path, read_rows(rows_path)


def _finish(rows: list[dict], cfg: EvalConfig, pcfg, out: Path | None, missing: dict | None = None) -> dict:
    summary = summarise(rows, cfg.visible_threshold)
    if missing is not None:  # samples of a real test set that lack a file: counted and listed
        summary["missing"] = {"count": len(missing), "samples": missing}
    summary["recipe"] = cfg.recipe
    summary["silhouette"] = bool(pcfg.silhouette) if pcfg is not None else False
    summary["observations"], summary["without"] = cfg.observations, list(cfg.without)
    summary["keypoints"] = cfg.keypoints
    summary["postopt_terms"] = [t for t in TERMS if any(t in r.get("postopt_terms", ()) for r in rows)]
    if out is not None:
        atomic_write_json(out / SUMMARY_FILE, summary)
    return summary


def evaluate(model, data, cfg: EvalConfig, *, out: str | Path | None = None, samples=None) -> dict:
    """Evaluate ``model`` on ``data`` (a suite dataset folder or :class:`SuiteDataset`), or on ``samples``
    (an iterable of :class:`EvalSample`, ``data`` then ignored). Returns the summary (see module docstring);
    with ``out``, writes ``samples.jsonl`` (resumable) and ``summary.json``.
    """

    device = torch.device(cfg.device)
    model.to(device).eval()
    pcfg = _resolved_postopt(cfg)
    rows_path = None
    done: dict[str, dict] = {}
    test = None
    if samples is None:  # the data is read and checked before the output folder is made
        test = open_test_set(data, cfg)
        ids = test.sample_ids(cfg.limit)
        if cfg.recipe != "none":  # the network mode reads no observation
            test.check(ids, cfg)
    if out is not None:
        out = Path(out)
        rows_path, done = _open_out(out, cfg, pcfg, test)
    if samples is None:
        samples = (test.sample(sid, model.body, model.object_names, cfg) for sid in ids if sid not in done)
    body_faces = model.body.faces.cpu().numpy()
    rows = list(done.values())
    pending: list[EvalSample] = []

    mesh_dir = out / MESH_DIR if out is not None and cfg.save_meshes else None
    proxy = _silhouette_proxy(model, pcfg)

    def flush():
        for row in _run_batch(model, pending, pcfg, body_faces, cfg, device, mesh_dir, proxy):
            rows.append(row)
            if rows_path is not None:
                append_row(rows_path, row)
        pending.clear()

    for s in samples:
        if s.sample_id in done:
            continue
        pending.append(s)
        if len(pending) == cfg.batch_size:
            flush()
    if pending:
        flush()
    return _finish(rows, cfg, pcfg, out, missing=test.missing if test is not None else None)


# --- on Ray: batches of samples as jobs on actors that hold the model (hoi/jobs/ray_pool.py) ------------


class _EvalWorker:
    """What one Ray actor holds for its life: the model (with its body model) and the dataset."""

    def __init__(self, build_model, data: str, cfg: EvalConfig, pcfg, mesh_dir: str | None):

        self.cfg, self.pcfg = cfg, pcfg
        self.device = torch.device(cfg.device)
        self.model = build_model().to(self.device).eval()
        self.test = open_test_set(data, cfg)
        self.body_faces = self.model.body.faces.cpu().numpy()
        self.mesh_dir = Path(mesh_dir) if mesh_dir else None
        self.proxy = _silhouette_proxy(self.model, pcfg)

    def run(self, ids: list[str]) -> list[dict]:
        """The rows of one batch (sample ids), as the local loop computes them."""
        m = self.model
        samples = [self.test.sample(sid, m.body, m.object_names, self.cfg) for sid in ids]
        return _run_batch(
            m, samples, self.pcfg, self.body_faces, self.cfg, self.device, self.mesh_dir, self.proxy
        )


class EvalActor(PoolActor):
    """One :class:`_EvalWorker` per Ray actor process (the name ``ps`` and ``ray status`` show)."""


def evaluate_on_ray(
    build_model, data: str | Path, cfg: EvalConfig, *, out: str | Path, address: str | None = None,
    workers: int | None = None, progress: bool = True,
) -> dict:  # fmt: skip
    """:func:`evaluate` with each batch of ``cfg.batch_size`` samples a job on Ray actors (one per cluster
    CPU, or per GPU with ``cfg.device=cuda``) that each build ``build_model()`` (a picklable callable) once.

    The batches are those of a local run (consecutive samples still to do, in dataset order), so the rows
    equal a local run's up to float noise (actors run one torch thread). The driver appends each finished
    batch's rows to ``OUT/samples.jsonl`` (a killed driver resumes from it, like a local run) and writes the
    summary; a batch that fails is reported by its sample ids and the others go on, then
    :class:`hoi.jobs.failures.InstanceFailures` is raised (``summary["failed"]``: sample id → error).
    """

    out, data = Path(out), str(data)
    pcfg = _resolved_postopt(cfg)
    test = open_test_set(data, cfg)
    order = test.sample_ids(cfg.limit)
    if cfg.recipe != "none":
        test.check(order, cfg)
    rows_path, done = _open_out(out, cfg, pcfg, test)
    todo = [sid for sid in order if sid not in done]
    B = cfg.batch_size
    batches = {f"batch {j // B}": todo[j : j + B] for j in range(0, len(todo), B)}
    jobs = [(name, "run", (ids,)) for name, ids in batches.items()]
    rows = dict(done)
    bar = tqdm(total=len(todo), unit="sample", disable=not progress, desc="evaluate on ray")

    def record(_name: str, batch_rows: list[dict]) -> None:
        for row in batch_rows:
            rows[row["sample_id"]] = row
            append_row(rows_path, row)
        bar.update(len(batch_rows))

    mesh_dir = str(out / MESH_DIR) if cfg.save_meshes else None
    worker = partial(_EvalWorker, build_model, data, cfg, pcfg, mesh_dir)
    gpus = 1.0 if cfg.device.startswith("cuda") else 0.0
    failed_jobs = map_on_actors(
        EvalActor, (worker,), jobs, record, address=address, workers=workers, gpus=gpus, progress=progress
    )
    bar.close()
    rank = {sid: i for i, sid in enumerate(order)}  # dataset order: the summary's sums too
    ordered = sorted(rows.values(), key=lambda r: rank.get(r["sample_id"], len(rank)))
    summary = _finish(ordered, cfg, pcfg, out, missing=test.missing)
    failed = {sid: err for name, err in failed_jobs.items() for sid in batches[name]}
    if failed:
        summary["failed"] = failed
        atomic_write_json(out / SUMMARY_FILE, summary)
        raise InstanceFailures(failed, summary, unit="sample", done="evaluated")
    return summary


def _save_meshes(mesh_dir: Path, s: EvalSample, human, obj, body_faces, K) -> None:
    """The final stage's meshes (camera frame, float32), the object faces, K and the input image path:
    what the report needs to draw the sample without the model (~0.1–0.2 MB per sample, compressed)."""

    mesh_dir.mkdir(parents=True, exist_ok=True)
    faces = mesh_dir / "body_faces.npy"
    if not faces.is_file():
        buf = io.BytesIO()
        np.save(buf, np.asarray(body_faces, dtype=np.int32))
        atomic_write_bytes(faces, buf.getvalue())
    buf = io.BytesIO()
    np.savez_compressed(
        buf, human=np.asarray(human, np.float32), object=np.asarray(obj, np.float32),
        object_faces=np.asarray(s.object_faces, np.int32), K=np.asarray(K, np.float64),
        image=np.array(s.image_path or ""),
    )  # fmt: skip
    atomic_write_bytes(mesh_file(mesh_dir, s.sample_id), buf.getvalue())


def _silhouette_proxy(model, pcfg):
    """The decimated body the silhouette term draws, built once per run (None: no silhouette, or the full
    mesh)."""
    if pcfg is None or not pcfg.silhouette or pcfg.silhouette_body_reduction == 0:
        return None

    return body_proxy(model.body, pcfg.silhouette_body_reduction)


def _run_batch(
    model, samples: list[EvalSample], pcfg, body_faces, cfg: EvalConfig, device, mesh_dir=None, proxy=None
) -> list[dict]:
    B = len(samples)
    batch, obs = _collate(samples, device)
    t0 = time.perf_counter()
    pred = model.predict(batch)
    t_inf = (time.perf_counter() - t0) / B
    stages = {"init": pred}
    t_post = t_sil = 0.0
    steps, terms = 0, ()
    if pcfg is not None:
        meshes = {s.object_name: (s.object_vertices, s.object_faces) for s in samples}
        res = postoptimise(model, batch, obs, pcfg, init=pred, object_meshes=meshes, body_proxy=proxy)
        stages["post"] = res.params
        t_post, t_sil, steps, terms = res.seconds / B, res.seconds_silhouette / B, res.steps, res.terms
    rows = []
    for i, s in enumerate(samples):
        row = {
            "sample_id": s.sample_id,
            "object": s.object_name,
            "visible_ratio": s.visible_ratio,
            "seconds": {"inference": t_inf, "postopt": t_post, "silhouette": t_sil},
            "postopt_steps": steps,
            "postopt_terms": list(terms),
            "batch_size": B,
        }
        if s.keypoint_detector is not None:
            row["keypoint_detector"] = s.keypoint_detector
        for name, p in stages.items():
            rec_h = p["vertices"][i].double().cpu().numpy()
            rec_o = _object_vertices(p, i, s)
            row[name] = _chamfer(rec_h, rec_o, s, body_faces, cfg)
        if mesh_dir is not None:  # the last stage's (post if run, else init) rec_h, rec_o
            _save_meshes(mesh_dir, s, rec_h, rec_o, body_faces, obs.K[i].cpu().numpy())
        rows.append(row)
    return rows


# --- command entry ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvaluateTask:
    """``invoke evaluate``: which checkpoint on which test set, with which recipe, where and how
    (:func:`evaluate_main` takes the same names)."""

    checkpoint: Path  # a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)
    # the test set: suite:DIR (a dataset written by `invoke render`), behave:ROOT (its split.json test split),
    # intercap:ROOT (the test sequences of StackFLOW's intercap_split.json) or behave-ext:ROOT (the 30 fps test
    # keyframes of behave-split-30fps-keyframes.pkl)
    data: str
    # post-optimisation: paper (docs/method.md §7.2) | release (docs/method.md §7.1) | none (network mode only)
    recipe: Literal["paper", "release", "none"] = "paper"
    silhouette: bool = False  # add the Mitsuba silhouette term in the late stage
    # simulated (from the rendered ground truth, seeded) | real (files beside the images; StackFLOW's OpenPose
    # and EPro-PnP files for behave: and intercap:) | predicted (suite: sets: the detector's keypoints, the
    # correspondences `invoke correspondences` wrote beside each view, simulated masks) | auto (simulated for
    # suite:, real for the others)
    observations: Literal["auto", "simulated", "real", "predicted"] = "auto"
    # an observation to do without: keypoints | correspondences (with real observations, the files of the
    # others must be beside every view)
    without: tuple[ObservationTerm, ...] = ()
    # keypoints: files (OpenPose JSON, or simulated from a suite: set's GT) | detect (the offline detector of
    # `invoke keypoints`, on each image inside the GT box; its error against a suite: set's GT is reported)
    keypoints: Literal["files", "detect"] = "files"
    limit: PositiveInt | None = None  # evaluate at most this many samples
    out: Path | None = None  # output folder (default RUN_DIR/eval/<recipe>[_sil])
    device: str = "cpu"  # cpu | cuda
    batch_size: PositiveInt = 8  # samples per batch; with --executor ray, one batch is one Ray task
    # local (this process) | ray (batches on Ray actors, one model per worker)
    executor: Literal["local", "ray"] = "local"
    # with --executor ray: none starts a local cluster; auto joins this node's; or HOST:PORT
    address: str | None = None
    # key=value override of the recipe's post-optimisation YAML (configs/eval/); observations.KEY=VALUE sets the
    # simulated observations' noise (train.eval.observations.SimulationConfig)
    overrides: tuple[str, ...] = ()
    # the simulated observations' settings (a SimulationConfig YAML, e.g. from `invoke calibrate-observations`)
    simulation: Path | None = None
    # intercap: the split file (default ROOT/intercap_split.json, StackFLOW's)
    # behave-ext: the keyframe pickle (default ROOT/behave-split-30fps-keyframes.pkl, VisTracker's)
    split_file: Path | None = None
    # behave-ext: the folder of smplh/SMPLH_MALE.npz and SMPLH_FEMALE.npz its ground truth is posed with
    # default: the run's body_model_dir
    body_model_dir: Path | None = None


def _observations_for(kind: str, observations: str, split_file, body_model_dir=None) -> str:
    """The observations a test set of ``kind`` is evaluated with (``auto``: simulated for a suite set, from its
    rendered ground truth; real for a real set, from its files); the flags only some kinds take are refused
    for the others."""
    if split_file is not None and kind not in ("intercap", "behave-ext"):
        raise ValueError(
            f"--split-file: {kind}: test sets have their own split; it names InterCap's split file or "
            "BEHAVE-Ext's keyframe pickle"
        )
    if body_model_dir is not None and kind != "behave-ext":
        raise ValueError(
            f"--body-model-dir: {kind}: test sets take their ground truth from their own files; it names the "
            "SMPL-H files of BEHAVE-Ext's ground truth"
        )
    if observations == "auto":
        return "real" if kind in REAL_TEST_SETS else "simulated"
    if kind in REAL_TEST_SETS and observations == "predicted":
        raise ValueError(
            f"--observations predicted: for suite: test sets (the detector's keypoints, the coordinate network's "
            f"correspondences beside each view); a {kind}: set is evaluated with --observations real, and "
            "--keypoints detect runs the detector there"
        )
    if kind in REAL_TEST_SETS and observations != "real":
        raise ValueError(
            f"--observations simulated: a {kind}: test set has no rendered ground truth to simulate from; "
            "its observations are StackFLOW's OpenPose and EPro-PnP files (--observations real)"
        )
    return observations


def _test_set_files(kind: str, split_file, body_model_dir, run_cfg) -> dict[str, str | None]:
    """The absolute split file and ground-truth body folder of a real test set; BEHAVE-Ext's body folder
    defaults to the run's SMPL-family folder (None where it has none: the test set says what to give)."""
    if kind == "behave-ext" and body_model_dir is None:
        body_model_dir = run_cfg.body_model_dir
    absolute = lambda p: None if p is None else str(Path(p).resolve())  # noqa: E731
    return {"split_file": absolute(split_file), "body_model_dir": absolute(body_model_dir)}


def evaluate_main(
    checkpoint: str | Path,
    data: str | Path,
    recipe: str = "paper",
    silhouette: bool = False,
    observations: str = "auto",
    limit: int | None = None,
    out: str | Path | None = None,
    *,
    without=(),
    overrides=(),
    device: str = "cpu",
    batch_size: int = 8,
    executor: str = "local",
    address: str | None = None,
    split_file: str | Path | None = None,
    keypoints: str = "files",
    body_model_dir: str | Path | None = None,
    simulation: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """``invoke evaluate``: load the checkpoint, evaluate on a suite dataset (``suite:PATH`` or PATH) or a real
    test set (``behave:``, ``intercap:``, ``behave-ext:ROOT``), write ``OUT/samples.jsonl`` and
    ``OUT/summary.json`` (default ``<run>/eval/<recipe>``). ``body_model_dir`` (BEHAVE-Ext's ground-truth SMPL-H
    files) defaults to the run's ``body_model_dir``. ``overrides`` are
    ``key=value`` settings of the recipe's post-optimisation YAML. ``executor="ray"``: batches on Ray actors
    (:func:`evaluate_on_ray`; ``address`` None a local cluster, ``auto`` this node's, or ``HOST:PORT``);
    the checkpoint, the data and OUT must then be paths every node reaches."""
    if executor not in ("local", "ray"):
        raise ValueError(f"--executor must be local or ray, got {executor!r}")
    check_device(device, here=executor == "local")  # on Ray, the actors' nodes have the devices
    kind, path = eval_set_spec(data, "evaluate")
    observations = _observations_for(kind, observations, split_file, body_model_dir)
    checkpoint = Path(checkpoint).resolve()
    simulation, overrides = simulation_config(overrides, simulation)
    if observations == "predicted":  # the detector's keypoints are part of what predicted means
        keypoints = "detect"
    pcfg = postopt_config(recipe, silhouette, overrides) if recipe != "none" else None
    if executor == "ray":  # the actors load the model; the driver only needs the run's settings
        model, run_cfg = None, run_config(checkpoint)
    else:
        model, run_cfg = load_model(checkpoint, device)
    crop = run_cfg.data.crop
    cfg = EvalConfig(
        recipe=recipe, silhouette=silhouette, observations=observations, without=tuple(without), postopt=pcfg,
        limit=limit, crop_size=crop.size, crop_padding=crop.padding, release_normalisation=crop.release_normalisation,
        device=device, batch_size=batch_size, keypoints=keypoints, simulation=simulation,
        **_test_set_files(kind, split_file, body_model_dir, run_cfg),
    )  # fmt: skip
    if out is None:
        out = checkpoint.parent.parent / "eval" / (recipe + ("_sil" if silhouette else ""))
    if model is None:
        build = partial(model_only, str(checkpoint), device)
        spec = f"{kind}:{path.resolve()}"  # every node reaches the same path
        summary = evaluate_on_ray(
            build, spec, cfg, out=Path(out).resolve(), address=address, progress=progress
        )
    else:
        summary = evaluate(model, f"{kind}:{path}", cfg, out=out)

    write_eval_report(out, run_dir=checkpoint.parent.parent)
    return summary
