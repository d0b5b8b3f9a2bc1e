"""StackFLOW model and losses (docs/method.md §5, §6.2): GT-consistent predictions cost nothing, the offset losses match
dense references, object reprojection matches a hand computation, gradients reach every parameter and (by
finite differences) the body-model input through the Kabsch, and the file-loading errors are clear."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torchvision

from hoi.anchors import AnchorConfig
from hoi.body import build_body_model
from hoi.body.evaluate import evaluate_body
from hoi.instance import HOIInstance
from hoi.latent import LatentSpaceFormatError
from hoi.latent_build import LatentBuildConfig, anchors_of, build_latent_space
from hoi.object_pose import object_pose
from hoi.objects import make_default_object
from hoi.rotations import axis_angle_to_matrix, matrix_to_rot6d
from train.fit.losses import (
    LossConfig,
    gt_latent_targets,
    keypoint_reprojection,
    object_keypoints_2d,
    offset_l1,
    offset_l2,
    stackflow_terms,
    weigh,
)
from train.model.network import BackboneWeightsError, ModelConfig, StackFlowNet
from train.model.stackflow import StackFlow

OBJECTS = ("basketball", "boxsmall")
N_PER_OBJECT = 6  # k = N − 1 below: the PCA reproduces every training instance exactly
FX, FY, S = 500.0, 520.0, 256.0  # box side = S and box centre = principal point: the local camera is exact
CENTRE = (320.0, 240.0)
TINY = ModelConfig(backbone="resnet18", head_hidden=32, flow_hidden=16, flow_layers=2, flow_blocks=1)


@pytest.fixture(scope="module")
def body():
    return build_body_model("anny")


@pytest.fixture(scope="module")
def world(body, tmp_path_factory):
    """A latent space fitted on random anny instances, saved to a file, and the instances."""
    rng = np.random.default_rng(0)
    instances = []
    for obj in OBJECTS:
        for i in range(N_PER_OBJECT):
            shape = np.clip(0.5 + rng.normal(scale=0.1, size=body.shape_dim), 0.05, 0.95)
            instances.append(
                HOIInstance(
                    f"{obj}{i}",
                    "anny",
                    shape,
                    axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.2, size=(22, 3)))).numpy(),
                    np.zeros(3),
                    obj,
                    axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.5, size=3))).numpy(),
                    rng.normal(scale=0.2, size=3) + [0.0, 0.0, 0.4],
                )
            )
    templates = {n: make_default_object(n) for n in OBJECTS}
    cfg = LatentBuildConfig(k=N_PER_OBJECT - 1, anchors=AnchorConfig(body_per_part=2, object_count=8))
    latent, _ = build_latent_space(instances, body, templates, cfg)
    path = tmp_path_factory.mktemp("latent") / "latent.safetensors"
    latent.save(path)
    return {"latent": latent, "path": path, "instances": instances, "templates": templates}


def _crop_norm(points_cam: np.ndarray) -> np.ndarray:
    """Full pinhole projection (K), then the crop's normalisation (u − box centre) / box side."""
    u = FX * points_cam[..., 0] / points_cam[..., 2] + CENTRE[0]
    v = FY * points_cam[..., 1] / points_cam[..., 2] + CENTRE[1]
    return np.stack([(u - CENTRE[0]) / S, (v - CENTRE[1]) / S], axis=-1)


