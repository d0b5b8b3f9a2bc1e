"""Anny (NAVER, Apache-2.0, shipped in the ``anny`` pip package) behind the SMPL-style ``BodyModel`` API.

Frame. Anny's native frame is z up, metres, the body facing -y with its left side at +x. Rest vertices and
bone heads are rotated into the SMPL canonical frame (y up, facing +z, left at +x) by
``ANNY_TO_CANONICAL``; no scaling is needed.

Pose. A pose matrix means the same physical rotation as in SMPL: for SMPL joint j, ``pose[:, j]`` is the
rotation of joint j relative to its parent, in canonical axes, about the joint, measured from the rest
pose. Linear blend skinning only needs, per anny bone, the rigid motion from rest to posed, so the
skinning here ignores anny's bone frames altogether: each anny bone c gets a world-axes rotation D_c
about its head and the chain composes ``A_c = A_parent(c) D_c`` (exactly SMPL's kinematic chain, run by
``anny.utils.kinematics.forward_kinematic`` on rest frames of identity orientation, where its
``local-ref`` deltas are world-axes rotations about the bone heads). Anny bones that no SMPL joint drives
keep D = I and follow their parents.

Rest pose. anny's rest pose is an A-pose (arms 48 degrees down, elbows flexed 44 degrees forward), SMPL's
is a T-pose. With ``rest_pose='tpose'`` (default) identity pose is turned into a T-pose by fixed swing
rotations (computed per shape, so every shape gets one): at the shoulder, elbow and wrist the bone is
swung by the smallest rotation that points it along +x (left) / -x (right), which raises the arms,
straightens the elbows and leaves the palms facing down as in SMPL. A body pose R is then applied on top:
the anny delta of joint j is ``D_j = E_p^T R_j E_j`` where ``E_j`` is the accumulated correction of
joint j and ``E_p`` that of its parent, so that R acts in canonical axes on the T-posed body.
``rest_pose='native'`` keeps anny's A-pose (E = I).

SMPL joint -> anny bone(s) (``.L`` for the SMPL left side, ``.R`` for the right):

===================  ==============================================  ===============================
SMPL joint           anny bone                                       why
===================  ==============================================  ===============================
pelvis               root                                            the rig root, at the pelvis
left/right_hip       upperleg01                                      head at the hip joint
spine1               spine03                                         13.6 cm above the pelvis
left/right_knee      lowerleg01                                      knee
spine2               spine02                                         21 cm above the pelvis
left/right_ankle     foot                                            ankle
spine3               spine01                                         chest, parent of clavicles/neck
left/right_foot      toe1-1 ... toe5-1 (all five, joint = mean)      ball of the foot
neck                 neck01                                          base of the neck
left/right_collar    clavicle                                        collar bone
head                 head                                            top of the neck
left/right_shoulder  upperarm01                                      gleno-humeral joint
left/right_elbow     lowerarm01                                      elbow
left/right_wrist     wrist                                           wrist
===================  ==============================================  ===============================

Unmapped bones (pelvis.L/R, spine05/04, twist bones upperleg02/lowerleg02/upperarm02/lowerarm02,
shoulder01, neck02/03, fingers, metacarpals, toes beyond the first phalanx, eyes) keep identity rotation.

Joints = posed heads of the mapped bones (the foot joint is the mean of the five toe heads). Parts =
per-vertex argmax of anny's skinning weights, each anny bone assigned to the SMPL joint of its nearest
mapped ancestor (itself if mapped). Shape = anny's phenotype parameters in ``ANNY_PHENOTYPE_NAMES`` order,
each in [0, 1] (values outside are clamped by anny), default 0.5 (anny's neutral), except gender: 0 =
male, 1 = female, 0.5 = neutral, picked by the ``gender`` argument. Face and foot keypoints come from the
COCO-WholeBody-style regressor anny ships (``anny/data/keypoints/coco.pth``).

The first instantiation builds anny's model cache under ``ANNY_CACHE_DIR`` (about 60 s); later ones
load it (about 1 s).
"""

from __future__ import annotations

import contextlib
from typing import Literal

import torch
from torch import Tensor

from hoi.body.base import BodyModel
from hoi.body.skeleton import FACE_FOOT_KEYPOINT_NAMES, NUM_BODY_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS

