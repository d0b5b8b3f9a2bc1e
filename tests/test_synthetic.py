"""The embedded HOI generator: every interaction type gives instances that touch, do not interpenetrate and
stand on the floor, checked on the world-frame meshes rebuilt from the instance alone (exact distances over
all vertices, not the generator's prefiltered ones); determinism; rejection and redraw."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from hoi.body import build_body_model
from hoi.body.skeleton import SMPL_JOINT_NAMES
from hoi.objects import make_default_object
from render.synthetic import INTERACTIONS, GateError, SyntheticConfig, SyntheticGenerator, feet_planted

PAIRS = sorted({(i.name, o) for i in INTERACTIONS for o in i.objects})
# The interaction types and the objects each must support.
REQUIRED = {
    "hold_front": {"boxsmall", "basketball", "backpack"},
    "carry_side": {"suitcase", "boxsmall"},
    "sit": {"stool", "chair"},
    "lean_on": {"tablesmall", "chair"},
    "lift_overhead": {"boxsmall", "basketball"},
    "push": {"boxlarge", "trashbin"},
    "type_on": {"keyboard"},
    "step_on": {"yogamat"},
    "kick": {"basketball"},
}


@pytest.fixture(scope="module")
def body():
    return build_body_model("anny")


def world_meshes(body, inst) -> tuple[np.ndarray, trimesh.Trimesh]:
    """Body vertices (V, 3) and the object mesh in the instance's world frame, from the instance alone."""
    shape = torch.tensor(inst.shape[None], dtype=body.dtype)
    j0 = body.rest_pelvis(shape)[0].double().numpy()
    with torch.no_grad():
        out = body(
            torch.tensor(inst.pose[None], dtype=body.dtype),
            shape,
            torch.tensor((inst.t_hoi - j0)[None], dtype=body.dtype),
        )
    tpl = make_default_object(inst.object_name)
    R, t = inst.object_pose()
    return out.vertices[0].double().numpy(), trimesh.Trimesh(tpl.vertices @ R.T + t, tpl.faces, process=False)


def test_every_required_interaction_and_object_is_generated():
    have: dict[str, set[str]] = {}
    for name, obj in PAIRS:
        have.setdefault(name, set()).add(obj)
    for name, objects in REQUIRED.items():
        assert objects <= have.get(name, set()), (name, objects - have.get(name, set()))


@pytest.mark.parametrize(("interaction", "obj"), PAIRS)
def test_instances_touch_rest_on_the_floor_and_do_not_interpenetrate(body, interaction, obj):
    cfg = SyntheticConfig(objects=(obj,), interactions=(interaction,))
    gen = SyntheticGenerator(body, cfg, seed=11)
    inst, report = gen.generate(0)
    assert (inst.interaction, inst.object_name) == (interaction, obj)
    inter = next(i for i in INTERACTIONS if i.name == interaction and obj in i.objects)
    verts, mesh = world_meshes(body, inst)
    parts = body.parts.numpy()
    for part in inter.contacts:
        pts = verts[np.isin(parts, [SMPL_JOINT_NAMES.index(p) for p in part.split("+")])]
        dist = np.abs(trimesh.proximity.closest_point(mesh, pts)[1]).min()
        assert dist < cfg.contact_tol, (part, dist)
    # Points outside the object's box cannot be inside it: the signed distance there is exact anyway.
    lo, hi = mesh.bounds
    near = verts[np.all((verts >= lo) & (verts <= hi), axis=1)]
    depth = trimesh.proximity.signed_distance(mesh, near).max() if len(near) else 0.0
    assert depth < cfg.penetration_tol
    # World frame: y up, the floor at 0, nothing below it.
    lowest_body, lowest_obj = verts[:, 1].min(), mesh.vertices[:, 1].min()
    assert min(lowest_body, lowest_obj) == pytest.approx(0.0, abs=1e-9)
    if inter.grounded:
        assert lowest_obj < cfg.floor_tol
        assert lowest_body < (cfg.dangle_tol if inter.seated else cfg.floor_tol)
    else:
        assert lowest_body < cfg.floor_tol  # a held object never lifts the person off the floor
    if feet_planted(inter, report["variant"]):  # both feet down, not one hovering
        feet = [
            verts[np.isin(parts, [SMPL_JOINT_NAMES.index(f"{side}_{p}") for p in ("ankle", "foot")])]
            for side in ("left", "right")
        ]
        assert max(f[:, 1].min() for f in feet) < cfg.floor_tol
    # The gate report describes this instance.
    assert max(report["contact_m"].values()) < cfg.contact_tol
    assert report["penetration_m"] == pytest.approx(max(depth, 0.0), abs=2e-3)


