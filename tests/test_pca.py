"""``invoke pca`` (train/fit/pca.py): the held-out error against a brute-force dense PCA, its decrease with k,
and the split (disjoint, reproducible, the trainer's rule)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from hoi.anchors import AnchorConfig
from hoi.body import build_body_model
from hoi.datasets.suite import MANIFEST, instance_record, manifest_text
from hoi.dense_reference import fit_dense_pca
from hoi.instance import HOIInstance
from hoi.latent import LatentSpace
from hoi.latent_build import LatentBuildConfig, anchors_of
from hoi.offsets import materialise_offsets, stack_anchors
from hoi.rotations import axis_angle_to_matrix
from train.fit.pca import PcaConfig, format_table, run_pca, split_ids

ANCHORS = AnchorConfig(body_per_part=2, object_count=8, object_method="random_vertex")


@pytest.fixture(scope="module")
def body():
    return build_body_model("anny")


def _instances(body, n: int, obj: str, seed: int, start: int) -> list[HOIInstance]:
    """Bodies bending along three joint directions, objects moving along a few directions: a spectrum
    with structure, so that more components explain more of held-out data."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(scale=0.4, size=(3, 22, 3))
    out = []
    for i in range(n):
        aa = np.einsum("k,kjc->jc", rng.normal(size=3), dirs) + rng.normal(scale=0.02, size=(22, 3))
        R = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.3, size=3))).numpy()
        t = np.array([0.0, 0.0, 0.4]) + rng.normal(size=2) @ np.array([[0.2, 0.0, 0.1], [0.0, 0.15, 0.0]])
        out.append(
            HOIInstance(
                f"{start + i:06d}",
                "anny",
                body.default_shape(1)[0].double().numpy(),
                axis_angle_to_matrix(torch.as_tensor(aa)).numpy(),
                np.zeros(3),
                obj,
                R,
                t,
            )
        )
    return out


def _write_suite(root, insts) -> None:
    """A suite dataset holding only instance records (what `invoke pca` reads)."""
    root.mkdir(parents=True, exist_ok=True)
    for inst in insts:
        (root / inst.instance_id).mkdir()
        (root / inst.instance_id / "instance.json").write_text(json.dumps(instance_record(inst, {}, ["k00"])))
    (root / MANIFEST).write_text(manifest_text([{"instance_id": i.instance_id, "views": 1} for i in insts]))


@pytest.fixture(scope="module")
def dataset(body, tmp_path_factory):
    root = tmp_path_factory.mktemp("pca") / "aug"
    insts = _instances(body, 40, "boxsmall", 0, 0) + _instances(body, 24, "basketball", 1, 40)
    _write_suite(root, insts)
    return root, {i.instance_id: i for i in insts}


def _cfg(root, tmp_path, k: int, **kw) -> PcaConfig:
    build = LatentBuildConfig(k=k, anchors=ANCHORS)
    return PcaConfig(data=f"suite:{root}", out=tmp_path / f"latent_k{k}.safetensors", build=build, **kw)