def _batch(body, world, ids=(0, 1, 6, 7), image_size=64, seed=1):
    """A training batch built from the instances with an independent camera-frame pipeline (numpy)."""
    rng = np.random.default_rng(seed)
    latent, insts = world["latent"], [world["instances"][i] for i in ids]
    B = len(insts)
    R_hoi = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.4, size=(B, 3)))).numpy()
    t_hoi = np.stack([rng.uniform(-0.2, 0.2, B), rng.uniform(-0.2, 0.2, B), rng.uniform(2.5, 3.5, B)], -1)
    pose = np.stack([i.pose for i in insts]).copy()
    pose[:, 0] = R_hoi
    shape = np.stack([i.shape for i in insts])
    pose_t, shape_t = torch.as_tensor(pose, dtype=torch.float32), torch.as_tensor(shape, dtype=torch.float32)
    J0 = body.rest_pelvis(shape_t).double().numpy()
    out = body(pose_t, shape_t, torch.as_tensor(t_hoi - J0, dtype=torch.float32))  # pelvis lands on t_hoi
    joints_cam = out.joints.double().numpy()
    labels = np.array([latent.label(i.object_name) for i in insts])
    kpts = np.zeros((B, 16, 3))
    weight = np.zeros((B, 16))
    for b, inst in enumerate(insts):
        kpts[b, :10] = world["templates"][inst.object_name].vertices[::7][:10]
        kpts[b, 10:] = rng.normal(size=(6, 3))  # padding: weight 0, must not count
        weight[b, :10] = 1.0
    R_rel, t_rel = np.stack([i.R_rel for i in insts]), np.stack([i.t_rel for i in insts])
    R_obj = R_hoi @ R_rel
    t_obj = np.einsum("bij,bj->bi", R_hoi, t_rel) + t_hoi
    kpts_cam = np.einsum("bij,bnj->bni", R_obj, kpts) + t_obj[:, None]
    f = lambda x, dt=torch.float32: torch.as_tensor(np.asarray(x), dtype=dt)  # noqa: E731
    return {
        "image": torch.randn(B, 3, image_size, image_size, generator=torch.Generator().manual_seed(seed)),
        "box_size": f(np.full(B, S)),
        "box_center": f(np.tile(CENTRE, (B, 1))),
        "focal": f(np.tile((FX, FY), (B, 1))),
        "principal": f(np.tile(CENTRE, (B, 1))),
        "pose": f(pose),
        "shape": f(shape),
        "joints_3d": f(joints_cam - t_hoi[:, None]),
        "joints_2d": f(_crop_norm(joints_cam)),
        "t_hoi": f(t_hoi),
        "R_rel": f(R_rel),
        "t_rel": f(t_rel),
        "object_label": f(labels, torch.int64),
        "object_kpts_3d": f(kpts),
        "object_kpts_2d": f(_crop_norm(kpts_cam)),
        "object_kpts_weight": f(weight),
        "visible_ratio": f(np.ones(B)),
        "is_augmented": torch.zeros(B, dtype=torch.bool),
        "sample_id": [i.instance_id for i in insts],
    }


def _gt_prediction(body, latent, batch, K=2):
    """The prediction a perfect network would make, written from the GT with the camera formulas by hand."""
    t = batch["t_hoi"].double()
    s = FX / (S * t[:, 2])
    cam = torch.stack([s, FX * t[:, 0] / t[:, 2] / S, FY * t[:, 1] / t[:, 2] / S], -1).float()
    theta = matrix_to_rot6d(batch["pose"]).reshape(-1, 132)
    gamma, anchors = gt_latent_targets(
        body, latent, batch["pose"], batch["shape"], batch["R_rel"], batch["t_rel"], batch["object_label"]
    )
    pred = {"shape": batch["shape"], "cam": cam, "theta": theta, "gamma": gamma}
    pred["theta_samples"], pred["gamma_samples"] = (
        theta.expand(K, *theta.shape),
        gamma.expand(K, *gamma.shape),
    )
    return pred, {**batch, "gamma": gamma, "anchors": anchors}


@pytest.mark.parametrize("offset_loss", ["release_l1", "paper_l2"])
def test_gt_consistent_prediction_costs_nothing(body, world, offset_loss):
    batch = _batch(body, world)
    cfg = LossConfig(offset_loss=offset_loss, loss_gamma_expectation=0.1)
    pred, target = _gt_prediction(body, world["latent"], batch)
    # The GT anchors are those the latent space was fitted on (hoi.latent_build, identity orientation).
    latent = world["latent"]
    insts = [world["instances"][i] for i in (0, 1, 6, 7)]
    for b, inst in enumerate(insts):
        q = latent.object_anchors[latent.label(inst.object_name)].numpy()
        h, o = anchors_of(body, [inst], latent.body_anchor_indices.numpy(), q)
        np.testing.assert_allclose(target["anchors"][b].numpy(), torch.cat([h[0], o[0]]).numpy(), atol=2e-6)
    terms = stackflow_terms(pred, target, body=body, latent=latent, cfg=cfg)
    supervised = set(cfg.weights()) - {"loss_theta_nll", "loss_gamma_nll"}
    assert set(terms) == supervised
    for name, value in terms.items():
        assert abs(value.item()) < 2e-5, (name, value.item())
    # The same terms are not zero for a wrong prediction (the test can fail): move the pelvis, bend a joint.
    bad = {**pred, "cam": pred["cam"] + torch.tensor([0.02, 0.01, 0.0])}
    bad["theta"] = matrix_to_rot6d(
        batch["pose"] @ axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.3])).expand(4, 22, 3, 3)
    ).reshape(-1, 132)
    bad_terms = stackflow_terms(bad, target, body=body, latent=world["latent"], cfg=cfg)
    for name in ("loss_trans", "loss_joint_2d", "loss_joint_3d", "loss_body_pose", "object_reproj_loss"):
        assert bad_terms[name].item() > 1e-3, name


