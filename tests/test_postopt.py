"""Post-optimisation (train/eval/postopt.py): each recipe recovers a perturbed GT; the offset term alone pulls a
displaced object back; the silhouette lowers the mask error and its gradient reaches body and object; the
adaptive λ_coor is bounded on the reference EPro-PnP pickles; configs; early stop; shared human.

The network is untrained, so its posterior terms pull towards an arbitrary mode: they are off (weight 0)
in the recovery tests (the flows are still used: the paper recipe's body is f_θ(z_θ | c))."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, needs_reference_demo
from eval_fixtures import make_tiny_setup, perturbed_init

from hoi.metrics import hoi_chamfer
from train.eval.evaluate import EvalConfig, _collate, postopt_config, suite_samples
from train.eval.observations import SimulationConfig
from train.eval.postopt import PostOptConfig, coor_weights, lambda_coor_exp, postoptimise

NO_POSTERIOR = dict(w_theta_post=0.0, w_gamma_post=0.0, early_stop_patience=1000)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    s = make_tiny_setup(tmp_path_factory.mktemp("postopt"))
    # 192×144 renders with f ≈ 92 px: one pixel is ≈ 3 cm at 3 m, so the keypoints are noise-free here and
    # the grid has 1 mm of coordinate noise and no outliers (the noise model is tested in test_observations).
    sim = SimulationConfig(seed=1, keypoint_noise_px=0.0, coord_noise_m=0.001, outlier_fraction=0.0)
    cfg = EvalConfig(crop_size=64, simulation=sim)
    s["samples"] = list(suite_samples(s["dataset"], s["model"].body, s["model"].object_names, cfg))[:2]
    s["batch"], s["obs"] = _collate(s["samples"], "cpu")
    s["start"] = perturbed_init(s["samples"], s["model"])
    return s


def _chamfer(setup, params) -> np.ndarray:
    """(B, 2) unaligned human and object Chamfer (cm) against the GT meshes."""
    out = []
    faces = setup["model"].body.faces.numpy()
    for i, s in enumerate(setup["samples"]):
        R, t = params["R_obj"][i].double().numpy(), params["t_obj"][i].double().numpy()
        c = hoi_chamfer(params["vertices"][i].double().numpy(), s.object_vertices @ R.T + t, s.gt_human,
                        s.gt_object, faces, s.object_faces, alignment="none", samples=2000)  # fmt: skip
        out.append((c.human_cm, c.object_cm))
    return np.array(out)


def _initial_params(setup):
    """The perturbed start as geometry (a 0-step run)."""
    cfg = PostOptConfig(stages=1, steps=1, lr=1e-12, **NO_POSTERIOR)
    return postoptimise(setup["model"], setup["batch"], setup["obs"], cfg, init=setup["start"]["init"]).params


@pytest.mark.parametrize("recipe", ["paper", "release"])
def test_recipe_lowers_chamfer_from_perturbed_gt(setup, recipe):
    base = postopt_config(recipe)
    cfg = replace(base, stages=2, steps=30, lr=0.01, w_keypoints=1.0, **NO_POSTERIOR)
    before = _chamfer(setup, _initial_params(setup))
    res = postoptimise(setup["model"], setup["batch"], setup["obs"], cfg, init=setup["start"]["init"])
    after = _chamfer(setup, res.params)
    assert res.steps == 60 and len(res.history) == 60
    # The object moved 5 cm and turned 10°, the body 3.6 cm: both errors drop clearly, per sample.
    assert (after[:, 1] < 0.7 * before[:, 1]).all(), (before, after)
    assert (after[:, 0] < 0.8 * before[:, 0]).all(), (before, after)
    assert res.history[-1]["total"] < res.history[0]["total"]


def test_offset_term_alone_pulls_object_back(setup):
    """Only L_HO-offset, body and z_γ fixed: the object goes back to where the decoded offsets put it."""
    cfg = PostOptConfig(stages=1, steps=60, lr=0.01, w_keypoints=0, w_coor=0, w_offset=1.0,
                        fixed=("z_theta", "z_gamma", "t_hoi"), **NO_POSTERIOR)  # fmt: skip
    init, gt = setup["start"]["init"], setup["start"]["gt"]
    res = postoptimise(setup["model"], setup["batch"], setup["obs"], cfg, init=init)
    err0 = (init["t_rel"] - gt["t_rel"]).norm(dim=1)
    err1 = (res.params["t_rel"] - gt["t_rel"]).norm(dim=1)
    assert (err0 > 0.045).all() and (err1 < 0.3 * err0).all(), (err0, err1)
    # The body did not move (its variables were fixed).
    torch.testing.assert_close(res.params["t_hoi"], init["t_hoi"])


def test_offset_forms_agree_with_brute_force(setup):
    """The factored term is the RMS of the m·n offset differences, the dense one their mean |·| ([exp]),
    also when decoded as the official code does, through the dense 3·m·n × k PCA matrix (``reference``)."""
    from hoi.offsets import materialise_offsets
    from train.eval.postopt import Problem

    model, init = setup["model"], setup["start"]["init"]
    m = model.latent.m
    for form, reference in (("factored", False), ("dense_l1", False), ("dense_l1", True)):
        cfg = PostOptConfig(offset_form=form, reference=reference)
        problem = Problem(model, setup["batch"], init, setup["obs"], cfg)
        assert hasattr(problem, "dense_comps") == reference
        g = problem.geometry()
        value = problem.terms(g)["offset"]
        d = materialise_offsets(g["anchors"], m) - materialise_offsets(
            model.latent.decode(g["gamma"], problem.labels).float(), m
        )
        expected = (
            d.square().sum(-1).mean(dim=(1, 2)).sqrt() if form == "factored" else d.abs().mean(dim=(1, 2, 3))
        )
        torch.testing.assert_close(value, expected, rtol=1e-4, atol=1e-6)
        assert (value > 0.02).all()  # the displaced object


def test_silhouette_lowers_mask_error_and_reaches_body_and_object(setup):
    from train.eval.postopt import Problem, _Silhouette

    model, batch, obs = setup["model"], setup["batch"].copy(), setup["obs"]
    sub = [0]
    batch = {k: v[sub] for k, v in batch.items()}
    obs = obs.select(sub)
    init = {k: v[sub] for k, v in setup["start"]["init"].items()}
    meshes = {s.object_name: (s.object_vertices, s.object_faces) for s in setup["samples"]}
    cfg = PostOptConfig(recipe="release", stages=1, steps=12, lr=0.01, w_keypoints=0, w_coor=0, w_offset=0,
                        silhouette=True, w_silhouette=1.0, silhouette_steps=12, silhouette_resolution=48,
                        silhouette_spp=4, **NO_POSTERIOR)  # fmt: skip
    # One forward + backward by hand: the mask error's gradient reaches the object pose and the body.
    problem = Problem(model, batch, init, obs, cfg)
    sil = _Silhouette(model, obs, problem.labels, meshes, cfg)
    loss, img = sil(problem.geometry(), 0)
    loss.sum().backward()
    grads = {k: t.grad.clone() for k, t in problem.vars.items() if t.grad is not None}
    for name in ("t_rel", "R_rel", "pose6d", "t_hoi"):
        assert grads[name].abs().sum() > 0, name
    # The silhouette steps skin only the vertices the proxy reads: the same masks, loss and gradients as
    # through the full mesh (without set ids, the silhouette path falls back to the full mesh).
    assert problem.geometry(full=False, silhouette=True)["vertices"] is not None
    problem.set_silhouette_vertices(sil.vertex_ids)
    assert sil.proxy is not None and len(sil.vertex_ids) < model.body.num_vertices
    for t in problem.vars.values():
        t.grad = None
    loss_sub, img_sub = sil(problem.geometry(full=False, silhouette=True), 0)
    loss_sub.sum().backward()
    assert float((img_sub - img).abs().mean()) < 1e-4
    torch.testing.assert_close(loss_sub, loss.detach(), rtol=1e-3, atol=1e-6)
    for name, g in grads.items():
        cos = torch.nn.functional.cosine_similarity(problem.vars[name].grad.flatten(), g.flatten(), dim=0)
        assert cos > 0.999 and abs(float(problem.vars[name].grad.norm() / g.norm()) - 1) < 0.01, name
    res = postoptimise(model, batch, obs, cfg, init=init, object_meshes=meshes)
    first = np.mean([h["silhouette"] for h in res.history[:2]])
    last = np.mean([h["silhouette"] for h in res.history[-2:]])
    assert last < 0.8 * first, (first, last)
    assert res.seconds_silhouette > 0


def test_silhouette_needs_masks(setup):
    obs = replace(setup["obs"], person_mask=None)
    cfg = PostOptConfig(stages=1, steps=1, silhouette=True)
    with pytest.raises(ValueError, match="person_mask and object_mask"):
        postoptimise(setup["model"], setup["batch"], obs, cfg, init=setup["start"]["init"])


def test_early_stop_on_converged_loss(setup):
    """All weights 0: the loss is constant, so each stage stops after `patience` steps."""
    cfg = PostOptConfig(stages=2, steps=100, w_offset=0, w_keypoints=0, w_coor=0, w_theta_post=0,
                        w_gamma_post=0, early_stop_patience=5)  # fmt: skip
    res = postoptimise(setup["model"], setup["batch"], setup["obs"], cfg, init=setup["start"]["init"])
    assert res.steps == 2 * 6


@pytest.mark.parametrize("recipe", ["paper", "release"])
def test_multi_object_shares_one_human(setup, recipe):
    """docs/method.md §11: element 0's betas, pose and t_hoi are every element's; R_rel, t_rel stay per element.
    The second element starts with another shape, pose and pelvis, which must not leak into the human."""
    from hoi.rotations import axis_angle_to_matrix, matrix_to_rot6d

    init = {k: v.clone() for k, v in setup["start"]["init"].items()}
    init["shape"][1] += 0.5
    bend = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.3])).float()
    init["theta"][1] = matrix_to_rot6d(bend @ rot6d_matrices(init["theta"][1])).reshape(132)
    init["t_hoi"][1] += torch.tensor([0.2, 0.0, 0.0])
    cfg = replace(postopt_config(recipe), stages=1, steps=5, multi_object=True, **NO_POSTERIOR)
    res = postoptimise(setup["model"], setup["batch"], setup["obs"], cfg, init=init)
    v = res.params["vertices"]
    torch.testing.assert_close(v[0], v[1])
    torch.testing.assert_close(res.params["shape"][1], init["shape"][0])
    torch.testing.assert_close(res.params["t_hoi"][0], res.params["t_hoi"][1])
    assert not torch.allclose(res.params["t_rel"][0], res.params["t_rel"][1])
    # After 5 small steps the shared body is still element 0's start, not element 1's.
    assert (res.params["t_hoi"][0] - init["t_hoi"][0]).norm() < 0.05


def rot6d_matrices(theta: torch.Tensor) -> torch.Tensor:
    """(132,) rot6d → (22, 3, 3)."""
    from hoi.rotations import rot6d_to_matrix

    return rot6d_to_matrix(theta.reshape(22, 6))


@needs_reference_demo
def test_lambda_coor_is_bounded_on_reference_pickles():
    from train.eval.observations import real_observations

    folder = REFERENCE_DEMO / "multi_objects"
    w = torch.cat([
        real_observations(np.eye(3), correspondences=folder / f"3_4_keyboard_typing_026_3.object_coor.{o}.pkl").w2d
        for o in ("keyboard", "stool", "tablesmall")
    ])  # fmt: skip
    lam = lambda_coor_exp(w)
    assert (lam > 50).all() and lam.max() > 1e4  # docs/method.md §7.2's warning holds: 10²–10⁵
    # The default: a per-sample rescale of w2d to mean 1, so the term's overall weight is 1 on every file
    # (the relative trust of the cells is kept).
    normalised = coor_weights(w, PostOptConfig())
    torch.testing.assert_close(normalised, w / w.mean(dim=(1, 2), keepdim=True))
    torch.testing.assert_close(normalised.mean(dim=(1, 2)), torch.ones(3))
    clamped = coor_weights(w, PostOptConfig(coor_weighting="exp_clamped", lambda_max=10.0))
    assert (clamped <= 10.0 * w * (1 + 1e-6)).all()
    # [exp]'s formula as written: the overall weight λ·mean(w) reaches the hundreds on these files.
    exploded = coor_weights(w, PostOptConfig(coor_weighting="exp")).mean(dim=(1, 2))
    assert exploded.max() > 100


def test_configs_load_and_check():
    paper, release = postopt_config("paper"), postopt_config("release")
    assert (paper.lr, paper.steps, paper.decay) == (0.01, 300, 1.0)
    assert (release.lr, release.steps, release.decay, release.w_coor) == (0.04, 150, 10.0, 10.0)
    assert postopt_config("paper", silhouette=True).silhouette
    with pytest.raises(ValueError, match="fixed"):
        PostOptConfig(fixed=("nope",))
    with pytest.raises(FileNotFoundError, match="recipe 'dense'"):
        postopt_config("dense")


@needs_reference_demo
def test_real_demo_inputs_through_the_paper_recipe(setup):
    """The reference photo's OpenPose keypoints, EPro-PnP keyboard pickle and masks drive the paper recipe:
    every term stays finite and the data terms drop (the object label is a stand-in: the tiny latent space
    knows only the rendered boxes; x3d carries the keyboard's own template coordinates)."""
    from hoi.datasets.masks import mask_bbox, read_image
    from train.eval.observations import real_observations
    from train.eval.samples import crop_input

    demo = REFERENCE_DEMO / "multi_objects" / "3_4_keyboard_typing_026_3"
    K = np.array([[979.7844, 0, 1018.952], [0, 979.840, 779.486], [0, 0, 1]])
    obs = real_observations(
        K,
        keypoints=f"{demo}.color_keypoints.json",
        correspondences=f"{demo}.object_coor.keyboard.pkl",
        person_mask=f"{demo}.person_mask.jpg",
        object_mask=f"{demo}.object_mask.keyboard.jpg",
        image=f"{demo}.color.jpg",
    )
    union = (obs.person_mask[0] > 0.5) | (obs.object_mask[0] > 0.5)
    inputs = crop_input(
        read_image(f"{demo}.color.jpg"), mask_bbox(union.numpy()), K, EvalConfig(crop_size=64)
    )
    batch = {k: v[None] for k, v in inputs.items()} | {"object_label": torch.tensor([0])}
    cfg = replace(postopt_config("paper"), stages=2, steps=15, lr=0.02, **NO_POSTERIOR)
    res = postoptimise(setup["model"], batch, obs, cfg)
    first, last = res.history[0], res.history[-1]
    assert all(np.isfinite(v) for h in res.history for v in h.values())
    assert last["keypoints"] < first["keypoints"] and last["coor"] < first["coor"]


def test_silhouette_crop_camera_and_targets():
    """The silhouette crop: K' is K followed by the image → crop affine, the masks' HOI box sits centred
    in the crop at side R / padding, and the cropped targets keep each mask's area and centroid."""
    from train.eval.observations import Observations
    from train.eval.postopt import _mask_targets, crop_camera

    K = np.array([[500.0, 0.0, 321.3], [0.0, 480.0, 239.7], [0.0, 0.0, 1.0]])
    person = np.zeros((480, 640), np.float32)
    person[100:220, 300:351] = 1.0
    obj = np.zeros_like(person)
    obj[200:240, 340:420] = 1.0
    R, pad = 32, 1.25
    obs = Observations(
        K=torch.tensor(K, dtype=torch.float32)[None],
        person_mask=torch.from_numpy(person)[None],
        object_mask=torch.from_numpy(obj)[None],
    )
    Kc, target = _mask_targets(obs, PostOptConfig(silhouette_resolution=R, silhouette_padding=pad))
    box = (300, 100, 419, 239)  # the union's inclusive box
    Kc_ref, A = crop_camera(box, K, R, pad)
    np.testing.assert_allclose(Kc[0].double().numpy(), Kc_ref, rtol=1e-6)
    to_crop = lambda uv: uv @ A[:, :2].T + A[:, 2]  # noqa: E731
    pts = np.array([[0.1, -0.2, 2.0], [-0.3, 0.25, 3.5]])
    uv, uvc = pts @ K.T, pts @ Kc_ref.T
    np.testing.assert_allclose(uvc[:, :2] / uvc[:, 2:], to_crop(uv[:, :2] / uv[:, 2:]), atol=1e-9)
    # The box's outer pixel edges land symmetric about the crop centre, its longer side R / padding wide.
    edges = to_crop(np.array([[299.5, 99.5], [419.5, 239.5]]))
    np.testing.assert_allclose(edges.mean(axis=0), [(R - 1) / 2] * 2, atol=1e-9)
    np.testing.assert_allclose(edges[1, 1] - edges[0, 1], R / pad)
    px = pad * 140 / R  # image pixels per crop pixel
    rows, cols = np.mgrid[0:R, 0:R]
    for k, m in enumerate((person, obj)):
        t = target[0, k].double().numpy()
        assert t.min() >= 0 and t.max() <= 1 + 1e-6
        # Area-preserving (a covered fraction per crop pixel); measured 0.05 % and 0.016 px: the residue of
        # the bilinear warp at f·R before the area average.
        np.testing.assert_allclose(t.sum() * px**2, m.sum(), rtol=3e-3)
        ys, xs = np.nonzero(m)
        centre = to_crop(np.array([xs.mean(), ys.mean()]))
        np.testing.assert_allclose(
            [(t * cols).sum() / t.sum(), (t * rows).sum() / t.sum()], centre, atol=0.03
        )


def test_fast_forms_match_the_plain_ones(setup):
    """The post-optimisation's shortcuts against the plain computations they replace: the flows with their
    context part split off (train.model.frozen_flow.FrozenFlow) against ``from_noise`` with the full context,
    and the steps that skin only the anchors + BODY_25 vertices against the full mesh (same terms)."""
    from train.eval.postopt import Problem

    model = setup["model"]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            pr = Problem(model, setup["batch"], setup["start"]["init"], setup["obs"], postopt_config("paper"))
            assert pr.pose_flow.fast and pr.offset_flow.fast
            g = torch.Generator().manual_seed(4)
            z_t = pr.vars["z_theta"] + 0.5 * torch.randn(pr.vars["z_theta"].shape, generator=g)
            z_g = pr.vars["z_gamma"] + 0.5 * torch.randn(pr.vars["z_gamma"].shape, generator=g)
            net = model.net
            theta = net.pose_flow.from_noise(z_t, pr.c)
            gamma = net.offset_flow.from_noise(z_g, net.offset_context(pr.c, theta, pr.labels, pr.shape_ctx))
            torch.testing.assert_close(pr.pose_flow.from_noise(z_t), theta, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(pr.offset_flow.from_noise(z_g, theta), gamma, rtol=1e-4, atol=1e-4)
            pr.vars["z_theta"].copy_(z_t)
            pr.vars["z_gamma"].copy_(z_g)
            full, sub = pr.geometry(full=True), pr.geometry(full=False)
            assert sub["vertices"] is None and full["kp_vertices"] is None
            torch.testing.assert_close(sub["anchors"], full["anchors"], rtol=1e-5, atol=1e-6)
            t_full, t_sub = pr.terms(full), pr.terms(sub)
            assert set(t_full) == set(t_sub) and "keypoints" in t_full
            for key in t_full:
                torch.testing.assert_close(t_sub[key], t_full[key], rtol=1e-4, atol=1e-5)
            # Silhouette steps: the same subset plus the vertices the silhouette draws, in camera axes.
            assert sub["silhouette_vertices"] is None
            ids = torch.randperm(model.body.num_vertices, generator=g)[:500]
            pr.set_silhouette_vertices(ids)
            sil = pr.geometry(full=False, silhouette=True)
            torch.testing.assert_close(
                sil["silhouette_vertices"], full["vertices"][:, ids], rtol=1e-5, atol=1e-6
            )
            torch.testing.assert_close(sil["kp_vertices"], sub["kp_vertices"], rtol=1e-6, atol=1e-7)
            torch.testing.assert_close(sil["anchors"], sub["anchors"], rtol=1e-6, atol=1e-7)
    finally:
        model.train(was_training)


def test_fast_flows_gradients_and_sparse_keypoints(setup):
    """The frozen flows' hand-written backward (train.model.frozen_flow._Conditioner) against autograd through the
    flows' own ``from_noise``; the steps' vertex subset is small and their BODY_25 keypoints are the dense
    regressor's on the full mesh within 1 mm (hoi.body.body25.sparse_keypoint_weights)."""
    from hoi.body import body25
    from hoi.body.base import BodyOutput
    from train.eval.postopt import Problem

    model = setup["model"]
    was_training = model.training
    model.eval()
    try:
        cfg = replace(postopt_config("paper"), flow_grad_dtype="float32")  # bfloat16: the test below
        pr = Problem(model, setup["batch"], setup["start"]["init"], setup["obs"], cfg)
        g = torch.Generator().manual_seed(5)
        z_t = pr.vars["z_theta"].detach() + 0.5 * torch.randn(pr.vars["z_theta"].shape, generator=g)
        z_g = pr.vars["z_gamma"].detach() + 0.5 * torch.randn(pr.vars["z_gamma"].shape, generator=g)
        w_t, w_g = torch.randn(z_t.shape, generator=g), torch.randn(z_g.shape, generator=g)
        net, grads = model.net, []
        for fast in (True, False):
            a, b = z_t.clone().requires_grad_(True), z_g.clone().requires_grad_(True)
            if fast:
                theta = pr.pose_flow.from_noise(a)
                gamma = pr.offset_flow.from_noise(b, theta)
            else:
                theta = net.pose_flow.from_noise(a, pr.c)
                ctx = net.offset_context(pr.c, theta, pr.labels, pr.shape_ctx)
                gamma = net.offset_flow.from_noise(b, ctx)
            ((w_t * theta).sum() + (w_g * gamma).sum() + gamma.square().sum()).backward()
            grads.append((a.grad, b.grad))
        assert grads[1][0].abs().max() > 1e-3 and grads[1][1].abs().max() > 1e-3
        for fast_grad, plain_grad in zip(*grads):
            torch.testing.assert_close(fast_grad, plain_grad, rtol=1e-4, atol=1e-5)

        assert len(pr.kp_ids) < 400 and len(pr.vertex_ids) == model.latent.m + len(pr.kp_ids)
        with torch.no_grad():
            geo = pr.geometry(full=True)
            dense = body25(model.body, BodyOutput(vertices=geo["vertices"], joints=geo["joints"]))
            sub = pr.geometry(full=False)
            ours = body25(model.body, BodyOutput(vertices=sub["kp_vertices"], joints=sub["joints"]),
                          vertex_ids=pr.kp_ids, keypoint_weights=pr.kp_weights)  # fmt: skip
        assert float((ours - dense).norm(dim=-1).max()) <= 1e-3
    finally:
        model.train(was_training)


def test_reference_computation_matches_the_fast_one(setup):
    """``reference=true`` (the official code's computation, used with ``offset_form=dense_l1`` as the dense
    baseline of ``bench.evaluate``: whole mesh every step, dense BODY_25 regressor, the flows' own
    from_noise) computes the same terms and gradients as the default fast path, up to float rounding and the
    sparse regressor's ≤ 1 mm, from the same perturbed start."""
    from train.eval.postopt import Problem, stage_weights

    model = setup["model"]
    was_training = model.training
    model.eval()
    model.requires_grad_(False)
    out = {}
    try:
        for reference in (False, True):
            cfg = replace(postopt_config("paper"), reference=reference, flow_grad_dtype="float32")
            pr = Problem(model, setup["batch"], setup["start"]["init"], setup["obs"], cfg)
            g = pr.geometry(full=False)
            terms = pr.terms(g)
            w = stage_weights(cfg, 0)
            sum(w[k] * v for k, v in terms.items()).mean().backward()
            out[reference] = (pr, {k: v.detach() for k, v in terms.items()},
                              {k: t.grad.clone() for k, t in pr.vars.items()})  # fmt: skip
    finally:
        model.requires_grad_(True)
        model.train(was_training)
    (fast, t_fast, g_fast), (ref, t_ref, g_ref) = out[False], out[True]
    assert fast.pose_flow.fast and not ref.pose_flow.fast and not ref.offset_flow.fast
    assert ref.kp_weights is model.body.keypoint_weights and fast.kp_weights is not ref.kp_weights
    assert set(t_fast) == set(t_ref) and "keypoints" in t_fast
    for key in t_fast:
        torch.testing.assert_close(t_ref[key], t_fast[key], rtol=2e-3, atol=1e-4)
    for key in g_fast:
        cos = torch.nn.functional.cosine_similarity(g_ref[key].flatten(), g_fast[key].flatten(), dim=0)
        assert cos > 0.999, (key, float(cos))


def test_bfloat16_flow_gradients_agree_with_float32(setup):
    """``flow_grad_dtype: bfloat16`` (the flows' backward products in bf16, everything else float32) against
    float32: the same values, gradients within bf16 rounding, and a whole run that ends where float32's does."""
    from train.eval.postopt import Problem, flow_grad_dtype

    model = setup["model"]
    base = replace(postopt_config("paper"), **NO_POSTERIOR, stages=1, steps=40)
    assert flow_grad_dtype(replace(base, flow_grad_dtype="float32"), torch.device("cpu")) == torch.float32
    assert flow_grad_dtype(replace(base, flow_grad_dtype="auto"), torch.device("cuda")) == torch.float32
    g = torch.Generator().manual_seed(6)
    was_training = model.training
    model.eval()
    out = {}
    try:
        for dtype in ("float32", "bfloat16"):
            pr = Problem(model, setup["batch"], setup["start"]["init"], setup["obs"],
                          replace(base, flow_grad_dtype=dtype))  # fmt: skip
            if not out:  # the same point and projections for both
                z_t = pr.vars["z_theta"].detach() + 0.5 * torch.randn(pr.vars["z_theta"].shape, generator=g)
                z_g = pr.vars["z_gamma"].detach() + 0.5 * torch.randn(pr.vars["z_gamma"].shape, generator=g)
                w_t, w_g = torch.randn(z_t.shape, generator=g), torch.randn(z_g.shape, generator=g)
            a, b = z_t.clone().requires_grad_(True), z_g.clone().requires_grad_(True)
            theta = pr.pose_flow.from_noise(a)
            gamma = pr.offset_flow.from_noise(b, theta)
            ((w_t * theta).sum() + (w_g * gamma).sum() + gamma.square().sum()).backward()
            out[dtype] = (theta.detach(), gamma.detach(), a.grad, b.grad)
    finally:
        model.train(was_training)
    (th32, ga32, *g32), (th16, ga16, *g16) = out["float32"], out["bfloat16"]
    assert torch.equal(th32, th16) and torch.equal(ga32, ga16)  # the forward does not change
    for a32, a16 in zip(g32, g16):
        cos = torch.nn.functional.cosine_similarity(a32.flatten(), a16.flatten(), dim=0)
        assert a32.abs().max() > 1e-3 and 0.999 < cos, float(cos)
    assert not torch.equal(g32[0], g16[0])  # the bf16 products did run (the tiny flows barely move z_γ's)
    runs = {d: postoptimise(model, setup["batch"], setup["obs"], replace(base, flow_grad_dtype=d),
                            init=setup["start"]["init"]) for d in ("float32", "bfloat16")}  # fmt: skip
    moved = (runs["float32"].params["vertices"] - _initial_params(setup)["vertices"]).norm(dim=-1)
    gap = (runs["float32"].params["vertices"] - runs["bfloat16"].params["vertices"]).norm(dim=-1)
    assert float(gap.max()) < 1e-3, float(gap.max())  # < 1 mm after 40 steps
    assert float(moved.mean()) > 20 * float(gap.mean()), (float(moved.mean()), float(gap.mean()))


def test_fused_reprojection_term_matches_autograd_and_finite_differences():
    """The 2D–3D term's one-pass forward / backward (train.eval.postopt._WeightedReprojectionL1) on the
    weighted points only (_nonzero_first) equals the autograd form over the whole grid, value and gradient,
    points behind the camera (clamped depth) included; and its gradient passes a finite-difference check."""
    from train.eval.postopt import _dehomogenise, _nonzero_first, _WeightedReprojectionL1

    g = torch.Generator().manual_seed(0)
    B, N = 3, 200
    KR = (
        torch.randn(B, 3, 3, generator=g, dtype=torch.float64) * 0.3 + torch.eye(3, dtype=torch.float64) * 500
    )
    KR[:, 2] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) + 0.05 * torch.randn(
        B, 3, generator=g, dtype=torch.float64
    )
    Kt = torch.randn(B, 3, generator=g, dtype=torch.float64) * 5
    Kt[:, 2] = 2.5
    x3d = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.3
    x3d[0, :5, 2] = -60.0  # behind the camera: depth clamped, no depth gradient
    x2d = torch.randn(B, N, 2, generator=g, dtype=torch.float64) * 50
    w = torch.rand(B, N, 2, generator=g, dtype=torch.float64)
    w[torch.rand(B, N, generator=g) < 0.6] = 0.0  # most of the grid off the object
    w[2] = 0.0
    w[2, 7] = 1.0  # one weighted point in the last element

    def reference(KR, Kt):
        uv = _dehomogenise(torch.baddbmm(Kt[:, None], x3d, KR.transpose(1, 2)))
        return (w * (uv - x2d).abs()).mean(dim=(1, 2))

    pts = _nonzero_first(x3d, x2d, w)
    assert pts.x3d.shape[1] == int((w != 0).any(-1).sum(1).max()) < N and pts.count == N
    a = [KR.clone().requires_grad_(True), Kt.clone().requires_grad_(True)]
    b = [KR.clone().requires_grad_(True), Kt.clone().requires_grad_(True)]
    ours, ref = _WeightedReprojectionL1.apply(*a, pts), reference(*b)
    coeff = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    (ours * coeff).sum().backward()
    (ref * coeff).sum().backward()
    assert torch.allclose(ours, ref, rtol=1e-12, atol=1e-12)
    for x, y in zip(a, b):
        assert torch.allclose(x.grad, y.grad, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda KR, Kt: _WeightedReprojectionL1.apply(KR, Kt, pts),
        (KR.clone().requires_grad_(True), Kt.clone().requires_grad_(True)),
    )