def test_heldout_error_equals_dense_pca(dataset, body, tmp_path):
    root, insts = dataset
    report = run_pca(_cfg(root, tmp_path, 6, test_fraction=0.3, seed=3))
    assert json.loads((tmp_path / "latent_k6.report.json").read_text())["objects"] == report["objects"]
    space = LatentSpace.load(tmp_path / "latent_k6.safetensors")
    train, test = set(report["train_ids"]), set(report["test_ids"])
    assert train and test and not train & test and train | test == set(insts)
    for name in ("boxsmall", "basketball"):
        row = report["objects"][name]
        tr = [insts[k] for k in sorted(train) if insts[k].object_name == name]
        te = [insts[k] for k in sorted(test) if insts[k].object_name == name]
        assert (row["train"], row["test"], row["k"]) == (len(tr), len(te), 6) and len(te) >= 3
        # Brute force: dense offsets of the training instances through sklearn, then the held-out ones.
        label = space.label(name)
        q = space.object_anchors[label].numpy()
        h_tr, o_tr = anchors_of(body, tr, space.body_anchor_indices.numpy(), q)
        h_te, o_te = anchors_of(body, te, space.body_anchor_indices.numpy(), q)
        dense = fit_dense_pca(h_tr, o_tr, 6, svd_solver="full")
        x = materialise_offsets(stack_anchors(h_te, o_te), space.m)
        r = (x - dense.decode(dense.encode(x), space.m, space.n)).numpy()
        sq = np.einsum("bijc,bijc->b", r, r)
        r0 = (x.reshape(len(te), -1) - torch.as_tensor(dense.mean)).numpy()
        np.testing.assert_allclose(row["heldout_mean_abs_mm"], 1000 * np.abs(r).mean(), rtol=1e-6)
        np.testing.assert_allclose(row["heldout_sq_l2"], sq.mean(), rtol=1e-6)
        np.testing.assert_allclose(
            row["heldout_rms_mm"], 1000 * np.sqrt(sq.mean() / (space.m * space.n)), rtol=1e-6
        )
        np.testing.assert_allclose(row["heldout_explained"], 1 - sq.sum() / np.square(r0).sum(), rtol=1e-6)
    assert "boxsmall" in format_table(report)


def test_heldout_error_decreases_with_k(dataset, tmp_path):
    root, _ = dataset
    rows = [
        run_pca(_cfg(root, tmp_path, k, test_fraction=0.3, seed=3))["objects"]["boxsmall"] for k in (1, 3, 8)
    ]
    sq = [r["heldout_sq_l2"] for r in rows]
    # Nested orthonormal components: the squared error can only fall as k grows (here strictly).
    assert sq[0] > sq[1] > sq[2] > 0, sq
    assert rows[0]["heldout_mean_abs_mm"] > rows[2]["heldout_mean_abs_mm"]
    assert 0 < rows[0]["heldout_explained"] < rows[2]["heldout_explained"] < 1


def test_split_is_reproducible_and_seeded(dataset, tmp_path):
    root, insts = dataset
    ids = sorted(insts)
    a = split_ids(root, ids, seed=3, test_fraction=0.3)
    assert a == split_ids(root, ids, seed=3, test_fraction=0.3)
    assert a[:2] != split_ids(root, ids, seed=4, test_fraction=0.3)[:2]
    assert not set(a[0]) & set(a[1]) and set(a[0]) | set(a[1]) == set(ids)
    assert 0.1 < len(a[1]) / len(ids) < 0.5
    # Adding instances does not move the existing ones (a per-instance coin).
    grown = split_ids(root, [*ids, "999999"], seed=3, test_fraction=0.3)
    assert set(a[1]) <= set(grown[1]) and set(a[0]) <= set(grown[0])
    # A split.json wins over the seed.
    copy = tmp_path / "with_split"
    _write_suite(copy, list(insts.values()))
    (copy / "split.json").write_text(json.dumps({"train": ids[:50], "test": ids[50:]}))
    assert split_ids(copy, ids, seed=3, test_fraction=0.3)[:2] == (ids[:50], ids[50:])


def test_bad_input_names_the_field(dataset, tmp_path):
    root, _ = dataset
    cfg = _cfg(root, tmp_path, 2)
    with pytest.raises(ValueError, match="data: 'wds:.*give suite:DIR .*, behave:ROOT or intercap:ROOT"):
        run_pca(replace(cfg, data=f"wds:{root}"))
    with pytest.raises(ValueError, match="body: behave: instances are SMPL-H fits, the body is 'anny'"):
        run_pca(replace(cfg, data=f"behave:{root}"))
    with pytest.raises(ValueError, match="out: .*safetensors"):
        run_pca(replace(cfg, out=tmp_path / "latent.npz"))
    with pytest.raises(FileNotFoundError, match="manifest"):
        run_pca(replace(cfg, data=f"suite:{tmp_path / 'absent'}"))
    assert not list(tmp_path.iterdir())  # nothing half-written


# --- real sources: behave: read from the fits alone ---------------------------------------------------------