def test_weigh_applies_weights_and_trans_begin_epoch():
    cfg = LossConfig(trans_begin_epoch=3)
    terms = {"loss_beta": torch.tensor(2.0), "loss_trans": torch.tensor(float("inf"))}
    early = weigh(terms, cfg, epoch=3)
    assert early["loss_trans"].item() == 0.0 and early["total"].item() == pytest.approx(0.01)
    assert early["raw/loss_trans"].item() == float("inf")
    late = weigh({**terms, "loss_trans": torch.tensor(4.0)}, cfg, epoch=4)
    assert late["total"].item() == pytest.approx(0.005 * 2 + 0.1 * 4)


def test_non_finite_prediction_is_reported_not_raised(body, world):
    batch = _batch(body, world)
    pred, target = _gt_prediction(body, world["latent"], batch)
    pred["theta"] = pred["theta"].clone()
    pred["theta"][0, 0] = float("nan")
    terms = stackflow_terms(pred, target, body=body, latent=world["latent"], cfg=LossConfig())
    bad = sorted(k for k, v in terms.items() if not torch.isfinite(v))
    assert "loss_joint_3d" in bad and "object_reproj_loss" in bad and "loss_beta" not in bad


def _dense_offsets(y: np.ndarray, m: int) -> np.ndarray:
    h, o = y[:, :m], y[:, m:]
    out = np.empty((y.shape[0], m, o.shape[1], 3))
    for i in range(m):
        for j in range(o.shape[1]):
            out[:, i, j] = o[:, j] - h[:, i]
    return out


def test_offset_losses_match_dense_references():
    g = torch.Generator().manual_seed(3)
    m, n, B = 7, 5, 3
    y, y_hat = (
        torch.randn(B, m + n, 3, generator=g, dtype=torch.float64),
        torch.randn(B, m + n, 3, generator=g),
    )
    y_hat = y_hat.double()
    d, d_hat = _dense_offsets(y.numpy(), m), _dense_offsets(y_hat.numpy(), m)
    np.testing.assert_allclose(offset_l2(y_hat, y, m).item(), np.mean((d_hat - d) ** 2), rtol=1e-12)
    for chunk in (1, 2, 8):
        np.testing.assert_allclose(
            offset_l1(y_hat, y, m, chunk=chunk).item(), np.abs(d_hat - d).mean(), rtol=1e-12
        )


def test_object_reprojection_known_values(body, world):
    batch = _batch(body, world)
    latent = world["latent"]
    pred, _ = _gt_prediction(body, latent, batch)
    ev = evaluate_body(body, pred["theta"], pred["shape"], latent.body_anchor_indices)
    R_rel, t_rel = object_pose(latent, pred["gamma"], batch["object_label"], ev.anchors)
    args = (batch["object_kpts_3d"], pred["cam"], batch["focal"])
    gt = keypoint_reprojection(
        object_keypoints_2d(ev.rotmats[:, 0], R_rel, t_rel, *args),
        batch["object_kpts_2d"],
        batch["object_kpts_weight"],
    )
    assert gt.item() < 1e-5
    # Hand computation: one keypoint at the template origin, identity rotations, the pelvis on the optical
    # axis at z = 2 m (s = fx / (S z)); t_rel off by 0.1 m in x moves it by (fx / S) · 0.1 / z in u.
    z = 2.0
    cam = torch.tensor([[FX / (S * z), 0.0, 0.0]])
    eye = torch.eye(3)[None]
    kp = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]])
    w = torch.tensor([[1.0, 0.0]])  # the second keypoint is padding
    target_2d = object_keypoints_2d(eye, eye, torch.zeros(1, 3), kp, cam, torch.tensor([[FX, FY]]))
    moved = object_keypoints_2d(eye, eye, torch.tensor([[0.1, 0.0, 0.0]]), kp, cam, torch.tensor([[FX, FY]]))
    expected = (FX / S) * 0.1 / z / 2  # |du| + |dv| = du, over 2 coordinates
    assert keypoint_reprojection(moved, target_2d, w).item() == pytest.approx(expected, rel=1e-6)