ANNY_PHENOTYPE_NAMES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
"""Order of the anny shape vector (B, 6); each value in [0, 1]."""

ANNY_GENDER_VALUES: dict[str, float] = {"male": 0.0, "neutral": 0.5, "female": 1.0}

ANNY_TO_CANONICAL: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
"""Rotation taking anny's native axes (z up, facing -y) to the SMPL canonical axes: x_can = M x_anny."""

_TOES = ("toe1-1", "toe2-1", "toe3-1", "toe4-1", "toe5-1")

ANNY_BONES_FOR_SMPL: dict[str, tuple[str, ...]] = {
    "pelvis": ("root",),
    "left_hip": ("upperleg01.L",),
    "right_hip": ("upperleg01.R",),
    "spine1": ("spine03",),
    "left_knee": ("lowerleg01.L",),
    "right_knee": ("lowerleg01.R",),
    "spine2": ("spine02",),
    "left_ankle": ("foot.L",),
    "right_ankle": ("foot.R",),
    "spine3": ("spine01",),
    "left_foot": tuple(f"{t}.L" for t in _TOES),
    "right_foot": tuple(f"{t}.R" for t in _TOES),
    "neck": ("neck01",),
    "left_collar": ("clavicle.L",),
    "right_collar": ("clavicle.R",),
    "head": ("head",),
    "left_shoulder": ("upperarm01.L",),
    "right_shoulder": ("upperarm01.R",),
    "left_elbow": ("lowerarm01.L",),
    "right_elbow": ("lowerarm01.R",),
    "left_wrist": ("wrist.L",),
    "right_wrist": ("wrist.R",),
}
"""SMPL joint name -> the anny bones it drives (see the module docstring)."""

# T-pose alignment: SMPL joint -> (segment start bone, segment end bone, target direction, canonical).
_TPOSE_SEGMENTS: dict[str, tuple[str, str, tuple[float, float, float]]] = {
    "left_shoulder": ("upperarm01.L", "lowerarm01.L", (1.0, 0.0, 0.0)),
    "right_shoulder": ("upperarm01.R", "lowerarm01.R", (-1.0, 0.0, 0.0)),
    "left_elbow": ("lowerarm01.L", "wrist.L", (1.0, 0.0, 0.0)),
    "right_elbow": ("lowerarm01.R", "wrist.R", (-1.0, 0.0, 0.0)),
    "left_wrist": ("wrist.L", "finger3-1.L", (1.0, 0.0, 0.0)),
    "right_wrist": ("wrist.R", "finger3-1.R", (-1.0, 0.0, 0.0)),
}

RestPose = Literal["tpose", "native"]


