"""``invoke import-official``: a checkpoint and a PCA pickle in the release's key layout and shapes (small hidden
sizes, k = 2) become a suite checkpoint whose forward pass equals the release's equations evaluated directly on
the same weights, whose latent space decodes and encodes as the release's dense PCA does, and which
``evaluate`` runs; files that do not fit are refused naming the file and the key."""

from __future__ import annotations

import math
import os
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import torchvision

from hoi.datasets.behave import BEHAVE_OBJECTS, BehaveDataset
from hoi.io.safe_pickle import UnsafePickleError
from hoi.latent_official import OfficialPCAError
from hoi.objects import load_object_mesh
from train.eval.checkpoint import load_model
from train.eval.import_official import ImportOfficialTask, import_official
from train.model.official import OfficialCheckpointError

C, HEAD, HIDDEN, LAYERS, BLOCKS, K = 2048, 32, 16, 2, 2, 2
M, N_OBJ = 704, 64
INIT_CAM = (0.0, 0.75, 2.0)


# --- the release's layout, written from its description (docs/method.md §3, §5) -------------------------------


def _glow(features: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    """nflows (ProHMR fork) ConditionalGlow keys: LAYERS × [ActNorm, LULinear, AdditiveCoupling(ResidualNet)]."""

    def r(*shape, s=0.1):
        return s * torch.randn(*shape, generator=g)

    out, mask = {}, torch.ones(features)
    mask[::2] = -1  # the fork's mask: <= 0 passes through
    idx = torch.arange(features)
    for layer in range(LAYERS):
        a, lu, cp = (f"_transform._transforms.{3 * layer + i}." for i in range(3))
        out |= {
            a + "log_scale": r(features, s=0.3),
            a + "shift": r(features),
            a + "initialized": torch.tensor(True),
        }
        tri = features * (features - 1) // 2
        out |= {lu + "lower_entries": r(tri), lu + "upper_entries": r(tri), lu + "bias": r(features),
                lu + "unconstrained_upper_diag": r(features, s=0.3)}  # fmt: skip
        ident, trans = idx[mask <= 0], idx[mask > 0]
        net = cp + "transform_net."
        out |= {cp + "identity_features": ident, cp + "transform_features": trans,
                net + "initial_layer.weight": r(HIDDEN, len(ident) + C, s=0.02), net + "initial_layer.bias": r(HIDDEN),
                net + "final_layer.weight": r(len(trans), HIDDEN, s=0.3), net + "final_layer.bias": r(len(trans))}  # fmt: skip
        for b in range(BLOCKS):
            blk = f"{net}blocks.{b}."
            for i in range(2):
                bn = f"{blk}batch_norm_layers.{i}."
                out |= {bn + "weight": 1 + r(HIDDEN), bn + "bias": r(HIDDEN), bn + "running_mean": r(HIDDEN),
                        bn + "running_var": 0.5 + torch.rand(HIDDEN, generator=g), bn + "num_batches_tracked": torch.tensor(9)}  # fmt: skip
                out |= {
                    f"{blk}linear_layers.{i}.weight": r(HIDDEN, HIDDEN, s=0.3),
                    f"{blk}linear_layers.{i}.bias": r(HIDDEN),
                }
        mask = -mask
    out["_distribution._log_z"] = torch.tensor(0.5 * features * math.log(2 * math.pi))
    return out


def _backbone(g: torch.Generator) -> torch.nn.Sequential:
    torch.manual_seed(3)
    net = torchvision.models.resnet50(weights=None)
    seq = torch.nn.Sequential(*list(net.children())[:-1], torch.nn.Conv2d(2048, C, kernel_size=1))
    with torch.no_grad():  # BN statistics that are not the identity, and a feature of order one
        for mod in seq.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.copy_(0.1 * torch.randn(mod.num_features, generator=g))
                mod.running_var.copy_(0.5 + torch.rand(mod.num_features, generator=g))
        seq[9].weight.mul_(0.05)
    return seq.eval()


def official_checkpoint(path, g: torch.Generator, init_cam=INIT_CAM) -> dict:
    """Write a release checkpoint ({epoch, backbone, header, stackflow, optimizer}) and return its state dicts."""
    header = {"layers.0.weight": 0.02 * torch.randn(HEAD, C, generator=g), "layers.0.bias": 0.1 * torch.randn(HEAD, generator=g),
              "layers.2.weight": 0.1 * torch.randn(13, HEAD, generator=g), "layers.2.bias": 0.1 * torch.randn(13, generator=g),
              "init_cam": torch.tensor([init_cam])}  # fmt: skip
    stackflow = {f"smpl_flow.flow.{k}": v for k, v in _glow(132, g).items()}
    stackflow |= {f"offset_flow.flow.{k}": v for k, v in _glow(K, g).items()}
    stackflow |= {"smpl_pose_embedding.weight": 0.05 * torch.randn(C, 132, generator=g),
                  "smpl_pose_embedding.bias": 0.1 * torch.randn(C, generator=g),
                  "object_embedding.weight": 0.3 * torch.randn(20, C, generator=g)}  # fmt: skip
    state = {"epoch": 199, "backbone": _backbone(g).state_dict(), "header": header, "stackflow": stackflow,
             "optimizer": {"state": {}, "param_groups": [{"lr": 1e-5, "params": [0]}]}}  # fmt: skip
    torch.save(state, path)
    return state


def official_pca(path, template_path, names, num_vertices: int, seed: int = 0) -> dict:
    """A release PCA pickle: per object, sklearn-style PCA (mean, orthonormal rows) of 6 random instances'
    dense offsets x[(i·64 + j)·3 + c] = o_j − h_i, with the anchors as vertex indices (into the mesh at
    ``template_path(name)``, or into 50 vertices for a name of no dataset)."""
    rng = np.random.default_rng(seed)
    body_idx = rng.integers(0, num_vertices, size=M)
    out = {}
    for name in names:
        mesh = template_path(name)
        verts = len(load_object_mesh(mesh).vertices) if mesh is not None else 50
        h, o = rng.normal(0, 0.3, (6, M, 3)), rng.normal(0, 0.3, (6, N_OBJ, 3))
        x = (o[:, None] - h[:, :, None]).reshape(6, -1)
        mu = x.mean(0)
        comps = np.linalg.svd(x - mu, full_matrices=False)[2][:K]
        out[name] = {"mean": mu.astype(np.float32), "components": comps.astype(np.float32),
                     "smpl_anchor_indices": body_idx.reshape(22, 32).tolist(),
                     "object_anchor_indices": rng.integers(0, verts, size=N_OBJ).tolist()}  # fmt: skip
    with open(path, "wb") as f:
        pickle.dump(out, f, protocol=2)
    return out


# --- the release's equations, evaluated directly --------------------------------------------------------------


def _bn(x, sd, p):
    scale = sd[p + "weight"] / torch.sqrt(sd[p + "running_var"] + 1e-5)  # torch's BatchNorm1d eps
    return (x - sd[p + "running_mean"]) * scale + sd[p + "bias"]


def glow_mode(sd: dict, prefix: str, features: int, ctx: torch.Tensor) -> torch.Tensor:
    """f(z = 0 | ctx): the transforms inverted from the last: coupling y_T − NN(y_I, ctx), then x = (LU)⁻¹(y − b)
    with L, U filled in numpy's triangle order, then ActNorm (y − shift)·exp(−log_scale)."""

    def w(key):
        return sd[prefix + key].double()

    y = torch.zeros(ctx.shape[0], features, dtype=torch.float64)
    for layer in reversed(range(LAYERS)):
        a, lu, cp = (f"_transform._transforms.{3 * layer + i}." for i in range(3))
        ident, trans = sd[prefix + cp + "identity_features"], sd[prefix + cp + "transform_features"]
        net = cp + "transform_net."
        t = F.linear(
            torch.cat([y[:, ident], ctx], 1), w(net + "initial_layer.weight"), w(net + "initial_layer.bias")
        )
        for b in range(BLOCKS):
            blk = f"{net}blocks.{b}."
            s = {k[len(prefix) :]: v.double() for k, v in sd.items() if k.startswith(prefix + blk)}
            u = F.linear(
                F.relu(_bn(t, s, blk + "batch_norm_layers.0.")),
                s[blk + "linear_layers.0.weight"],
                s[blk + "linear_layers.0.bias"],
            )
            t = t + F.linear(
                F.relu(_bn(u, s, blk + "batch_norm_layers.1.")),
                s[blk + "linear_layers.1.weight"],
                s[blk + "linear_layers.1.bias"],
            )
        y = y.clone()
        y[:, trans] = y[:, trans] - F.linear(t, w(net + "final_layer.weight"), w(net + "final_layer.bias"))
        lower, upper = (
            torch.eye(features, dtype=torch.float64),
            torch.zeros(features, features, dtype=torch.float64),
        )
        lo, up = np.tril_indices(features, -1), np.triu_indices(features, 1)
        lower[lo] = w(lu + "lower_entries")
        upper[up] = w(lu + "upper_entries")
        upper[np.diag_indices(features)] = F.softplus(w(lu + "unconstrained_upper_diag")) + 1e-3
        y = torch.linalg.solve(lower @ upper, (y - w(lu + "bias")).T).T
        y = (y - w(a + "shift")) * torch.exp(-w(a + "log_scale"))
    return y


def release_forward(state: dict, image: torch.Tensor, labels: torch.Tensor):
    """β (B, 10), cam (B, 3), θ* (B, 132), γ* (B, k) as the release computes them (docs/method.md §5)."""
    seq = _backbone(torch.Generator().manual_seed(0))
    seq.load_state_dict(state["backbone"])
    c = seq(image).flatten(1).double()
    hd = {k: v.double() for k, v in state["header"].items()}
    o = F.linear(
        F.relu(F.linear(c, hd["layers.0.weight"], hd["layers.0.bias"])),
        hd["layers.2.weight"],
        hd["layers.2.bias"],
    )
    sf = state["stackflow"]
    theta = glow_mode(sf, "smpl_flow.flow.", 132, c)
    ctx = c + F.linear(
        theta, sf["smpl_pose_embedding.weight"].double(), sf["smpl_pose_embedding.bias"].double()
    )
    ctx = ctx + sf["object_embedding.weight"].double()[labels]
    return o[:, :10], hd["init_cam"] + o[:, 10:], theta, glow_mode(sf, "offset_flow.flow.", K, ctx)


# --- the tests --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    from body_fixtures import write_fake_smplh
    from dataset_fixtures import write_behave_fixture

    from hoi.body import build_body_model

    tmp = tmp_path_factory.mktemp("release")
    root = write_behave_fixture(tmp / "B", variants={"stackflow"})
    models = write_fake_smplh(tmp / "models", 0).parent.parent
    body = build_body_model("smplh", model_dir=models, gender="male")
    g = torch.Generator().manual_seed(0)
    state = official_checkpoint(tmp / "latest_checkpoint.pth", g)
    pca = official_pca(
        tmp / "behave_pca_models_n32_64_d32.pkl", BehaveDataset(root).object_template_path, BEHAVE_OBJECTS,
        body.num_vertices,
    )  # fmt: skip
    task = ImportOfficialTask(checkpoint=tmp / "latest_checkpoint.pth", pca=tmp / "behave_pca_models_n32_64_d32.pkl",
                              data=f"behave:{root}", out=tmp / "imported" / "stackflow.pt", body_model_dir=models)  # fmt: skip
    result = import_official(task)
    return {
        "tmp": tmp,
        "root": root,
        "models": models,
        "state": state,
        "pca": pca,
        "task": task,
        "result": result,
    }


def test_imported_forward_equals_the_release_equations(release):
    """Backbone feature, β, camera and the joint mode (θ*, γ*) of the imported model against the release's
    equations on the same weights, to 1e-5; the run config says what the weights need."""
    model, cfg = load_model(release["task"].out)
    assert cfg.data.crop.release_normalisation and cfg.model.init_cam_release and cfg.body == "smplh"
    assert (cfg.model.head_hidden, cfg.model.flow_hidden, cfg.model.flow_layers, cfg.model.flow_blocks) == (
        HEAD,
        HIDDEN,
        LAYERS,
        BLOCKS,
    )
    image = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    labels = torch.tensor([0, 7, 19])
    with torch.no_grad():
        c = model.net.features(image)
        shape, cam = model.net.head(c)
        theta, gamma = model.net.mode(c, labels)
        ref = release_forward(release["state"], image, labels)
    for ours, theirs in zip((shape, cam, theta, gamma), ref):
        scale = max(1.0, float(theirs.abs().max()))
        assert float((ours.double() - theirs).abs().max()) <= 1e-5 * scale
    assert float(gamma.abs().max()) > 0.1 and float((theta - theta.mean(0)).abs().max()) > 0.01  # not trivial


def test_imported_latent_space_decodes_and_encodes_as_the_dense_pca(release):
    """decode(γ) = μ + Cᵀγ and encode(x) = C (x − μ) of the release's dense rows, per object; the anchors are
    the pickle's indices into the centred templates, in the dataset's label order."""
    model, _ = load_model(release["task"].out)
    space = model.latent
    assert space.object_names == BEHAVE_OBJECTS and (space.m, space.n, space.k) == (M, N_OBJ, K)
    gamma = torch.randn(4, K, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    for label in (0, 9, 19):
        entry = release["pca"][BEHAVE_OBJECTS[label]]
        mu, comps = torch.from_numpy(entry["mean"]).double(), torch.from_numpy(entry["components"]).double()
        labels = torch.full((4,), label)
        dense = space.decode_offsets(gamma, labels).reshape(4, -1)
        assert torch.allclose(dense, mu + gamma @ comps, atol=1e-5)
        x = mu + gamma @ comps + 0.01 * torch.randn(4, mu.numel(), dtype=torch.float64)
        assert torch.allclose(
            space.encode_offsets(x.reshape(4, M, N_OBJ, 3), labels), (x - mu) @ comps.T, atol=1e-4
        )
        assert space.object_anchor_indices[label].tolist() == entry["object_anchor_indices"]
    assert (
        space.body_anchor_indices.tolist()
        == np.ravel(release["pca"]["backpack"]["smpl_anchor_indices"]).tolist()
    )


def test_imported_checkpoint_evaluates_on_behave(release, tmp_path):
    from train.eval.evaluate import evaluate_main

    summary = evaluate_main(
        release["task"].out, f"behave:{release['root']}", recipe="none", out=tmp_path / "ev"
    )
    assert summary["samples"] == 5 and (tmp_path / "ev" / "report.html").is_file()


def _bad(release, tmp_path, **change):
    task = ImportOfficialTask(**{**vars(release["task"]), "out": tmp_path / "out" / "x.pt", **change})
    return task


def test_import_refuses_what_does_not_fit(release, tmp_path):
    """Missing and unexpected keys (named as the release names them), another dataset's PCA, rows that are not
    offsets, a hostile pickle: one error naming the file; nothing is written."""
    state = dict(release["state"])
    header = dict(state["header"])
    del header["layers.2.bias"]
    torch.save({**state, "header": header}, tmp_path / "missing.pth")
    with pytest.raises(OfficialCheckpointError, match=r"missing.pth.*1 missing \(header\.layers\.2\.bias\)"):
        import_official(_bad(release, tmp_path, checkpoint=tmp_path / "missing.pth"))
    sf = {**state["stackflow"], "extra_head.weight": torch.zeros(2)}
    torch.save({**state, "stackflow": sf}, tmp_path / "extra.pth")
    with pytest.raises(
        OfficialCheckpointError, match=r"extra.pth.*unexpected.*stackflow\.extra_head\.weight"
    ):
        import_official(_bad(release, tmp_path, checkpoint=tmp_path / "extra.pth"))
    torch.save({"model": {}}, tmp_path / "suite.pth")
    with pytest.raises(OfficialCheckpointError, match=r"suite.pth: field 'backbone' is missing"):
        import_official(_bad(release, tmp_path, checkpoint=tmp_path / "suite.pth"))

    pca = {k: dict(v) for k, v in release["pca"].items()}
    pca["suitcase1"] = pca.pop("suitcase")
    with open(tmp_path / "intercap.pkl", "wb") as f:
        pickle.dump(pca, f)
    with pytest.raises(
        OfficialPCAError, match=r"intercap.pkl.*1 unknown \(\['suitcase1'\]\).*another dataset"
    ):
        import_official(_bad(release, tmp_path, pca=tmp_path / "intercap.pkl"))
    pca = {k: dict(v) for k, v in release["pca"].items()}
    pca["stool"]["components"] = np.random.default_rng(0).normal(size=(K, 3 * M * N_OBJ)).astype(np.float32)
    with open(tmp_path / "noise.pkl", "wb") as f:
        pickle.dump(pca, f)
    with pytest.raises(
        OfficialPCAError, match=r"noise.pkl: object 'stool'.*'components' row 0 is not an offset"
    ):
        import_official(_bad(release, tmp_path, pca=tmp_path / "noise.pkl"))

    class Hostile:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    with open(tmp_path / "hostile.pkl", "wb") as f:
        pickle.dump({"backpack": Hostile()}, f)
    with pytest.raises(UnsafePickleError, match=r"hostile.pkl: refused global"):
        import_official(_bad(release, tmp_path, pca=tmp_path / "hostile.pkl"))
    assert not (tmp_path / "out").exists()


def test_imported_files_load_when_moved_together(release, tmp_path):
    """The run config stores the latent file's absolute path; moved beside the checkpoint, it is found there."""
    import shutil

    out = release["task"].out
    latent = out.with_name(out.stem + ".latent.safetensors")
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(out, moved / out.name)
    shutil.copy(latent, moved / latent.name)
    hidden = latent.with_suffix(".away")
    latent.rename(hidden)
    try:
        with pytest.raises(Exception, match="latent"):
            load_model(out)  # neither the stored path nor a file beside it
        model, cfg = load_model(moved / out.name)
        assert model.object_names == BEHAVE_OBJECTS and cfg.latent == latent.resolve()
    finally:
        hidden.rename(latent)


def test_intercap_release_keeps_its_init_cam_and_twenty_embedding_rows(tmp_path):
    """InterCap's release: neutral SMPL-X, 10 objects in id order against 20 embedding rows, and the head's
    output added to InterCap's own init_cam, which the imported camera reproduces."""
    from body_fixtures import write_fake_smplx
    from dataset_fixtures import write_intercap_fixture

    from hoi.body import build_body_model
    from hoi.datasets.intercap import INTERCAP_OBJECTS, InterCapDataset

    root = write_intercap_fixture(tmp_path / "I")
    models = write_fake_smplx(tmp_path / "models", 0).parent.parent
    body = build_body_model("smplx", model_dir=models)
    cam = (0.1037, 0.5681, 2.6866)
    state = official_checkpoint(tmp_path / "c.pth", torch.Generator().manual_seed(4), init_cam=cam)
    names = tuple(INTERCAP_OBJECTS.values())
    official_pca(tmp_path / "p.pkl", InterCapDataset(root).object_template_path, names, body.num_vertices)
    task = ImportOfficialTask(checkpoint=tmp_path / "c.pth", pca=tmp_path / "p.pkl", data=f"intercap:{root}",
                              out=tmp_path / "o" / "ic.pt", body_model_dir=models)  # fmt: skip
    import_official(task)
    model, cfg = load_model(task.out)
    assert cfg.body == "smplx" and not cfg.model.init_cam_release
    assert cfg.model.camera_init == pytest.approx(cam, abs=1e-6)
    assert model.object_names == names and model.net.object_embedding.num_embeddings == 20
    image = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        _, ours = model.net.head(model.net.features(image))
        _, theirs, _, _ = release_forward(state, image, torch.tensor([0, 9]))
    assert float((ours.double() - theirs).abs().max()) <= 1e-5 * max(1.0, float(theirs.abs().max()))