def test_gradients_reach_body_input_through_kabsch(world):
    body64 = build_body_model("anny", dtype=torch.float64)
    latent = world["latent"]
    label = torch.tensor([latent.label("boxsmall")])
    gamma = torch.tensor(np.random.default_rng(5).normal(scale=0.05, size=(1, latent.k)))
    pose = axis_angle_to_matrix(torch.as_tensor(np.random.default_rng(6).normal(scale=0.2, size=(1, 22, 3))))

    g = torch.Generator().manual_seed(7)
    W, v = (
        torch.randn(1, 3, 3, generator=g, dtype=torch.float64),
        torch.randn(1, 3, generator=g, dtype=torch.float64),
    )

    def f(shape, rotvec):  # a smooth scalar of the Kabsch pose, as a function of the body-model input
        p = pose.clone()
        p[:, 18] = axis_angle_to_matrix(rotvec)  # left elbow
        h = evaluate_body(body64, p, shape, latent.body_anchor_indices).anchors
        R, t = object_pose(latent, gamma, label, h)
        return (R * W).sum() + (t * v).sum()

    # Off anny's phenotype anchors (0, 0.5, 1), where its interpolation is smooth.
    shape = torch.tensor([[0.37, 0.62, 0.41, 0.58, 0.44, 0.66]], dtype=torch.float64, requires_grad=True)
    rotvec = torch.tensor([[0.1, -0.4, 0.2]], dtype=torch.float64, requires_grad=True)
    g_shape, g_rot = torch.autograd.grad(f(shape, rotvec), (shape, rotvec))
    assert g_shape.abs().sum() > 0 and g_rot.abs().sum() > 0
    # Central differences along random directions (one per input), float64.
    eps = 1e-6
    with torch.no_grad():
        z6, z3 = torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64)
        r6, r3 = (
            torch.randn(1, 6, generator=g, dtype=torch.float64),
            torch.randn(1, 3, generator=g, dtype=torch.float64),
        )
        for du, dr in ((r6, z3), (z6, r3)):
            fd = (f(shape + eps * du, rotvec + eps * dr) - f(shape - eps * du, rotvec - eps * dr)) / (2 * eps)
            ad = (g_shape * du).sum() + (g_rot * dr).sum()
            assert ad.item() == pytest.approx(fd.item(), rel=1e-5, abs=1e-9), (ad.item(), fd.item())