@contextlib.contextmanager
def _one_torch_thread():
    """One intra-op thread while anny builds (or reads) its cache. Its compact blendshapes come from
    parallel float reductions whose rounding followed the threads' scheduling: a cache built beside other
    work held other bytes than a quiet one, and every model trained on that body drifted from step to step
    after a few hundred steps. On one thread the cache is the same on any load (and equals a quiet build)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class AnnyBody(BodyModel):
    """Anny full-body model (13,718 vertices, 104 bones) with SMPL pose semantics; see the module docstring.

    Args:
        rest_pose: ``'tpose'`` (identity pose = SMPL-like T-pose) or ``'native'`` (anny's A-pose).
        gender: sets the gender entry of ``default_shape`` (male 0, neutral 0.5, female 1).
        dtype: floating dtype of buffers and outputs.
        device: where the buffers live.
    """

    name = "anny"

    def __init__(
        self,
        *,
        rest_pose: RestPose = "tpose",
        gender: Literal["neutral", "male", "female"] = "neutral",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if rest_pose not in ("tpose", "native"):
            raise ValueError(f"rest_pose: expected 'tpose' or 'native', got {rest_pose!r}")
        if gender not in ANNY_GENDER_VALUES:
            raise ValueError(f"gender: expected one of {sorted(ANNY_GENDER_VALUES)}, got {gender!r}")
        # Imported here: building anny is heavy and only this backend needs it.
        from anny.keypoints import KeypointsRegressor
        from anny.skinning.skinning import dense_bone_weights

        model = self._load_anny()
        self.rest_pose: RestPose = rest_pose
        self.shape_dim = len(ANNY_PHENOTYPE_NAMES)
        self._default_gender = ANNY_GENDER_VALUES[gender]
        self.bone_labels: tuple[str, ...] = tuple(model.bone_labels)
        self.bone_parents: tuple[int, ...] = tuple(int(p) for p in model.bone_parents)
        bone = self._check_rig()

        weights = dense_bone_weights(
            model.vertex_bone_weights, model.vertex_bone_indices, len(self.bone_labels)
        )
        keypoints = KeypointsRegressor.coco(model, labels=list(FACE_FOOT_KEYPOINT_NAMES))

        # Which SMPL joint drives each bone (0 = none: identity; the root is moved by the base class).
        driver = [0] * len(self.bone_labels)
        joint_from_bones = torch.zeros(NUM_BODY_JOINTS, len(self.bone_labels), dtype=torch.float64)
        for j, joint in enumerate(SMPL_JOINT_NAMES):
            labels = ANNY_BONES_FOR_SMPL[joint]
            for label in labels:
                driver[bone[label]] = j
                joint_from_bones[j, bone[label]] = 1.0 / len(labels)
        bone_part = self._bone_parts(driver)
        chain = self._reduced_chain(driver)
        # The joints are heads of mapped bones, and every mapped bone but the root is driven: all nodes.
        if not bool(
            (joint_from_bones.sum(1) - joint_from_bones[:, chain["bones"]].sum(1)).abs().max() < 1e-12
        ):
            raise RuntimeError("anny rig: an SMPL joint reads a bone outside the reduced chain")

        self.anny = model.to(dtype=dtype)
        segments = [_TPOSE_SEGMENTS.get(joint) for joint in SMPL_JOINT_NAMES]
        self._tpose_joints = [j for j, s in enumerate(segments) if s is not None]
        # Derived data, rebuilt at every construction: kept out of state_dict.
        buffers = {
            "faces": model.faces.to(torch.int64).clone(),
            "parts": bone_part[weights.argmax(dim=1)],
            "keypoint_weights": keypoints.regression_weights.to(dtype),
            "bone_driver": torch.tensor(driver, dtype=torch.int64),
            "joint_from_bones": joint_from_bones.to(dtype),
            "to_canonical": torch.tensor(ANNY_TO_CANONICAL, dtype=dtype),
            "smpl_parents": torch.tensor((0, *SMPL_PARENTS[1:]), dtype=torch.int64),
            "tpose_bones": torch.tensor([[bone[s[0]], bone[s[1]]] for s in segments if s is not None]),
            "tpose_targets": torch.tensor([s[2] for s in segments if s is not None], dtype=dtype),
            "node_bones": chain["bones"],
            "node_driver": torch.tensor(driver, dtype=torch.int64)[chain["bones"]],
            "node_weights": (model.dense_vertex_bone_weights.double() @ chain["of_bone"]).to(dtype),
            "joint_from_nodes": joint_from_bones[:, chain["bones"]].to(dtype),
        }
        for key, value in buffers.items():
            self.register_buffer(key, value, persistent=False)
        self._levels = [(start, end) for start, end, _ in chain["levels"]]
        for d, (_, _, local) in enumerate(chain["levels"]):
            self.register_buffer(f"_level_parents_{d}", local, persistent=False)
        if device is not None:
            self.to(device)

    @staticmethod
    def _load_anny():
        """The anny model (rig and topology "anny"), checked to expose :data:`ANNY_PHENOTYPE_NAMES`."""
        # lazy: anny builds its model data on first import; only the anny body needs it
        import anny

        # Every argument spelled out: they form anny's cache key, so all users share one cache entry.
        with _one_torch_thread():
            model = anny.Anny(
                rig="anny",
                topology="anny",
                local_changes="none",
                facial_actions="none",
                phenotypes="default",
                extrapolate_phenotypes=False,
                pose_parameterization="local-ref",
                skinning_method="lbs",
                phenotype_blendshapes="compact",
            )
        if tuple(model.phenotype_labels) != ANNY_PHENOTYPE_NAMES:
            raise RuntimeError(
                f"anny exposes phenotypes {model.phenotype_labels}, this backend expects "
                f"{ANNY_PHENOTYPE_NAMES}; check the installed anny version (0.6.2 expected)"
            )
        return model

    def _check_rig(self) -> dict[str, int]:
        """{bone label: index}, once the rig is checked to have the root first and every bone SMPL needs."""
        bone = {label: i for i, label in enumerate(self.bone_labels)}
        if self.bone_parents[0] >= 0 or bone.get("root") != 0:
            raise RuntimeError("anny rig: expected the root bone 'root' at index 0")
        for joint, labels in ANNY_BONES_FOR_SMPL.items():
            missing = [label for label in labels if label not in bone]
            if missing:
                raise RuntimeError(f"anny rig lacks bones {missing} needed for SMPL joint {joint!r}")
        return bone

    def _reduced_chain(self, driver: list[int]) -> dict:
        """The kinematic chain over the N bones that move on their own, the "nodes": the root and the driven
        bones. A bone no SMPL joint drives has the identity delta, so its skinning transform is its parent's
        (:meth:`_posed`).

        Returns ``bones`` (N,) the node bones ordered by depth (node n is ``bones[n]``), ``of_bone`` (K, N)
        float64, one-hot of each bone's node (its nearest node ancestor, itself included), and ``levels``:
        per depth d ≥ 1, (first node, end node, (n_d,) parent of each as a position within depth d − 1).
        """
        parents = self.bone_parents
        node_of = self._nearest_nodes(driver)
        depth, up = {0: 0}, {}
        for b in range(1, len(parents)):  # anny lists parents before children
            if node_of[b] == b:
                up[b] = node_of[parents[b]]
                depth[b] = depth[up[b]] + 1
        bones = sorted(depth, key=lambda b: (depth[b], b))
        pos = {b: i for i, b in enumerate(bones)}
        first = {d: min(pos[b] for b in bones if depth[b] == d) for d in set(depth.values())}
        of_bone = torch.zeros(len(parents), len(bones), dtype=torch.float64)
        for b in range(len(parents)):
            of_bone[b, pos[node_of[b]]] = 1.0
        levels = []
        for d in range(1, max(depth.values()) + 1):
            level = [b for b in bones if depth[b] == d]
            local = torch.tensor([pos[up[b]] - first[d - 1] for b in level])
            levels.append((first[d], first[d] + len(level), local))
        return {"bones": torch.tensor(bones), "of_bone": of_bone, "levels": levels}

    def _nearest_nodes(self, driver: list[int]) -> list[int]:
        """(K,) each anny bone's nearest ancestor, itself included, that is driven by an SMPL joint or is the
        root (bone 0)."""
        nodes = []
        for b in range(len(self.bone_labels)):
            a = b
            while a > 0 and driver[a] == 0:
                a = self.bone_parents[a]
            nodes.append(a)
        return nodes

    def _bone_parts(self, driver: list[int]) -> Tensor:
        """(K,) SMPL part of each anny bone: the driver of its nearest driven ancestor (itself included)."""
        # Reaching the root gives driver 0, the pelvis.
        return torch.tensor([driver[a] for a in self._nearest_nodes(driver)], dtype=torch.int64)

    # ---- shape ----------------------------------------------------------------------------------------

    def default_shape(self, batch_size: int) -> Tensor:
        """(B, 6) anny's neutral phenotype (0.5 everywhere), gender as chosen at construction."""
        shape = torch.full((batch_size, self.shape_dim), 0.5, dtype=self.dtype, device=self.device)
        shape[:, ANNY_PHENOTYPE_NAMES.index("gender")] = self._default_gender
        return shape

    def _blendshape_coefficients(self, shape: Tensor) -> Tensor:
        """(B, C) anny blendshape coefficients of phenotypes (B, 6)."""
        phenotypes = {name: shape[:, i] for i, name in enumerate(ANNY_PHENOTYPE_NAMES)}
        return self.anny.get_phenotype_blendshape_coefficients(**phenotypes)

    def _rest_heads(self, coefficients: Tensor) -> Tensor:
        """(B, K, 3) rest bone heads, canonical frame, metres."""
        # lazy: anny builds its model data on first import; only the anny body needs it
        from anny.skinning.skinning import apply_linear_blendshape

        heads = apply_linear_blendshape(
            self.anny.template_bone_heads, self.anny.bone_heads_blendshapes, coefficients
        )
        return heads @ self.to_canonical.T

    def _rest_pelvis(self, shape: Tensor) -> Tensor:
        return self._rest_heads(self._blendshape_coefficients(shape))[:, 0]

    def rest_model(self, shape: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Anny's own rest body (its A-pose, whatever ``rest_pose``), canonical frame, metres.

        Returns:
            vertices (B, V, 3) and bone heads (B, K, 3), K = ``len(self.bone_labels)``.
        """
        shape = self._check_shape(shape, batch_size=None)
        coefficients = self._blendshape_coefficients(shape)
        vertices = self.anny.get_rest_vertices(coefficients) @ self.to_canonical.T
        return vertices, self._rest_heads(coefficients)

    # ---- pose -----------------------------------------------------------------------------------------

    def _tpose_corrections(self, heads: Tensor) -> Tensor:
        """(B, 22, 3, 3) accumulated rest -> T-pose rotation E_j of every SMPL joint, canonical axes."""
        batch_size = heads.shape[0]
        eye = torch.eye(3, dtype=heads.dtype, device=heads.device).expand(batch_size, 3, 3)
        accumulated = [eye] * NUM_BODY_JOINTS
        if self.rest_pose == "native":
            return torch.stack(accumulated, dim=1)
        segment = heads[:, self.tpose_bones[:, 1]] - heads[:, self.tpose_bones[:, 0]]  # (B, S, 3)
        for j in range(1, NUM_BODY_JOINTS):  # SMPL order: parents come first
            parent = accumulated[SMPL_PARENTS[j]]
            if j not in self._tpose_joints:
                accumulated[j] = parent  # follows the corrections above it
                continue
            s = self._tpose_joints.index(j)
            # A_j = E_p c_j must send the segment to the target, so c_j swings it onto E_p^T target.
            target = parent.transpose(1, 2) @ self.tpose_targets[s]  # (B, 3)
            accumulated[j] = parent @ _swing(segment[:, s], target)
        return torch.stack(accumulated, dim=1)

    def _rest_vertices(self, coefficients: Tensor, vertex_ids: Tensor | None) -> tuple[Tensor, Tensor]:
        """Rest vertices (B, V', 3), canonical frame, and their skinning weights (V', K).

        ``vertex_ids`` None gives all V vertices; otherwise only the rows ``vertex_ids`` of the template,
        the blend shapes and the weights take part (anny's ``apply_linear_blendshape`` on the subset).
        """
        # lazy: anny builds its model data on first import; only the anny body needs it
        from anny.skinning.skinning import apply_linear_blendshape

        weights = self.anny.dense_vertex_bone_weights
        if vertex_ids is None:
            rest = self.anny.get_rest_vertices(coefficients)
        else:
            template = self.anny.template_vertices.index_select(0, vertex_ids)
            blendshapes = self.anny.blendshapes.index_select(1, vertex_ids)
            rest = apply_linear_blendshape(template, blendshapes, coefficients)
            weights = weights.index_select(0, vertex_ids)
        return rest @ self.to_canonical.T, weights

    def _forward_local(
        self, body_pose: Tensor, shape: Tensor, vertex_ids: Tensor | None, shape_index: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        # The shape part, once per row of ``shape``: blend-shape coefficients, the rest mesh, the rest
        # skeleton and its T-pose corrections. The joints come from the bone heads' own blend shapes,
        # never from the vertices: a vertex subset changes nothing but which vertices are skinned.
        coefficients = self._blendshape_coefficients(shape)
        rest_vertices, weights = self._rest_vertices(coefficients, vertex_ids)
        heads = self._rest_heads(coefficients)
        accumulated = self._tpose_corrections(heads)
        return self._posed(body_pose, rest_vertices, weights, heads, accumulated, shape_index)

    def _rest_data(self, shape: Tensor) -> dict[str, Tensor]:
        """The shape part of :meth:`_forward_local` for S shapes: the full rest mesh (S, V, 3), the rest bone
        heads (S, K, 3) and the T-pose corrections (S, 22, 3, 3)."""
        coefficients = self._blendshape_coefficients(shape)
        heads = self._rest_heads(coefficients)
        vertices, _ = self._rest_vertices(coefficients, None)
        return {"vertices": vertices, "heads": heads, "accumulated": self._tpose_corrections(heads)}

    def _forward_rest(self, body_pose, rest, vertex_ids, shape_index) -> tuple[Tensor, Tensor, Tensor]:
        vertices, weights = rest.data["vertices"], self.node_weights
        if vertex_ids is not None:  # rows of the full rest mesh: the subset path's blend, done once
            vertices, weights = vertices.index_select(1, vertex_ids), weights.index_select(0, vertex_ids)
        heads, accumulated = rest.data["heads"], rest.data["accumulated"]
        return self._posed_reduced(body_pose, vertices, weights, heads, accumulated, shape_index)

    def _joint_deltas(self, body_pose: Tensor, accumulated: Tensor) -> Tensor:
        """(B, 22, 3, 3) world-axes deltas ``D_j = E_pᵀ R_j E_j`` of the SMPL joints (E the T-pose corrections,
        identity if native); row 0 is identity: it drives the root and the undriven bones (the base class
        applies the global orientation)."""
        eye = torch.eye(3, dtype=self.dtype, device=self.device)
        parents = accumulated[:, self.smpl_parents[1:]]
        joint_deltas = parents.transpose(-1, -2) @ body_pose @ accumulated[:, 1:]  # (B, 21, 3, 3)
        return torch.cat([eye.expand(body_pose.shape[0], 1, 3, 3), joint_deltas], dim=1)

    def _posed(
        self,
        body_pose: Tensor,
        rest_vertices: Tensor,
        weights: Tensor,
        heads: Tensor,
        accumulated: Tensor,
        shape_index: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The pose part, as anny runs it: rest vertices (S, V', 3) with their skinning weights (V', K), heads
        (S, K, 3) and T-pose corrections (S, 22, 3, 3) of S shapes, row ``shape_index[b]`` (or b) for body b,
        posed by ``body_pose`` (B, 21, 3, 3) → vertices (B, V', 3), joints (B, 22, 3), rest pelvis (B, 3).

        anny's own ``forward_kinematic`` over all K bones and its dense skinning: the reference every pose
        goes through except the fixed-shape path (:meth:`_posed_reduced`)."""
        # lazy: anny builds its model data on first import; only the anny body needs it
        from anny.skinning.skinning import dense_linear_blend_skinning
        from anny.utils.kinematics import forward_kinematic

        batch_size = body_pose.shape[0]
        if shape_index is not None:
            rest_vertices, heads, accumulated = (x[shape_index] for x in (rest_vertices, heads, accumulated))
        eye = torch.eye(3, dtype=self.dtype, device=self.device)
        bone_deltas = self._joint_deltas(body_pose, accumulated)[:, self.bone_driver]  # (B, K, 3, 3)

        num_bones = len(self.bone_labels)
        rest_frames = torch.zeros(batch_size, num_bones, 4, 4, dtype=self.dtype, device=self.device)
        rest_frames[..., :3, :3] = eye
        rest_frames[..., :3, 3] = heads
        rest_frames[..., 3, 3] = 1.0
        deltas = torch.zeros_like(rest_frames)
        deltas[..., :3, :3] = bone_deltas
        deltas[:, 0, :3, 3] = heads[:, 0]  # keeps the root where it rests
        deltas[..., 3, 3] = 1.0
        chain = (self.anny.kinematic_chain_levels, self.anny.kinematic_chain_indices)
        transforms, posed_frames = forward_kinematic(chain, rest_frames, deltas, "local-ref", None)

        vertices = dense_linear_blend_skinning(rest_vertices, weights, transforms)
        joints = torch.einsum("jk,bkd->bjd", self.joint_from_bones, posed_frames[..., :3, 3])
        return vertices, joints, heads[:, 0]

    def _posed_reduced(
        self,
        body_pose: Tensor,
        rest_vertices: Tensor,
        weights: Tensor,
        heads: Tensor,
        accumulated: Tensor,
        shape_index: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_posed` over the N ≈ 30 nodes of :meth:`_reduced_chain`, with their skinning weights (V', N);
        the pose path of a :class:`hoi.body.base.RestState` (poses of fixed shapes, e.g. every step of a
        post-optimisation).

        Anny's ``local-ref`` chain on rest frames of identity orientation gives bone c the skinning transform
        ``x ↦ A_c x + τ_c`` with ``A_c = A_p D_c`` and ``τ_c = τ_p + A_p (h_c − D_c h_c)`` (p the parent, D_c the
        world-axes delta about the head h_c, root A = I, τ = 0), and the posed head ``A_c h_c + τ_c``. A bone with
        D = I therefore has its parent's transform, so the chain runs over the root and the bones SMPL joints
        drive instead of all 104 bones, and the skinning (:func:`_skin`) blends N transforms with the bone
        weights summed per node. The same result as :meth:`_posed` up to float rounding (tested), at about a
        third of its cost (forward + backward, post-optimisation's sizes).
        """
        batch_size = body_pose.shape[0]
        if shape_index is not None:
            rest_vertices, heads, accumulated = (x[shape_index] for x in (rest_vertices, heads, accumulated))
        eye = torch.eye(3, dtype=self.dtype, device=self.device).expand(batch_size, 1, 3, 3)
        D = self._joint_deltas(body_pose, accumulated)[:, self.node_driver]  # (B, N, 3, 3)
        h = heads[:, self.node_bones]  # (B, N, 3)
        lever = h - (D @ h[..., None])[..., 0]  # (I − D_c) h_c

        A, tau = [eye], [h.new_zeros(batch_size, 1, 3)]  # per depth, the root first
        for d, (start, end) in enumerate(self._levels):
            local = getattr(self, f"_level_parents_{d}")
            A_p, tau_p = A[-1][:, local], tau[-1][:, local]
            A.append(A_p @ D[:, start:end])
            tau.append(tau_p + (A_p @ lever[:, start:end, :, None])[..., 0])
        A, tau = torch.cat(A, dim=1), torch.cat(tau, dim=1)

        transforms = torch.cat([A, tau[..., None]], dim=-1)  # (B, N, 3, 4)
        vertices = _skin(rest_vertices, weights, transforms)
        posed_heads = (A @ h[..., None])[..., 0] + tau
        joints = torch.einsum("jn,bnd->bjd", self.joint_from_nodes, posed_heads)
        return vertices, joints, heads[:, 0]


def _skin(rest: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    """Linear blend skinning: rest vertices (B, V, 3), weights (V, N), transforms (B, N, 3, 4) → (B, V, 3).

    The sum of anny's ``dense_linear_blend_skinning``, ``Σ_n w_vn (A_n x_v + τ_n)``, laid out as
    (column k, batch, axis, vertex): one product gives every vertex's blended 3 × 4 matrix with each column
    contiguous over the vertices, and three multiply-adds apply it. anny's (B, V, 3, 4) broadcast product over
    the size-4 last axis costs about 3× as much, forward and backward, at the post-optimisation's sizes.
    """
    B, N = transforms.shape[:2]
    blend = (transforms.permute(3, 0, 2, 1).reshape(4 * B * 3, N) @ weights.T).view(4, B, 3, -1)
    x = rest.permute(2, 0, 1)[:, :, None]  # (3, B, 1, V)
    out = torch.addcmul(blend[3], blend[0], x[0])
    out = torch.addcmul(out, blend[1], x[1])
    return torch.addcmul(out, blend[2], x[2]).transpose(1, 2)


def _swing(a: Tensor, b: Tensor) -> Tensor:
    """(B, 3, 3) smallest rotation taking direction a (B, 3) to direction b (B, 3).

    Closed form ``I + [v]x + [v]x^2 / (1 + c)`` with v = a x b, c = a . b for unit a, b: smooth (also at
    a = b, where an axis-angle form has an undefined axis), singular only for opposite directions.
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    v = torch.linalg.cross(a, b)
    c = (a * b).sum(-1)
    zero = torch.zeros_like(c)
    k = torch.stack(
        [
            torch.stack([zero, -v[:, 2], v[:, 1]], dim=-1),
            torch.stack([v[:, 2], zero, -v[:, 0]], dim=-1),
            torch.stack([-v[:, 1], v[:, 0], zero], dim=-1),
        ],
        dim=-2,
    )
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    return eye + k + (k @ k) / (1.0 + c)[:, None, None]