def test_pca_on_a_behave_root_fits_its_training_frames_from_the_fits_alone(tmp_path):
    """`invoke pca --data behave:ROOT` on a BEHAVE root with no image or mask: one instance per frame of the
    split.json training sequences; the latent mean is the mean of those frames' dense offsets built from
    another camera's annotations (the offsets are camera-independent), and with two frames (k = 1) both
    decode back to themselves."""
    import shutil

    from body_fixtures import write_fake_smplh
    from dataset_fixtures import BEHAVE_SEQUENCE, write_behave_fixture

    from hoi.datasets.behave import BehaveDataset
    from hoi.instance import instance_from_annotation

    root = write_behave_fixture(tmp_path / "B")
    (root / "split.json").write_text(json.dumps({"train": [BEHAVE_SEQUENCE], "test": []}))
    for p in root.glob("sequences/*/*/k[0-3].*"):  # images, depth, masks: only the fits stay
        p.unlink()
    assert not list(root.glob("sequences/*/*/*.jpg")) and list(root.glob("sequences/*/*/person/fit02/*"))
    models = write_fake_smplh(tmp_path / "models", 0).parent.parent
    out = tmp_path / "latent" / "behave.safetensors"
    cfg = PcaConfig(data=f"behave:{root}", out=out, body="smplh", body_model_dir=models,
                    build=LatentBuildConfig(k=4, anchors=AnchorConfig(body_per_part=2, object_count=8)))  # fmt: skip
    report = run_pca(cfg)
    assert report["objects"]["chairwood"]["train"] == 2 and report["objects"]["chairwood"]["k"] == 1
    assert "official split.json (train)" in report["split"]
    space = LatentSpace.load(out)
    body = build_body_model("smplh", model_dir=models, gender="male")
    anns = list(BehaveDataset(root).annotations("train", camera=2))
    insts = [
        instance_from_annotation(a, body, a.frame, source="behave").in_frame(a.R_wc, a.t_wc) for a in anns
    ]
    h, o = anchors_of(body, insts, space.body_anchor_indices.numpy(), space.object_anchors[0].numpy())
    x = materialise_offsets(stack_anchors(h, o).double(), space.m).reshape(2, -1)
    mean = materialise_offsets(space.mean[:1].double(), space.m).reshape(-1)
    assert torch.allclose(mean, x.mean(dim=0), atol=1e-9)
    labels = torch.zeros(2, dtype=torch.long)
    y_hat = space.decode(space.encode(h.double(), o.double(), labels), labels)
    assert torch.allclose(materialise_offsets(y_hat, space.m).reshape(2, -1), x, atol=1e-6)
    # the body the data needs, named before anything is read or written
    shutil.rmtree(out.parent)
    with pytest.raises(ValueError, match="body: behave: instances are SMPL-H fits"):
        run_pca(replace(cfg, body="anny"))
    assert not out.parent.exists()


def test_pca_on_an_intercap_root_takes_the_split_file_and_names_it_when_missing(tmp_path):
    """`invoke pca --data intercap:ROOT`: the sequences of StackFLOW's intercap_split.json (train: fitted,
    test: the held-out error), neutral SMPL-X; without the split file it says where the file goes."""
    from body_fixtures import write_fake_smplx
    from dataset_fixtures import write_intercap_fixture

    root = write_intercap_fixture(tmp_path / "I")
    models = write_fake_smplx(tmp_path / "models", 0).parent.parent
    cfg = PcaConfig(data=f"intercap:{root}", out=tmp_path / "l.safetensors", body="smplx", body_model_dir=models,
                    build=LatentBuildConfig(k=4, anchors=AnchorConfig(body_per_part=2, object_count=8)))  # fmt: skip
    with pytest.raises(FileNotFoundError, match="intercap_split.json"):
        run_pca(cfg)
    assert not (tmp_path / "l.safetensors").exists()
    (root / "intercap_split.json").write_text(json.dumps({"train": ["01_01_0"], "test": []}))
    report = run_pca(cfg)
    (row,) = report["objects"].values()
    assert row["train"] >= 2 and row["k"] == min(4, row["train"] - 1) and row["test"] == 0
    assert "intercap_split.json (train)" in report["split"]