def test_training_losses_reach_every_parameter_and_predict(world):
    model = StackFlow.from_config(
        dataclasses.replace(TINY, condition_on_shape=True), LossConfig(), world["path"], "anny"
    )
    body = model.body
    batch = _batch(body, world)
    out = model.training_losses(batch, epoch=31, generator=torch.Generator().manual_seed(0))
    weights = LossConfig().weights()
    assert set(weights) - {"loss_gamma_expectation"} <= set(out) and "total" in out
    assert all(torch.isfinite(v) for k, v in out.items()), out
    out["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reaches {missing}"
    # Seeded: the same generator seed gives the same loss (dropout aside: eval mode).
    model.eval()
    with torch.no_grad():
        a = model.training_losses(batch, epoch=0, generator=torch.Generator().manual_seed(4))["total"]
        b = model.training_losses(batch, epoch=0, generator=torch.Generator().manual_seed(4))["total"]
        c = model.training_losses(batch, epoch=0, generator=torch.Generator().manual_seed(5))["total"]
    assert a.item() == b.item() != c.item()
    pred = model.predict(batch)
    B = batch["image"].shape[0]
    assert pred["vertices"].shape == (B, body.num_vertices, 3) and pred["pose"].shape == (B, 22, 3, 3)
    R = pred["R_obj"]
    np.testing.assert_allclose((R @ R.transpose(1, 2)).numpy(), np.tile(np.eye(3), (B, 1, 1)), atol=1e-5)
    # Camera-frame vertices are the body posed with the predicted pose and shape, its pelvis at t_hoi.
    J0 = body.rest_pelvis(pred["shape"])
    ref = body(pred["pose"], pred["shape"], pred["t_hoi"] - J0).vertices
    np.testing.assert_allclose(pred["vertices"].numpy(), ref.numpy(), atol=1e-5)
    # The state dict leaves the body out and loads back strictly.
    state = model.state_dict()
    assert not any(k.startswith("body.") for k in state) and "latent_mean" in state
    model.load_state_dict(state, strict=True)


def test_backbone_weights_load_and_mismatch_error(tmp_path):
    ref = torchvision.models.resnet18(weights=None)
    with torch.no_grad():
        ref.conv1.weight.fill_(0.125)
    good = tmp_path / "r18.pt"
    torch.save(ref.state_dict(), good)  # with fc.*, which is ignored
    net = StackFlowNet(
        dataclasses.replace(TINY, backbone_weights=good), shape_dim=6, latent_dim=4, num_objects=2
    )
    assert torch.equal(net.backbone.conv1.weight, ref.conv1.weight)
    bad = tmp_path / "r34.pt"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), bad)
    with pytest.raises(BackboneWeightsError, match=r"r34\.pt.*; \d+ unexpected \(layer1\.2\."):
        StackFlowNet(
            dataclasses.replace(TINY, backbone_weights=bad), shape_dim=6, latent_dim=4, num_objects=2
        )
    with pytest.raises(BackboneWeightsError, match="does not exist"):
        StackFlowNet(
            dataclasses.replace(TINY, backbone_weights=tmp_path / "none.pt"),
            shape_dim=6,
            latent_dim=4,
            num_objects=2,
        )


def test_missing_latent_file_error(tmp_path):
    with pytest.raises(LatentSpaceFormatError, match=r"nope\.safetensors does not exist.*invoke pca"):
        StackFlow.from_config(TINY, LossConfig(), tmp_path / "nope.safetensors", "anny")


def test_default_camera_is_sane():
    cfg = ModelConfig()
    assert cfg.camera_init == pytest.approx((0.45, 0.0, 0.0))
    assert ModelConfig(init_cam_release=True).camera_init == (0.0, 0.75, 2.0)
    # s = 1 / (metric side of the padded box): a 1.85 m HOI padded by 1.2 at any depth and focal.
    assert 1.0 / (1.2 * 1.85) == pytest.approx(cfg.camera_init[0], abs=0.005)


def test_box_local_camera_is_exact_for_small_boxes(body, world):
    """The release's fixed 256 px virtual crop makes the local camera's depth wrong for a small box; the
    "box" option uses the box itself, so a perfect prediction again costs nothing (box centred on the
    principal point, where the local camera is exact)."""
    small = 48.0
    batch = _batch(body, world)
    scale = S / small  # crop-normalised coordinates are (u − c) / box side
    batch = {
        **batch,
        "box_size": torch.full_like(batch["box_size"], small),
        "joints_2d": batch["joints_2d"] * scale,
        "object_kpts_2d": batch["object_kpts_2d"] * scale,
    }
    pred, target = _gt_prediction(body, world["latent"], batch)
    pred["cam"] = pred["cam"] * torch.tensor([scale, scale, scale])  # s, tx, ty all scale with 1 / box side
    names = ("loss_joint_2d", "object_reproj_loss", "loss_joint_2d_sample", "object_sample_reproj_loss")
    exact = stackflow_terms(
        pred, target, body=body, latent=world["latent"], cfg=LossConfig(local_camera="box")
    )
    release = stackflow_terms(pred, target, body=body, latent=world["latent"], cfg=LossConfig())
    for name in names:
        assert exact[name].item() < 2e-5, (name, exact[name].item())
        assert release[name].item() > 100 * max(exact[name].item(), 1e-6), name