def test_generation_depends_only_on_seed_and_index(body):
    a = SyntheticGenerator(body, seed=4)
    b = SyntheticGenerator(body, seed=4)
    b.generate(7)  # other indices first: no state carries over
    for index in (2, 5):
        ia, ra = a.generate(index)
        ib, rb = b.generate(index)
        assert ra == rb
        for field in ("shape", "pose", "t_hoi", "R_rel", "t_rel"):
            assert np.array_equal(getattr(ia, field), getattr(ib, field)), field
    other, _ = SyntheticGenerator(body, seed=5).generate(2)
    assert not np.array_equal(other.pose, a.generate(2)[0].pose)


def test_balanced_draws_cover_every_pair_once_per_cycle(body):
    # The demo's three objects; ids from an offset that is not a multiple of the cycle.
    cfg = SyntheticConfig(objects=("boxsmall", "basketball", "chair"), balanced=True)
    gen = SyntheticGenerator(body, cfg, seed=2)
    expected = {(i.name, o) for i in INTERACTIONS for o in i.objects if o in cfg.objects}
    assert set(gen.pairs) == expected and len(gen.pairs) == len(expected) == 8
    first = 500_003
    got = [
        (inst.interaction, inst.object_name) for inst in (gen.generate(i)[0] for i in range(first, first + 8))
    ]
    assert sorted(got) == sorted(expected)  # each pair exactly once
    assert got == [gen.pairs[i % 8] for i in range(first, first + 8)]
    # The rest of the draw is still (seed, index)'s, and the random default draws the pair itself.
    again, _ = SyntheticGenerator(body, cfg, seed=2).generate(first)
    assert np.array_equal(again.pose, gen.generate(first)[0].pose)
    free = SyntheticGenerator(body, replace(cfg, balanced=False), seed=2)
    random_pairs = [
        (inst.interaction, inst.object_name)
        for inst in (free.generate(i)[0] for i in range(first, first + 8))
    ]
    assert len(set(random_pairs)) < len(expected)  # seed 2 repeats a pair in these 8 (checked): not a cycle


def test_rejected_draws_are_redrawn_and_impossible_gates_fail_clearly(body):
    # A tolerance most draws miss: some instance needs redraws, and what comes back passes the gate.
    cfg = SyntheticConfig(contact_tol=0.004)
    gen = SyntheticGenerator(body, cfg, seed=1)
    reports = []
    for index in range(8):
        try:
            reports.append(gen.generate(index)[1])
        except GateError:
            continue
    assert any(r["draw"] > 0 for r in reports)
    assert all(max(r["contact_m"].values()) < 0.004 for r in reports)
    impossible = SyntheticGenerator(body, SyntheticConfig(contact_tol=0.0, max_draws=3), seed=1)
    with pytest.raises(GateError, match="instance 3: no draw passed the gates in 3 tries"):
        impossible.generate(3)


def test_unknown_objects_and_empty_selections_are_refused(body):
    with pytest.raises(KeyError, match="unknown object"):
        SyntheticGenerator(body, SyntheticConfig(objects=("piano",)))
    with pytest.raises(ValueError, match="no interaction"):
        SyntheticGenerator(body, SyntheticConfig(objects=("keyboard",), interactions=("sit",)))
