"""The embedded HOI generator: plausible anny + default-template interactions, from a seed.

Stages per instance (each draw uses one ``np.random.Generator`` seeded from (global seed, index)):

1. **Interaction**: an interaction type compatible with the object category (:data:`INTERACTIONS`), drawn
   at random or, with ``balanced``, by index (every pair once in any :attr:`SyntheticGenerator.pairs`
   consecutive ids).
2. **Body**: the type's key pose (standing, sitting, crouching, reaching …) plus Gaussian joint
   perturbations, and an adult phenotype (age, weight, height, sex, muscle).
3. **Fit**: where the pose must match the object (a grip's width, a table's or a seat's height, clearing the
   leg), one pose parameter is solved by bisection; hands resting on a top are then levelled.
4. **Contact**: the object is placed in closed form so that the contact parts touch its surface (a pushed
   box, a table or a chair's rail also turns to face the hands).
5. **Gates**: contact distance of every contact part < ``contact_tol`` (2 cm), interpenetration depth
   < ``penetration_tol``, and support (a grounded object and the feet on the floor, both feet where the
   key pose plants them; a held object not below the feet). A failed draw is rejected and re-drawn from the same generator, so the result still
   depends only on (seed, index).

Frames: the pose is built in the pelvis frame (identity global orientation, pelvis at the origin,
y up, facing +z). The instance's world frame is y up with the floor at ``y = 0``; ``R_hoi`` is a random
yaw. Joint rotations are written as axis-angle vectors in canonical axes (x = body left, y = up, z = front).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from hoi.body.anny_body import ANNY_PHENOTYPE_NAMES
from hoi.body.base import BodyModel
from hoi.body.skeleton import SMPL_JOINT_NAMES
from hoi.config import Interval, NonNegativeFloat, NonNegativeInt, PositiveInt, names_from
from hoi.instance import HOIInstance, sample_seed
from hoi.objects import DEFAULT_OBJECTS, ObjectTemplate
from hoi.rotations import axis_angle_to_matrix
from hoi.templates import TemplateLibrary

__all__ = [
    "GRIP_RULES",
    "INTERACTIONS",
    "GateError",
    "GripRule",
    "Interaction",
    "SyntheticConfig",
    "SyntheticGenerator",
    "feet_planted",
]

J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}
HALF_PI = np.pi / 2

Grip = Literal["two_hand", "hang_below", "seat", "hands_on_top", "push", "feet_on", "kick"]


@dataclass(frozen=True)
class Interaction:
    """One interaction type.

    ``pose``: joint name → axis-angle (canonical axes); ``variants`` add key-pose offsets to it. ``fit``: joint name → axis-angle per unit of the
    fitted parameter φ ∈ ``fit_range``; the pose is ``pose + φ·fit``. ``contacts``: SMPL part names whose
    vertices must touch the object (``a+b``: either part may). ``grounded``: the object stands on the floor with the person (both
    must rest on it); otherwise it is held and may only not sink below the feet.
    """

    name: str
    objects: tuple[str, ...]
    grip: Grip
    contacts: tuple[str, ...]
    pose: dict[str, tuple[float, float, float]]
    fit: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    fit_range: tuple[float, float] = (0.0, 1.0)
    base_yaw_deg: float = 0.0  # object yaw in the pelvis frame (90: a suitcase's narrow side to the leg)
    yaw_jitter_deg: float = 10.0
    grounded: bool = False
    seated: bool = False  # the feet need not reach the floor
    # Key poses: (name, joint offsets added to ``pose``); one is drawn per instance.
    variants: tuple[tuple[str, dict[str, tuple[float, float, float]]], ...] = (("base", {}),)


_ARMS_FORWARD = {"left_shoulder": (0.0, -1.2, -0.25), "right_shoulder": (0.0, 1.2, 0.25)}
_ARMS_DOWN = {"left_shoulder": (0.0, 0.0, -1.25), "right_shoulder": (0.0, 0.0, 1.25)}
_SIT = {
    "left_hip": (-HALF_PI, 0.0, 0.05),
    "right_hip": (-HALF_PI, 0.0, -0.05),
    "left_knee": (HALF_PI, 0, 0),
    "right_knee": (HALF_PI, 0, 0),
}
_CROUCH = {
    "left_hip": (-1.3, 0.0, 0.1),
    "right_hip": (-1.3, 0.0, -0.1),
    "left_knee": (1.7, 0, 0),
    "right_knee": (1.7, 0, 0),
    "left_ankle": (-0.35, 0, 0),
    "right_ankle": (-0.35, 0, 0),
    "spine1": (0.35, 0, 0),
    "spine2": (0.15, 0, 0),
}

# Key-pose offsets (added to an interaction's pose): stances, crouches, gaze.
_STEP = {"left_hip": (-0.35, 0, 0), "right_hip": (0.25, 0, 0), "left_knee": (0.2, 0, 0)}  # left foot forward
_WIDE = {"left_hip": (0, 0, 0.2), "right_hip": (0, 0, -0.2)}  # feet apart
_HALF_CROUCH = {
    "left_hip": (-0.55, 0, 0),
    "right_hip": (-0.55, 0, 0),
    "left_knee": (0.9, 0, 0),
    "right_knee": (0.9, 0, 0),
    "left_ankle": (-0.3, 0, 0),
    "right_ankle": (-0.3, 0, 0),
    "spine1": (0.2, 0, 0),
}
_LOOK_DOWN = {"neck": (0.3, 0, 0), "head": (0.15, 0, 0)}
_FEET_FORWARD = {"left_knee": (-0.35, 0, 0), "right_knee": (-0.35, 0, 0)}  # seated, shins forward
_LUNGE = {"left_hip": (-0.45, 0, 0), "right_hip": (0.45, 0, 0), "left_knee": (0.3, 0, 0)}  # right leg back
_STANDING = (("standing", {}), ("step", _STEP), ("wide", _WIDE), ("looking_down", _LOOK_DOWN))


def _add(*rotvecs: dict) -> dict[str, np.ndarray]:
    """Joint-wise sum of axis-angle dicts (a joint absent from a dict adds nothing)."""
    out: dict[str, np.ndarray] = {}
    for d in rotvecs:
        for k, v in d.items():
            out[k] = out.get(k, np.zeros(3)) + np.asarray(v, dtype=np.float64)
    return out


# Legs bend, lowering the hands, per unit of the push and lean fits.
_KNEE_BEND = {
    "left_hip": (-1.0, 0, 0),
    "right_hip": (-1.0, 0, 0),
    "left_knee": (1.4, 0, 0),
    "right_knee": (1.4, 0, 0),
    "left_ankle": (-0.5, 0, 0),
    "right_ankle": (-0.5, 0, 0),
}

INTERACTIONS: tuple[Interaction, ...] = (
    Interaction(
        "hold_front",
        ("boxsmall", "boxmedium", "basketball", "backpack"),
        "two_hand",
        ("left_wrist", "right_wrist"),
        pose={**_ARMS_FORWARD, "left_elbow": (0.0, -0.2, 0.0), "right_elbow": (0.0, 0.2, 0.0)},
        fit={"left_elbow": (0.0, -1.0, 0.0), "right_elbow": (0.0, 1.0, 0.0)},
        fit_range=(-0.2, 1.4),  # from straight elbows to hands nearly together
        variants=(*_STANDING, ("half_crouch", _add(_HALF_CROUCH, _LOOK_DOWN))),
    ),
    Interaction(
        "lift_overhead",
        ("boxsmall", "basketball"),
        "two_hand",
        ("left_wrist", "right_wrist"),
        pose={"left_shoulder": (0.0, -0.3, 1.35), "right_shoulder": (0.0, 0.3, -1.35)},
        fit={"left_elbow": (0.0, 0.0, 1.0), "right_elbow": (0.0, 0.0, -1.0)},
        fit_range=(0.0, 1.5),
        variants=(("standing", {}), ("step", _STEP), ("wide", _WIDE)),
    ),
    Interaction(
        "carry_side",
        ("suitcase", "boxsmall"),
        "hang_below",
        ("right_wrist",),
        base_yaw_deg=90.0,
        pose={**_ARMS_DOWN, "right_shoulder": (0.0, 0.0, 1.35), "right_elbow": (0.0, 0.0, 0.05)},
        # The arm abducts just enough for the object to clear the leg.
        fit={"right_shoulder": (0.0, 0.0, -1.0)},
        fit_range=(0.0, 0.6),
        variants=(("standing", {}), ("walking", _STEP), ("looking_down", _LOOK_DOWN)),
    ),
    Interaction(
        "sit",
        ("stool", "chair"),
        "seat",
        ("pelvis", "left_hip", "right_hip"),
        pose={**_SIT, **_ARMS_DOWN, "left_elbow": (0, -0.6, 0), "right_elbow": (0, 0.6, 0)},
        # Knees rise (thighs up, more flexion) until the feet are no lower than the seat's legs.
        fit={
            "left_hip": (0.3, 0, 0),
            "right_hip": (0.3, 0, 0),
            "left_knee": (-0.4, 0, 0),
            "right_knee": (-0.4, 0, 0),
        },
        fit_range=(-1.2, 0.0),
        grounded=True,
        seated=True,
        variants=(
            ("upright", {}),
            ("feet_forward", _FEET_FORWARD),
            ("leaning_forward", {"spine1": (0.25, 0, 0), "spine2": (0.1, 0, 0)}),
            ("looking_down", _LOOK_DOWN),
        ),
    ),
    Interaction(
        "lean_on",
        ("tablesmall", "chair"),  # the chair's backrest faces the person: hands on its top rail
        "hands_on_top",
        ("left_wrist", "right_wrist"),
        pose={
            "spine1": (0.1, 0, 0),
            "left_shoulder": (0.0, -1.5, -0.35),
            "right_shoulder": (0.0, 1.5, 0.35),
        },
        # Knees and spine bend until the palms are at the object's height.
        fit={**_KNEE_BEND, "spine1": (0.3, 0, 0), "spine2": (0.15, 0, 0)},
        fit_range=(0.0, 1.5),
        grounded=True,
        variants=(
            ("standing", {}),
            ("right_leg_back", {"right_hip": (0.35, 0, 0)}),
            ("looking_down", _LOOK_DOWN),
        ),
    ),
    Interaction(
        "push",
        ("boxlarge",),
        "push",
        ("left_wrist", "right_wrist"),
        pose={**_CROUCH, "left_shoulder": (0.0, -1.3, -0.5), "right_shoulder": (0.0, 1.3, 0.5)},
        fit=_KNEE_BEND,
        fit_range=(-0.6, 1.2),
        grounded=True,
        variants=(("crouching", {}), ("lunge", _LUNGE)),
    ),
    Interaction(
        "push",
        ("trashbin",),
        "push",
        ("right_wrist",),
        pose={
            **_CROUCH,
            "left_shoulder": (0.0, 0.0, -1.25),
            "right_shoulder": (0.0, 1.35, 0.35),
            "right_elbow": (0.0, 0.25, 0.0),
        },
        fit=_KNEE_BEND,
        fit_range=(-0.6, 1.2),
        grounded=True,
        variants=(("crouching", {}), ("lunge", _LUNGE)),
    ),
    Interaction(
        "type_on",
        ("keyboard",),
        "hands_on_top",
        ("left_wrist", "right_wrist"),
        pose={
            **_SIT,
            "left_shoulder": (0.0, -1.2, -0.7),
            "right_shoulder": (0.0, 1.2, 0.7),
            "left_elbow": (0.0, -0.9, 0.0),
            "right_elbow": (0.0, 0.9, 0.0),
        },
        seated=True,  # on a chair that is not part of the instance, as in BEHAVE's keyboard frames
        variants=(("upright", {}), ("looking_down", _LOOK_DOWN), ("feet_forward", _FEET_FORWARD)),
    ),
    Interaction(
        "step_on",
        ("yogamat",),
        "feet_on",
        ("left_ankle+left_foot", "right_ankle+right_foot"),  # heel or toes: whichever is down
        pose={**_ARMS_DOWN},
        grounded=True,
        variants=(("standing", {}), ("squat", _HALF_CROUCH), ("looking_down", _LOOK_DOWN)),
    ),
    Interaction(
        "kick",
        ("basketball",),
        "kick",
        ("right_foot",),
        pose={**_ARMS_DOWN, "right_hip": (-0.45, 0, 0), "right_knee": (0.25, 0, 0), "left_hip": (0.15, 0, 0)},
        grounded=True,
        variants=(
            ("swing", {}),
            ("high", {"right_hip": (-0.3, 0, 0), "right_knee": (0.15, 0, 0)}),
            ("low", {"right_hip": (0.2, 0, 0)}),
        ),
    ),
)


@dataclass(frozen=True)
class SyntheticConfig:
    """Generator settings. Tolerances in metres, perturbations in radians."""

    objects: Annotated[tuple[str, ...], names_from(DEFAULT_OBJECTS)] = tuple(
        sorted({o for i in INTERACTIONS for o in i.objects})
    )
    interactions: Annotated[tuple[str, ...], names_from(i.name for i in INTERACTIONS)] = tuple(
        i.name for i in INTERACTIONS
    )
    pose_noise: NonNegativeFloat = 0.08
    contact_tol: NonNegativeFloat = 0.02
    penetration_tol: NonNegativeFloat = 0.03
    floor_tol: NonNegativeFloat = 0.03  # grounded objects and feet: height above the floor
    dangle_tol: NonNegativeFloat = 0.12  # sitting: the feet may hang this far above the floor
    # Each instance draws its (interaction, object) pair at random; balanced: instance i takes pair number
    # i mod P of the P enumerated pairs (INTERACTIONS order, then the interaction's objects), so any P
    # consecutive ids cover every pair once. A small test set drawn at random can hold one interaction three
    # times as often as training does (the demo's 12 test instances once had 4 of 12 lift_overhead).
    balanced: bool = False
    max_draws: PositiveInt = 20
    bisection_steps: NonNegativeInt = 10
    # anny: 0.667 young adult … 1.0 old
    age_range: Annotated[tuple[float, float], Interval(0, 1)] = (0.6, 1.0)
    weight_range: Annotated[tuple[float, float], Interval(0, 1)] = (0.25, 0.75)
    height_range: Annotated[tuple[float, float], Interval(0, 1)] = (0.2, 0.8)
    muscle_range: Annotated[tuple[float, float], Interval(0, 1)] = (0.3, 0.7)


_LEFT_FOOT, _RIGHT_FOOT = ("left_ankle", "left_foot"), ("right_ankle", "right_foot")
_ONE_FOOT_UP = frozenset({"step", "walking"})  # key poses with a foot off the floor by design


def feet_planted(inter: Interaction, variant: str) -> bool:
    """Whether both feet stand on the floor (not sitting, kicking or mid-step)."""
    return not inter.seated and inter.grip != "kick" and variant not in _ONE_FOOT_UP


def _raise_left_arm(psi: float) -> dict[str, np.ndarray]:
    # About the body's front axis: raises the left arm and lowers the right.
    return {"left_shoulder": np.array([0.0, 0.0, psi]), "right_shoulder": np.array([0.0, 0.0, psi])}


def _raise_left_foot(psi: float) -> dict[str, np.ndarray]:
    # Flexes one hip and its knee by the same angle: the shin keeps its tilt, so the foot rises without
    # the toes dipping first (monotonic, which the bisection needs).
    bend = np.array([1.0, 0.0, 0.0])
    side = "left" if psi > 0 else "right"
    return {f"{side}_knee": abs(psi) * bend, f"{side}_hip": -abs(psi) * bend}


_ARMS = tuple(f"{side}_{j}" for side in ("left", "right") for j in ("shoulder", "elbow", "wrist"))
_ARM_CHAIN = frozenset(
    f"{side}_{j}" for side in ("left", "right") for j in ("collar", "shoulder", "elbow", "wrist")
) | {"spine1", "spine2", "spine3"}


class GateError(RuntimeError):
    """No draw passed the quality gates."""


def _yaw(angle: float) -> np.ndarray:
    """(3, 3) rotation about the vertical y axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _yaw_across(points: np.ndarray) -> np.ndarray:
    """(3, 3) yaw turning the x axis along the horizontal line through two (2, 3) points, z forward."""
    u = points[1] - points[0]
    n = np.array([u[2], 0.0, -u[0]])
    n = n if n[2] >= 0 else -n
    return _yaw(float(np.arctan2(n[0], n[2])))