def test_default_weights_are_the_release_table():
    """docs/method.md §6.2's weight column ([rel] ``Model.loss_weights``), typed in from that table, not from the code."""
    spec = {
        "loss_beta": 0.005,
        "loss_global_orient": 0.01,
        "loss_body_pose": 0.05,
        "loss_pose_6d": 0.1,
        "loss_trans": 0.1,
        "loss_joint_3d": 0.05,
        "loss_joint_2d": 0.01,
        "loss_gamma": 0.1,
        "loss_offset": 0.01,
        "object_reproj_loss": 0.01,
        "loss_theta_nll": 0.001,
        "loss_gamma_nll": 0.001,
        "loss_joint_2d_sample": 0.01,
        "loss_pose_6d_samples": 0.1,
        "object_sample_reproj_loss": 0.01,
        "loss_gamma_expectation": 0.0,  # the paper's term; [rel] has none
    }
    cfg = LossConfig()
    assert cfg.weights() == spec
    assert (cfg.trans_begin_epoch, cfg.num_samples, cfg.theta_noise, cfg.gamma_noise) == (30, 2, 1e-3, 1e-2)


def test_sample_terms_are_the_mode_terms_averaged_over_samples(body, world):
    """Each of K distinct samples, scored alone as a mode, gives the sample terms' parts: catches a K/B mix-up
    in the batched (K·B) evaluation, which identical samples would hide."""
    batch = _batch(body, world)
    latent, cfg = world["latent"], LossConfig()
    pred, target = _gt_prediction(body, latent, batch, K=2)
    g = torch.Generator().manual_seed(5)
    thetas = [pred["theta"] + 0.05 * torch.randn(pred["theta"].shape, generator=g) for _ in range(3)]
    gammas = [pred["gamma"] + 0.05 * torch.randn(pred["gamma"].shape, generator=g) for _ in range(3)]
    sampled = {**pred, "theta_samples": torch.stack(thetas), "gamma_samples": torch.stack(gammas)}
    terms = stackflow_terms(sampled, target, body=body, latent=latent, cfg=cfg)
    alone = [
        stackflow_terms({**pred, "theta": t, "gamma": y}, target, body=body, latent=latent, cfg=cfg)
        for t, y in zip(thetas, gammas, strict=True)
    ]
    j2d = np.mean([a["loss_joint_2d"].item() / (22 * 2) for a in alone])  # sum/B → mean over B·22·2
    assert terms["loss_joint_2d_sample"].item() == pytest.approx(j2d, rel=1e-5)
    reproj = np.mean([a["object_reproj_loss"].item() for a in alone])  # equal weights in every sample
    assert terms["object_sample_reproj_loss"].item() == pytest.approx(reproj, rel=1e-5)
    orth = np.mean([a["loss_pose_6d"].item() for a in alone])
    assert terms["loss_pose_6d_samples"].item() == pytest.approx(orth, rel=1e-5)
    assert terms["loss_joint_2d_sample"].item() > 1e-3 and terms["object_sample_reproj_loss"].item() > 1e-4


def test_terms_cast_the_latent_once_and_equal_the_float64_decode_per_use(body, world):
    """stackflow_terms casts the float64 latent space to the prediction's dtype once and decodes the mode once
    for the offset and reprojection terms: both must equal the public functions on the stored float64 space,
    each decoding for itself (gather, then cast)."""
    batch = _batch(body, world)
    latent, cfg = world["latent"], LossConfig()
    pred, target = _gt_prediction(body, latent, batch, K=2)
    g = torch.Generator().manual_seed(3)
    gamma = (pred["gamma"] + 0.05 * torch.randn(pred["gamma"].shape, generator=g)).float()
    pred["gamma"] = gamma
    assert latent.components.dtype == torch.float64
    terms = stackflow_terms(pred, target, body=body, latent=latent, cfg=cfg)
    labels = batch["object_label"]
    offset = offset_l1(latent.decode(gamma, labels), target["anchors"], latent.m, chunk=cfg.offset_chunk)
    assert torch.equal(terms["loss_offset"], offset) and offset.item() > 1e-4  # bit for bit, and not trivial
    ev = evaluate_body(body, pred["theta"], pred["shape"], latent.body_anchor_indices, mesh=False)
    R_rel, t_rel = object_pose(latent, gamma, labels, ev.anchors)
    reproj = keypoint_reprojection(
        object_keypoints_2d(
            ev.rotmats[:, 0], R_rel, t_rel, batch["object_kpts_3d"], pred["cam"], batch["focal"]
        ),
        batch["object_kpts_2d"],
        batch["object_kpts_weight"],
    )
    # the body is posed once for mode + samples there, alone here: equal up to rounding
    assert terms["object_reproj_loss"].item() == pytest.approx(reproj.item(), rel=1e-5)
    assert reproj.item() > 1e-4