def _pose_matrices(rotvecs: dict[str, np.ndarray], dtype) -> torch.Tensor:
    aa = torch.zeros(22, 3, dtype=torch.float64)
    for name, v in rotvecs.items():
        aa[J[name]] = torch.as_tensor(v, dtype=torch.float64)
    return axis_angle_to_matrix(aa).to(dtype)


class SyntheticGenerator:
    """Draws :class:`HOIInstance` objects; ``generate(index)`` depends only on (seed, index)."""

    def __init__(self, body: BodyModel, cfg: SyntheticConfig = SyntheticConfig(), *, seed: int = 0):
        unknown = sorted(set(cfg.objects) - set(DEFAULT_OBJECTS))
        if unknown:
            raise KeyError(f"unknown object(s) {unknown}; procedural objects are {sorted(DEFAULT_OBJECTS)}")
        self.body = body
        self.cfg = cfg
        self.seed = seed
        self.templates = TemplateLibrary.procedural(cfg.objects)  # names resolve in hoi.templates only
        self._samples: dict[str, np.ndarray] = {}
        self._pairs = [
            (i, o) for i in INTERACTIONS if i.name in cfg.interactions for o in i.objects if o in cfg.objects
        ]
        if not self._pairs:
            raise ValueError(f"no interaction in {cfg.interactions} supports any object in {cfg.objects}")
        self._parts = body.parts.cpu().numpy()

    @property
    def pairs(self) -> list[tuple[str, str]]:
        """The (interaction, object) pairs this generator draws from, in the order ``balanced`` cycles."""
        return [(i.name, o) for i, o in self._pairs]

    def template(self, name: str) -> ObjectTemplate:
        return self.templates.get(name)

    def _surface_samples(self, obj: ObjectTemplate) -> np.ndarray:
        """(4000, 3) fixed surface samples of a template, for nearest-point prefiltering."""
        if obj.name not in self._samples:
            self._samples[obj.name] = trimesh.sample.sample_surface(obj.mesh, 4000, seed=0)[0]
        return self._samples[obj.name]

    # --- body ------------------------------------------------------------------------------------------

    def _sample_shape(self, rng: np.random.Generator) -> np.ndarray:
        shape = self.body.default_shape(1)[0].double().numpy().copy()
        if self.body.name == "anny":
            c = self.cfg
            values = {
                "gender": rng.uniform(0.0, 1.0),
                "age": rng.uniform(*c.age_range),
                "weight": rng.uniform(*c.weight_range),
                "height": rng.uniform(*c.height_range),
                "muscle": rng.uniform(*c.muscle_range),
                "proportions": rng.uniform(0.0, 0.4),
            }
            for name, v in values.items():
                shape[ANNY_PHENOTYPE_NAMES.index(name)] = v
        else:
            shape[:10] = rng.normal(scale=0.8, size=10)
        return shape

    def _root_body(
        self, rotvecs: dict[str, np.ndarray], shape: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
        """Vertices (V, 3) and joints (22, 3) in the pelvis frame, and the (22, 3, 3) pose."""
        pose = _pose_matrices(rotvecs, self.body.dtype)
        pose[0] = torch.eye(3, dtype=pose.dtype)
        with torch.no_grad():
            out = self.body(pose[None], torch.as_tensor(shape, dtype=self.body.dtype)[None])
        pelvis = out.joints[0, 0]
        return (out.vertices[0] - pelvis).double().numpy(), pose

    def _part_vertices(self, vertices: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        return vertices[np.isin(self._parts, [J[n] for n in names])]

    def _off_parts(self, vertices: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        return vertices[~np.isin(self._parts, [J[n] for n in names])]

    # --- placement (closed form, pelvis frame) -------------------------------------------------------------

    def _place(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """Object rotation and translation ``(R', t)`` so that ``R' q + t`` touches the contact parts.

        Pelvis frame; ``R`` is the object's rotation before placement. Only the push and hands-on-top
        grips change the rotation (the pushed face, the top rail, turn to the hands). Dispatches on
        :data:`GRIP_RULES`.
        """
        return _grip_rule(inter).place(self, inter, verts, R, obj)

    def _hands(self, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._part_vertices(verts, ("left_wrist",)), self._part_vertices(verts, ("right_wrist",))

    def _place_two_hand(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """Centred between the palms, then moved forward off the chest."""
        ov = obj.vertices @ R.T
        lo, hi = ov.min(axis=0), ov.max(axis=0)
        lh, rh = self._hands(verts)
        mid = np.array(
            [
                (lh[:, 0].min() + rh[:, 0].max()) / 2,
                (lh[:, 1].mean() + rh[:, 1].mean()) / 2,
                (lh[:, 2].mean() + rh[:, 2].mean()) / 2,
            ]
        )
        t = mid - (lo + hi) / 2
        # Clear the torso: move the object forward past the body (arms aside) in its x-y span, as far
        # as the hands still overlap its sides by 2 cm.
        rest = self._off_parts(verts, _ARMS)
        t_lo, t_hi = lo + t, hi + t
        inside = np.all((rest[:, :2] > t_lo[:2]) & (rest[:, :2] < t_hi[:2]), axis=1)
        if inside.any():
            need = rest[inside, 2].max() + 0.005 - t_lo[2]
            room = min(lh[:, 2].max(), rh[:, 2].max()) - 0.02 - t_lo[2]
            t[2] += max(0.0, min(need, room))
        return R, t

    def _place_hang_below(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """Hanging from the right hand: its top at the hand's lowest point, centred under it."""
        ov = obj.vertices @ R.T
        lo, hi = ov.min(axis=0), ov.max(axis=0)
        rh = self._part_vertices(verts, ("right_wrist",))
        return R, np.array(
            [
                rh[:, 0].mean() - (lo[0] + hi[0]) / 2,
                rh[:, 1].min() - hi[1],
                rh[:, 2].mean() - (lo[2] + hi[2]) / 2,
            ]
        )

    def _place_seat(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sitting surface under the buttocks, at their height."""
        ov = obj.vertices @ R.T
        lo, hi = ov.min(axis=0), ov.max(axis=0)
        seat = self._part_vertices(verts, ("pelvis", "left_hip", "right_hip"))
        low = seat[seat[:, 1] < seat[:, 1].min() + 0.03]
        xz = low[:, [0, 2]].mean(axis=0) - 0.5 * (lo + hi)[[0, 2]]  # seat centre under the buttocks
        # Height of the sitting surface there (the chair's backrest is higher and elsewhere).
        surf = self._surface_samples(obj) @ R.T
        below = np.linalg.norm(surf[:, [0, 2]] + xz - low[:, [0, 2]].mean(axis=0), axis=1) < 0.08
        return R, np.array([xz[0], seat[:, 1].min() - surf[below, 1].max(), xz[1]])

    def _place_hands_on_top(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each hand rests on its lowest centimetre; the object's x axis runs through both (so a chair's
        narrow top rail lies under both hands)."""
        lh, rh = self._hands(verts)
        low = [h[h[:, 1] < h[:, 1].min() + 0.01].mean(axis=0) for h in (lh, rh)]
        R = _yaw_across(np.stack(low))
        ov = obj.vertices @ R.T
        hi = ov.max(axis=0)
        top = ov[ov[:, 1] > hi[1] - 0.01]
        xz = 0.5 * (low[0] + low[1])[[0, 2]] - top[:, [0, 2]].mean(axis=0)
        palms = 0.5 * (lh[:, 1].min() + rh[:, 1].min())  # split any height difference between hands
        return R, np.array([xz[0], palms - hi[1], xz[1]])

    def _place_feet_on(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """Under the feet: its top at the soles, centred under both feet."""
        ov = obj.vertices @ R.T
        lo, hi = ov.min(axis=0), ov.max(axis=0)
        feet = self._part_vertices(verts, ("left_foot", "right_foot", "left_ankle", "right_ankle"))
        c = feet[:, [0, 2]].mean(axis=0)
        return R, np.array(
            [c[0] - (lo[0] + hi[0]) / 2, verts[:, 1].min() - hi[1], c[1] - (lo[2] + hi[2]) / 2]
        )

    def _place_kick(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """A ball on the floor in front of the right foot's toe, touching it."""
        ov = obj.vertices @ R.T
        lo, hi = ov.min(axis=0), ov.max(axis=0)
        foot = self._part_vertices(verts, ("right_foot",))
        tip = foot[foot[:, 2].argmax()]
        radius = (hi[1] - lo[1]) / 2
        centre = np.array([tip[0], verts[:, 1].min() + radius, tip[2] + radius])
        # Slide back along z until the nearest foot vertex is exactly on the sphere.
        for _ in range(4):
            gap = np.linalg.norm(foot - centre, axis=1).min() - radius
            centre[2] -= gap
        return R, centre - (lo + hi) / 2

    def _place_push(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> tuple[np.ndarray, np.ndarray]:
        """The object on the floor, its near face touching the front of every contact hand."""
        hands = [self._part_vertices(verts, (p,)) for p in inter.contacts]
        n = R @ np.array([0.0, 0.0, 1.0])  # push direction (horizontal)
        if len(hands) == 2:  # turn the face parallel to the line through both palms
            for _ in range(2):
                R = _yaw_across(np.stack([h[np.argmax(h @ n)] for h in hands]))
                n = R @ np.array([0.0, 0.0, 1.0])
        tips = np.stack([h[np.argmax(h @ n)] for h in hands])
        side = np.array([n[2], 0.0, -n[0]])
        surf = self._surface_samples(obj) @ R.T
        ty = verts[:, 1].min() - (obj.vertices @ R.T)[:, 1].min()
        # The object's surface at the hands' height, around its lateral centre (a tapered bin's
        # radius depends on the height).
        band = surf[np.abs(surf[:, 1] + ty - tips[:, 1].mean()) < 0.02]
        band = band if len(band) else surf
        centre = 0.5 * ((band @ side).min() + (band @ side).max())
        near = band[np.abs(band @ side - centre) < 0.03]
        near = near if len(near) else band
        t = n * ((tips @ n).max() - (near @ n).min()) + side * ((tips @ side).mean() - centre)
        return R, t + np.array([0.0, ty, 0.0])

    def _fit_residual(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, obj: ObjectTemplate
    ) -> float:
        """Signed mismatch whose root makes the pose fit the object (decreasing in φ); 0 for a grip with
        nothing to fit. Dispatches on :data:`GRIP_RULES`."""
        residual = _grip_rule(inter).residual
        return 0.0 if residual is None else float(residual(self, inter, verts, R, obj))

    def _contact_hands(self, inter: Interaction, verts: np.ndarray) -> list[np.ndarray]:
        return [self._part_vertices(verts, (p,)) for p in inter.contacts if p.endswith("wrist")]

    def _residual_two_hand(self, inter, verts, R, obj) -> float:
        """The gap between the palms minus the object's width."""
        ov = obj.vertices @ R.T
        lh, rh = self._contact_hands(inter, verts)
        return float((lh[:, 0].min() - rh[:, 0].max()) - (ov[:, 0].max() - ov[:, 0].min()))

    def _residual_push(self, inter, verts, R, obj) -> float:
        """Hands at 85 % of the object's height above the floor."""
        ov = obj.vertices @ R.T
        hands_y = np.concatenate(self._contact_hands(inter, verts))[:, 1].mean()
        return float(hands_y - verts[:, 1].min() - 0.85 * (ov[:, 1].max() - ov[:, 1].min()))

    def _residual_hands_on_top(self, inter, verts, R, obj) -> float:
        """Palms at the object's height above the floor."""
        ov = obj.vertices @ R.T
        palms = np.mean([h[:, 1].min() for h in self._contact_hands(inter, verts)])
        return float(palms - verts[:, 1].min() - (ov[:, 1].max() - ov[:, 1].min()))

    def _residual_seat(self, inter, verts, R, obj) -> float:
        """The feet no lower than the seat's legs."""
        R2, t = self._place_seat(inter, verts, R, obj)
        return float(verts[:, 1].min() - ((obj.vertices @ R2.T)[:, 1].min() + t[1]))

    def _residual_hang_below(self, inter, verts, R, obj) -> float:
        """> 0 while the object overlaps the body away from the arm."""
        R2, t = self._place_hang_below(inter, verts, R, obj)
        ov2 = obj.vertices @ R2.T + t
        rest = self._off_parts(verts, ("right_shoulder", "right_elbow", "right_wrist"))
        inside = np.all((rest > ov2.min(axis=0) + 0.005) & (rest < ov2.max(axis=0) - 0.005), axis=1)
        return float(inside.sum()) - 0.5

    # --- gates ---------------------------------------------------------------------------------------

    def _gates(
        self, inter: Interaction, verts: np.ndarray, R: np.ndarray, t: np.ndarray, obj: ObjectTemplate
    ) -> dict:
        mesh = trimesh.Trimesh(obj.vertices @ R.T + t, obj.faces, process=False)
        samples = cKDTree(self._surface_samples(obj) @ R.T + t)
        contact = {}
        for part in inter.contacts:
            pts = self._part_vertices(verts, tuple(part.split("+")))
            # Exact distances only for the vertices nearest to a dense surface sample (a prefilter).
            approx, _ = samples.query(pts, k=1)
            near = pts[np.argsort(approx)[:32]]
            contact[part] = float(np.abs(trimesh.proximity.closest_point(mesh, near)[1]).min())
        lo, hi = mesh.bounds
        near = verts[np.all((verts > lo - 1e-3) & (verts < hi + 1e-3), axis=1)]
        depth = float(trimesh.proximity.signed_distance(mesh, near).max()) if len(near) else 0.0
        return {
            "contact_m": contact,
            "penetration_m": max(depth, 0.0),
            # Object bottom minus the person's lowest point: whichever is higher floats above the floor.
            "floor_gap_m": float(lo[1] - verts[:, 1].min()),
            "feet_gap_m": float(
                abs(
                    self._part_vertices(verts, _LEFT_FOOT)[:, 1].min()
                    - self._part_vertices(verts, _RIGHT_FOOT)[:, 1].min()
                )
            ),
        }

    def _passes(self, inter: Interaction, variant: str, report: dict) -> bool:
        c = self.cfg
        if max(report["contact_m"].values()) >= c.contact_tol or report["penetration_m"] >= c.penetration_tol:
            return False
        if feet_planted(inter, variant) and report["feet_gap_m"] >= c.floor_tol:
            return False
        gap = report["floor_gap_m"]
        if not inter.grounded:  # a held object may not reach below the feet (it would lift the person)
            return gap > -c.floor_tol
        feet_tol = c.dangle_tol if inter.seated else c.floor_tol
        return -feet_tol < gap < c.floor_tol

    # --- one instance --------------------------------------------------------------------------------

    def generate(self, index: int) -> tuple[HOIInstance, dict]:
        """The instance of this index, and its gate report. Raises GateError after ``max_draws`` rejects."""
        seed = sample_seed(self.seed, index)
        rng = np.random.default_rng(seed)
        pair = self._pairs[index % len(self._pairs)] if self.cfg.balanced else None
        for draw in range(self.cfg.max_draws):
            inst, report = self._draw(rng, f"{index:06d}", seed, pair)
            report["draw"] = draw
            if inst is not None:
                return inst, report
        raise GateError(f"instance {index}: no draw passed the gates in {self.cfg.max_draws} tries")

    def _draw(
        self, rng: np.random.Generator, instance_id: str, seed: int, pair: tuple | None = None
    ) -> tuple[HOIInstance | None, dict]:
        cfg = self.cfg
        inter, obj_name = pair if pair is not None else self._pairs[rng.integers(len(self._pairs))]
        variant, offsets = inter.variants[rng.integers(len(inter.variants))]
        obj = self.template(obj_name)
        shape = self._sample_shape(rng)
        # Arms that must meet the object get less noise: the contact is placed, not searched for.
        hands = any(p.endswith("wrist") for p in inter.contacts)
        noise = {
            n: rng.normal(scale=cfg.pose_noise * (0.2 if hands and n in _ARM_CHAIN else 1.0), size=3)
            for n in SMPL_JOINT_NAMES[1:]
        }
        yaw = np.deg2rad(inter.base_yaw_deg + rng.uniform(-inter.yaw_jitter_deg, inter.yaw_jitter_deg))
        R = _yaw(yaw)
        feet: dict = {}  # levelling of the feet, solved below

        def rotvecs(phi: float) -> dict[str, np.ndarray]:
            fitted = {n: phi * np.asarray(v) for n, v in inter.fit.items()}
            return _add(noise, inter.pose, offsets, feet, fitted)

        # The fit to the object and the levelling of both feet on the floor depend on each other (a knee
        # bend lowers uneven legs unevenly): alternate them; two rounds settle to well under a centimetre.
        phi = 0.0
        for _round in range(2 if inter.fit else 1):
            if feet_planted(inter, variant):
                level = self._level(rotvecs(phi), shape, _raise_left_foot, _LEFT_FOOT, _RIGHT_FOOT, limit=0.8)
                feet = _add(feet, level)
            if inter.fit:
                residual = lambda p: self._fit_residual(inter, self._root_body(rotvecs(p), shape)[0], R, obj)  # noqa: E731
                phi = self._bisect(residual, *inter.fit_range)
        pose_vecs = rotvecs(phi)
        if inter.grip == "hands_on_top":  # both palms on the top
            palms = self._level(
                pose_vecs, shape, _raise_left_arm, ("left_wrist",), ("right_wrist",), limit=0.3
            )
            pose_vecs = _add(pose_vecs, palms)
        verts, pose = self._root_body(pose_vecs, shape)
        R, t = self._place(inter, verts, R, obj)
        report = self._gates(inter, verts, R, t, obj)
        report.update(interaction=inter.name, variant=variant, object=obj_name, fit=float(phi))
        if not self._passes(inter, variant, report):
            return None, report
        # World frame: a random yaw about the pelvis, the floor at y = 0.
        pose = pose.double().numpy()
        pose[0] = _yaw(rng.uniform(0, 2 * np.pi))
        floor = min(verts[:, 1].min(), (obj.vertices @ R.T + t)[:, 1].min())
        inst = HOIInstance(
            instance_id=instance_id,
            body_model=self.body.name,
            shape=shape,
            pose=pose,
            t_hoi=np.array([0.0, -floor, 0.0]),
            object_name=obj_name,
            R_rel=R,
            t_rel=t,
            interaction=inter.name,
            source="synthetic",
            seed=seed,
        )
        return inst, report

    def _level(
        self,
        rotvecs: dict[str, np.ndarray],
        shape: np.ndarray,
        offsets: Callable[[float], dict[str, np.ndarray]],
        left: tuple[str, ...],
        right: tuple[str, ...],
        limit: float,
    ) -> dict[str, np.ndarray]:
        """``offsets(ψ)``, ψ ∈ [−limit, limit], solved so that the lowest points of the ``left`` and ``right``
        parts of the pose plus those offsets are level (``offsets`` must raise the left side relative to the
        right as ψ grows)."""

        def tilt(psi: float) -> float:  # right minus left: decreasing in ψ
            v = self._root_body(_add(rotvecs, offsets(psi)), shape)[0]
            return float(self._part_vertices(v, right)[:, 1].min() - self._part_vertices(v, left)[:, 1].min())

        return offsets(self._bisect(tilt, -limit, limit))

    def _bisect(self, g: Callable[[float], float], lo: float, hi: float) -> float:
        g_lo, g_hi = g(lo), g(hi)
        if g_lo * g_hi > 0:  # no root in range: take the closer end (the lower on a tie)
            return lo if abs(g_lo) <= abs(g_hi) else hi
        for _ in range(self.cfg.bisection_steps):
            mid = 0.5 * (lo + hi)
            g_mid = g(mid)
            if g_mid * g_lo > 0:
                lo, g_lo = mid, g_mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


# --- grips: one row per grip ---------------------------------------------------------------------------

_Placement = Callable[
    [SyntheticGenerator, Interaction, np.ndarray, np.ndarray, ObjectTemplate], tuple[np.ndarray, np.ndarray]
]
_Residual = Callable[[SyntheticGenerator, Interaction, np.ndarray, np.ndarray, ObjectTemplate], float]


@dataclass(frozen=True)
class GripRule:
    """How one grip places the object (closed form) and what its pose fit solves for.

    ``place(gen, inter, verts, R, obj) -> (R', t)`` in the pelvis frame; ``residual(...)`` is the signed
    mismatch whose root the fitted pose parameter is bisected to, decreasing in φ; None when the grip fits
    nothing (the interaction's ``fit`` is empty).
    """

    place: _Placement
    residual: _Residual | None = None


G = SyntheticGenerator
GRIP_RULES: dict[str, GripRule] = {
    "two_hand": GripRule(G._place_two_hand, G._residual_two_hand),
    "hang_below": GripRule(G._place_hang_below, G._residual_hang_below),
    "seat": GripRule(G._place_seat, G._residual_seat),
    "hands_on_top": GripRule(G._place_hands_on_top, G._residual_hands_on_top),
    "push": GripRule(G._place_push, G._residual_push),
    "feet_on": GripRule(G._place_feet_on),
    "kick": GripRule(G._place_kick),
}
del G


def _grip_rule(inter: Interaction) -> GripRule:
    rule = GRIP_RULES.get(inter.grip)
    if rule is None:
        raise ValueError(
            f"interaction {inter.name!r}: unknown grip {inter.grip!r}; known: {sorted(GRIP_RULES)}"
        )
    return rule
