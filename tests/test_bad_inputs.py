"""A catalogue of bad inputs: each gets a one-line error naming the file or key, and leaves nothing.

Every case builds its bad input in a fresh folder, snapshots the whole tree, runs, and checks:
* the exit status (2, for a task) or the exception type (for a library call);
* that the message is one line and names the file or the key at fault;
* that nothing was created, changed or deleted anywhere in the tree (outside ``--out`` and inside it).

Tasks are called in-process (``tasks.render(c, ...)`` raises ``invoke.Exit``); a handful of real
``invoke`` subprocesses prove the exit status, the single stderr line and the ``--debug`` traceback. The
training-run cases drive the trainer with a linear model (the run folder's rules are the trainer's): there,
"nothing changed" is the point, since a refused resume must leave the run folder byte for byte.
``SCORE`` at the end prints "N of M bad inputs answered with a one-line error and nothing left".
"""

from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import signal
import struct
import subprocess
import sys
import tarfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from dataset_fixtures import write_behave_fixture, write_intercap_fixture, write_ply
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import invoke  # noqa: E402

import tasks  # noqa: E402
from hoi.config import ConfigError  # noqa: E402
from hoi.datasets.behave import BehaveDataset  # noqa: E402
from hoi.datasets.epropnp import read_epropnp  # noqa: E402
from hoi.datasets.intercap import InterCapDataset  # noqa: E402
from hoi.datasets.masks import read_image, read_mask  # noqa: E402
from hoi.datasets.openpose import read_openpose  # noqa: E402
from hoi.io import UnsafePickleError, safe_load_pickle  # noqa: E402
from hoi.io.bounds import FileLimitError  # noqa: E402
from hoi.latent import LatentSpace  # noqa: E402
from hoi.objects import load_object_mesh  # noqa: E402
from render.appearance import BackgroundFolder  # noqa: E402
from render.webdataset_io import WDS_FORMAT, read_shard  # noqa: E402
from train.data.shards import member_bytes, resolve_shards  # noqa: E402
from train.data.shards import read_image as read_shard_image  # noqa: E402
from train.eval.observations import Observations, real_observations  # noqa: E402
from train.fit.checkpoints import load_checkpoint, save_checkpoint  # noqa: E402
from train.fit.run_dir import RunDir  # noqa: E402
from train.fit.trainer import Trainer, TrainerConfig  # noqa: E402

TINY = ["instances=1", "views=1", "resolution=[32,24]", "contact_sheet=false"]
TASK = "task"  # expected outcome of a task call: invoke.Exit with code 2


# --- the case table ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """``make(work)`` builds the bad input under ``work`` and returns ``(call, names)``: the call that must
    fail, and the text (file or key) its message must contain. ``error``: TASK or an exception type."""

    make: Callable[..., tuple[Callable[[], object], str]]
    error: object = TASK
    needs: str | None = None  # a module fixture make() takes as its second argument (left untouched too)


def _task(fn, **flags):
    return lambda: fn(invoke.Context(), **flags)


def render_flags(names: str, **flags) -> Case:
    def make(work: Path):
        return _task(tasks.render, out=str(work / "out"), **{k: str(v) for k, v in flags.items()}), names

    return Case(make)


def render_set(names: str, *sets: str, **flags) -> Case:
    def make(work: Path):
        return _task(tasks.render, out=str(work / "out"), set_=list(sets), **flags), names

    return Case(make)


def render_yaml(content: bytes | str | None, names: str, *, make_dir: bool = False) -> Case:
    def make(work: Path):
        path = work / "bad.yaml"
        if make_dir:
            path.mkdir()
        elif content is not None:
            path.write_bytes(content.encode() if isinstance(content, str) else content)
        return _task(tasks.render, out=str(work / "out"), config=str(path)), str(path)

    return Case(make)


# Meshes -------------------------------------------------------------------------------------------------

_PLY_HEAD = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
)


def mesh(name: str, content: bytes | str | None, error=ValueError) -> Case:
    def make(work: Path):
        path = work / name
        if content is not None:
            path.write_bytes(content.encode() if isinstance(content, str) else content)
        return (lambda: load_object_mesh(path)), str(path)

    return Case(make, error)


def _binary_ply_truncated(work: Path) -> bytes:
    path = work / "full.ply"
    write_ply(path, np.eye(3), np.array([[0, 1, 2]]))
    data = path.read_bytes()
    path.unlink()
    return data[:-7]


# Pickles ------------------------------------------------------------------------------------------------


class _Reduce:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _shared_nest(levels: int) -> bytes:
    x: list = []
    for _ in range(levels):
        x = [x, x]
    return pickle.dumps({"pose": x, "betas": [0.0] * 10, "trans": [0.0] * 3})


def _object_state_bomb() -> bytes:
    data = pickle.dumps(np.array([1, None, "x"], dtype=object), protocol=2)
    i = data.index(b"K\x03\x85")  # the shape tuple (3,) → (10**10,)
    return data[:i] + b"\x8a\x05" + (10**10).to_bytes(5, "little") + b"\x85" + data[i + 3 :]


def _pickle_bytes(kind: str, work: Path) -> bytes:
    marker = str(work.parent / "pwned")
    payloads = {
        "os_system": lambda: pickle.dumps(_Reduce(os.system, f"touch {marker}")),
        "eval": lambda: pickle.dumps(_Reduce(eval, f"open({marker!r}, 'w')")),
        "subprocess": lambda: pickle.dumps(_Reduce(subprocess.call, ["touch", marker])),
        "torch_global": lambda: b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n)R.",
        "persistent_id": lambda: b"\x80\x02X\x01\x00\x00\x00aQ.",
        "ndarray_bomb": lambda: pickle.dumps(_Reduce(np.ndarray, (10**10,))),
        "ndarray_2d_bomb": lambda: pickle.dumps(_Reduce(np.ndarray, (10**5, 10**5))),
        "object_state_bomb": _object_state_bomb,
        "shared_nest": lambda: _shared_nest(30),
        "deep_list": lambda: b"\x80\x02" + b"]" * 100_000 + b"a" * 99_999 + b".",
        "deep_key": lambda: b"\x80\x02}K\x00" + b"\x85" * 100_000 + b"K\x01s.",
        "self_list": lambda: b"\x80\x02]q\x00h\x00a.",  # a list that contains itself
        "zlib_codec": lambda: b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x04\x00\x00\x00zlib\x86R.",
        "reconstruct_other": lambda: (
            b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncollections\nOrderedDict\nK\x00\x85C\x01b\x87R."
        ),
        "truncated": lambda: pickle.dumps({"pose": np.zeros(156)})[:-20],
        "empty": lambda: b"",
        "text": lambda: b"this is not a pickle\n",
    }
    return payloads[kind]()


def pkl(kind: str, error=ValueError) -> Case:
    def make(work: Path):
        path = work / f"{kind}.pkl"
        path.write_bytes(_pickle_bytes(kind, work))
        return (lambda: safe_load_pickle(path)), str(path)

    return Case(make, error)


def _missing_pickle(work: Path):
    path = work / "absent.pkl"
    return (lambda: safe_load_pickle(path)), str(path)


# OpenPose ---------------------------------------------------------------------------------------------


def openpose(content: bytes | str, *, big: int = 0) -> Case:
    def make(work: Path):
        path = work / "k1.color.json"
        with path.open("wb") as f:
            f.write(content.encode() if isinstance(content, str) else content)
            if big:
                f.write(b" " * big)
        return (lambda: read_openpose(path)), str(path)

    return Case(make, ValueError)


def _kp(values) -> str:
    return json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": values}]})


# BEHAVE / InterCap / EPro-PnP --------------------------------------------------------------------------

SEQ, FRAME = "Date03_Sub03_chairwood_sit", "t0003.000"


def behave_fit(content: bytes | Callable[[Path], bytes], error=ValueError) -> Case:
    def make(work: Path):
        root = work / "behave"
        path = root / "sequences" / SEQ / FRAME / "person" / "fit02" / "person_fit.pkl"
        path.parent.mkdir(parents=True)
        path.write_bytes(content(work) if callable(content) else content)
        return (lambda: BehaveDataset(root).read_smplh_fit(SEQ, FRAME)), str(path)

    return Case(make, error)


def behave_root(kind: str, error=FileNotFoundError) -> Case:
    def make(work: Path):
        root = work / "behave"
        if kind == "file":
            root.write_text("not a folder")
        elif kind == "no_sequences":
            root.mkdir()
        elif kind.startswith("split:"):
            (root / "sequences").mkdir(parents=True)
            (root / "split.json").write_text(kind.removeprefix("split:"))
            return (lambda: BehaveDataset(root).split()), str(root / "split.json")
        return (lambda: BehaveDataset(root).sequences()), str(root)

    return Case(make, error)


def _npz_claiming(shape) -> bytes:
    import io
    import zipfile

    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": shape})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("frame_times.npy", head.getvalue() + b"\0" * 16)
    return buf.getvalue()


def behave_npz(content: bytes, error=ValueError) -> Case:
    def make(work: Path):
        from hoi.datasets.behave import read_30fps_params

        root = work / "behave"
        path = root / "behave-30fps-params-v1" / SEQ / "smpl_fit_all.npz"
        path.parent.mkdir(parents=True)
        path.write_bytes(content)
        (path.parent / "object_fit_all.npz").write_bytes(content)
        return (lambda: read_30fps_params(root, SEQ)), str(path)

    return Case(make, error)


def intercap_res(content: bytes | Callable[[Path], bytes], error=ValueError) -> Case:
    def make(work: Path):
        root = work / "intercap"
        path = root / "Res" / "01" / "01" / "Seg_0" / "res_1.pkl"
        path.parent.mkdir(parents=True)
        path.write_bytes(content(work) if callable(content) else content)
        return (lambda: InterCapDataset(root).read_smplx_fits("01_01_0")), str(path)

    return Case(make, error)


def epropnp(content: bytes | Callable[[Path], bytes], error=ValueError) -> Case:
    def make(work: Path):
        path = work / "k1.obj_coor.pkl"
        path.write_bytes(content(work) if callable(content) else content)
        return (lambda: read_epropnp(path)), str(path)

    return Case(make, error)


# Suite datasets: manifests, instance.json, latent ---------------------------------------------------------


def _instance_json(key: str = "inst0") -> dict:
    pose = np.broadcast_to(np.eye(3), (22, 3, 3)).tolist()
    instance = {
        "instance_id": key,
        "body_model": "anny",
        "shape": [0.5] * 6,
        "pose": pose,
        "t_hoi": [0.0, 0.9, 0.0],
        "object_name": "boxmedium",
        "R_rel": np.eye(3).tolist(),
        "t_rel": [0.0, 0.0, 0.4],
    }
    return {"format_version": 2, "instance": instance, "gates": {}, "views": ["k00"]}


def write_dataset(root: Path, lines: list[str], *, records: dict[str, object] | None = None) -> Path:
    """A suite dataset by hand: ``manifest.jsonl`` from ``lines``, and ``<key>/instance.json`` per record
    (a dict is written as JSON, a str or bytes verbatim)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "manifest.jsonl").write_text("".join(line + "\n" for line in lines))
    for key, rec in (records if records is not None else {"inst0": _instance_json()}).items():
        (root / key).mkdir(parents=True, exist_ok=True)
        body = json.dumps(rec) if isinstance(rec, dict) else rec
        (root / key / "instance.json").write_bytes(body.encode() if isinstance(body, str) else body)
    return root


def manifest(lines: list[str], names: str = "manifest.jsonl", *, records=None, read: str = "ids") -> Case:
    """A dataset read through ``invoke latent`` (in-process): the manifest/instance error must surface."""

    def make(work: Path):
        ds = write_dataset(work / "ds", lines, records=records)
        return _task(tasks.latent, dataset=str(ds), out=str(work / "latent.safetensors")), names

    return Case(make)


def _line(key) -> str:
    return json.dumps({"instance_id": key, "views": 1})


def latent_flags(names: str, **flags) -> Case:
    def make(work: Path):
        kw = dict(flags)
        if "dataset" not in kw:
            kw.setdefault("dataset", str(write_dataset(work / "ds", [_line("inst0")])))
        for k, v in list(kw.items()):
            if isinstance(v, str) and "{work}" in v:
                kw[k] = v.format(work=work)
        if kw.get("out") == "{dir}":
            (work / "outdir").mkdir()
            kw["out"] = str(work / "outdir")
        return _task(tasks.latent, **kw), names

    return Case(make)


def latent_file(content: bytes | Callable[[Path], bytes]) -> Case:
    def make(work: Path):
        path = work / "space.safetensors"
        if content is not None:
            path.write_bytes(content(work) if callable(content) else content)
        return (lambda: LatentSpace.load(path)), str(path)

    return Case(make, ValueError)


def _safetensors(header: dict, tensors: dict[str, np.ndarray] | None = None) -> bytes:
    from safetensors.numpy import save

    return save(tensors or {"mean": np.zeros(3)}, metadata=header)


# Output / root clashes ---------------------------------------------------------------------------------


def clash(kind: str) -> Case:
    def make(work: Path):
        ds = write_dataset(work / "ds", [_line("inst0")])
        (work / "sentinel").mkdir()
        (work / "sentinel" / "keep.txt").write_text("keep")
        flags = {"source": "dataset", "root": str(ds), **TINY_FLAGS}
        out = {
            "equal": ds,
            "inside": ds / "sub",
            "parent": work,
            "file": work / "sentinel" / "keep.txt",
            "dot": Path("."),
        }.get(kind)
        if kind == "root_missing":
            flags["root"], out = str(work / "absent"), work / "out"
        if kind == "no_root":
            flags.pop("root")
            out = work / "out"
        return _task(tasks.render, out=str(out), **flags), "out" if kind not in (
            "root_missing",
            "no_root",
        ) else "root"

    return Case(make)


TINY_FLAGS = {"instances": "1", "views": "1", "resolution": "32,24", "contact_sheet": "false"}


def traversal(key: str, *, in_instance: bool = False) -> Case:
    """A crafted dataset whose id escapes ``--out``: a sentinel folder beside ``--out`` must survive."""

    def make(work: Path):
        rec = _instance_json("inst0" if not in_instance else key)
        folder = "inst0"
        ds = write_dataset(work / "ds", [_line("inst0" if in_instance else key)], records={folder: rec})
        (work / "victim").mkdir()
        (work / "victim" / "keep.txt").write_text("keep")
        flags = {"source": "dataset", "root": str(ds), "layout": "both", **TINY_FLAGS}
        return _task(tasks.render, out=str(work / "victim" / "out"), **flags), "instance_id"

    return Case(make)


# Resume with other settings (a tiny real render, copied per case) -----------------------------------------


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    out = tmp_path_factory.mktemp("rendered") / "run"
    render_dataset(load_config(RenderConfig, None, [f"out={out}", *TINY]), progress=False)
    return out


RESUME = "resume"  # marker: the case needs the rendered fixture copied to work/run


def resume(names: str, *sets: str, corrupt: str | None = None, **flags) -> Case:
    def make(work: Path):
        run = work / "run"
        if corrupt:
            (run / corrupt).write_text("{not json")
        return _task(tasks.render, out=str(run), set_=list(sets), **{**TINY_FLAGS, **flags}), names

    return Case(make, RESUME)


# Training runs: a linear model the trainer drives (the run folder's rules are the trainer's, not StackFLOW's) --


class _Linear(nn.Module):
    """``width`` outputs of a linear map pulled to 0; ``nan``: the first step's loss is NaN (a start that
    fails before its first checkpoint)."""

    def __init__(self, width: int = 2, nan: bool = False):
        super().__init__()
        self.lin, self.nan = nn.Linear(3, width), nan

    def training_losses(self, batch, *, epoch: int, generator) -> dict:
        total = (self.lin(batch["x"]) ** 2).mean()
        return {"total": total * float("nan") if self.nan else total}


def _trainer(run: Path, *, width: int = 2, nan: bool = False, epochs: int = 1, mix=None) -> Trainer:
    torch.manual_seed(0)
    data = [{"x": torch.randn(3)} for _ in range(8)]
    cfg = TrainerConfig(batch_size=4, max_epochs=epochs, drop_lr_at=None, val_every=0, progress=False)
    return Trainer(_Linear(width, nan), cfg, data, run_dir=run, mix=mix, argv=["train", "--out", str(run)])


def _failed_start(run: Path, **kw) -> Path:
    """The folder a fresh start leaves when its first step fails: metadata and a log, no checkpoint."""
    with pytest.raises(FloatingPointError, match="no checkpoint was written"):
        _trainer(run, nan=True, **kw).fit()
    return run


def _no_optimizer(run: Path) -> None:
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    del state["optimizer"]
    save_checkpoint(run / "checkpoints" / "last.pt", state)


def train_resume(damage: Callable[[Path], object] | None = None, *, width: int = 2) -> Case:
    """A finished tiny run, perhaps damaged, then a refused ``fit(resume=True)`` with other settings (two
    epochs, so config.yaml would change): the whole folder must be left as it was."""

    def make(work: Path):
        run = work / "run"
        _trainer(run).fit()
        if damage is not None:
            damage(run)
        return (lambda: _trainer(run, width=width, epochs=2).fit(resume=True)), str(
            run / "checkpoints" / "last.pt"
        )

    return Case(make, ValueError)


def train_task_resume(folder: str) -> Case:
    """``invoke train --resume`` on a folder that holds no run: nothing to resume, naming last.pt."""

    def make(work: Path):
        run = _failed_start(work / "run") if folder == "failed" else work / folder
        return _task(tasks.train, out=str(run), resume=True), str(run / "checkpoints" / "last.pt")

    return Case(make)


# Containment: keypoints and convert never write outside their output or read outside their input ---------


def keypoints(pattern: str, names: str, *, out_link: bool = False) -> Case:
    """``invoke keypoints`` on ``work/photos`` (one real photo, ``sub/a.jpg``) beside a photo it must not
    match (``work/secret.jpg``); ``out_link``: ``--out`` holds ``sub`` as a symlink to ``work/victim``."""

    def make(work: Path):
        photos, out = work / "photos", work / "kp"
        (photos / "sub").mkdir(parents=True)
        cv2.imwrite(str(photos / "sub" / "a.jpg"), np.zeros((16, 16, 3), np.uint8))
        cv2.imwrite(str(work / "secret.jpg"), np.zeros((16, 16, 3), np.uint8))
        if out_link:
            (work / "victim").mkdir()
            out.mkdir()
            (out / "sub").symlink_to(work / "victim")
        named = names.format(work=work)
        flags = {"images": str(photos), "out": str(out), "pattern": pattern.format(work=work)}
        return _task(tasks.keypoints, **flags), named

    return Case(make)


def convert_link(where: str) -> Case:
    """``invoke convert`` of a folder dataset holding a symlink to ``work/secret.txt`` (outside it) at
    ``where`` (relative to the dataset; ``inst0`` links the whole instance folder): refused, nothing
    copied and no output folder."""

    def make(work: Path):
        (work / "secret.txt").write_text("not part of the dataset")
        ds = write_dataset(work / "ds", [_line("inst0")])
        target = work / "secret.txt"
        if where == "inst0":
            (work / "elsewhere").mkdir()
            shutil.move(ds / "inst0", work / "elsewhere" / "inst0")
            target = work / "elsewhere" / "inst0"
        (ds / where).parent.mkdir(parents=True, exist_ok=True)
        (ds / where).unlink(missing_ok=True)
        (ds / where).symlink_to(target)
        return _task(tasks.convert, src=str(ds), out=str(work / "conv")), str(ds / where)

    return Case(make)


# Size bounds: k, tar members, brace patterns, image headers ----------------------------------------------


def _png_declaring(width: int, height: int) -> bytes:
    """A well-formed PNG of under 100 bytes whose IHDR declares width × height RGB (its data: 64 zeros)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _jpeg_declaring(width: int, height: int) -> bytes:
    """A 16 × 16 JPEG whose frame header (SOF0) is patched to declare width × height."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


BIG_PNG = _png_declaring(20_000, 20_000)  # 400 M pixels: 1.1 GiB as 8-bit RGB


def image(reader: Callable[[Path], object], content: bytes = BIG_PNG, name: str = "big.png") -> Case:
    def make(work: Path):
        path = work / name
        path.write_bytes(content)
        return (lambda: reader(path)), str(path)

    return Case(make, FileLimitError)


def _tar_declaring(path: Path, member: str, size: int, data: bytes | None = None) -> Path:
    """A tar whose member ``member`` declares ``size`` bytes; only the header is written unless ``data``."""
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        info = tarfile.TarInfo(member)
        info.size = size
        tar.addfile(info, None if data is None else io.BytesIO(data))
    return path


HUGE = 1 << 40  # a member header declaring 1 TiB


def shard_member(read: str) -> Case:
    """A shard whose ``inst0_k00.color.jpg`` header declares 1 TiB, read by ``read``: refused before reading."""

    def make(work: Path):
        shard = _tar_declaring(work / "shard-000000.tar", "inst0_k00.color.jpg", HUGE)
        if read == "read_shard":
            return (lambda: read_shard(shard)), str(shard)
        if read == "member_bytes":
            return (lambda: member_bytes(shard / "inst0_k00.color.jpg")), str(shard)
        index = {"format": WDS_FORMAT, "format_version": 1, "shards": [{"name": shard.name, "keys": []}]}
        (work / "index.json").write_text(json.dumps(index))
        return _task(tasks.convert, src=str(work), out=str(work.parent / "conv")), str(shard)

    return Case(make, FileLimitError if read != "convert" else TASK)


def _shard_png(work: Path):
    """The huge PNG as a shard member, read as training reads a view's colour image."""
    shard = _tar_declaring(work / "shard-000000.tar", "inst0_k00.color.png", len(BIG_PNG), BIG_PNG)
    member = shard / "inst0_k00.color.png"
    return (lambda: read_shard_image(member, cv2.IMREAD_COLOR)), str(member)


# Evaluation, reconstruction and training surfaces: a tiny trained-looking run (a checkpoint as the trainer
# writes it, its data and latent space), shared by the cases that need one ---------------------------------


@pytest.fixture(scope="module")
def evalrun(tmp_path_factory) -> dict:
    from eval_fixtures import make_tiny_setup, save_run_checkpoint, tiny_run_config

    from hoi.config import save_config

    root = tmp_path_factory.mktemp("evalrun")
    setup = make_tiny_setup(root)
    cfg = tiny_run_config(setup)
    ckpt = save_run_checkpoint(root / "run" / "checkpoints" / "last.pt", setup["model"], cfg)
    save_config(cfg, root / "run" / "config.yaml")
    image = sorted(setup["data"].glob("*/k00_color.*"))[0]
    return {"root": root, "data": setup["data"], "latent": setup["latent"], "checkpoint": ckpt,
            "image": image, "object": setup["model"].object_names[0], "cfg": cfg, "model": setup["model"]}  # fmt: skip


def evaluate_case(names: str, task=None, *, data=None, **flags) -> Case:
    """``invoke evaluate`` (or ``task``: ``tasks.ablate``) on the shared run, ``--out`` inside ``work``;
    ``data``: a function of (work, run) giving ``--data`` (default the run's test set)."""

    def make(work: Path, run: dict):
        spec = data(work, run) if data is not None else f"suite:{run['data']}"
        named = names.format(work=work, data=run["data"], ckpt=run["checkpoint"])
        flags_ = {k: v.format(work=work, ckpt=run["checkpoint"]) if isinstance(v, str) else v
                  for k, v in flags.items()}  # fmt: skip
        kw = {"checkpoint": str(run["checkpoint"]), "data": spec, "out": str(work / "ev"), **flags_}
        return _task(task or tasks.evaluate, **kw), named

    return Case(make, needs="evalrun")


def _some_keypoints(work: Path, run: dict) -> str:
    """A copy of the test set in which the first view has its OpenPose file and the others have none."""
    from train.eval.keypoints import write_openpose_json

    data = work / "test"
    shutil.copytree(run["data"], data)
    first = sorted(data.glob("*/k00_color.*"))[0]
    write_openpose_json(first.parent / "k00_keypoints.json", np.tile([[50.0, 40.0, 1.0]], (25, 1)))
    return f"suite:{data}"


def _intercap(work: Path, split: dict | None = None) -> Path:
    """An InterCap root in the release's layout (no StackFLOW file), with ``split`` as its intercap_split.json."""
    root = write_intercap_fixture(work / "I")
    if split is not None:
        (root / "intercap_split.json").write_text(json.dumps(split))
    return root


EXT_SEQ = "Date03_Sub03_chairwood_sit"


def _keyframes(*entries: str) -> bytes:
    """A keyframe pickle listing ``entries`` as its test split."""
    return pickle.dumps({"train": [], "test": list(entries)})


def _behave_ext(
    work: Path, keyframes: bytes | None = b"", *, derived: bool = True, full: bool = True
) -> Path:
    """A BEHAVE-Ext root: the whole fixture (``full``; without StackFLOW's files unless ``derived``), or only its
    two top folders; with ``keyframes`` as its keyframe pickle (None: none; empty: the fixture's)."""
    from dataset_fixtures import write_behave_ext_fixture

    root = work / "E"
    if full:
        write_behave_ext_fixture(root)
    else:
        for name in ("raw_images", "behave-30fps-params-v1"):
            (root / name).mkdir(parents=True)
    if not derived:
        for name in ("person_mask", "object_coor_maps_extend", "openpose_extend", "epro_pnp_extend"):
            shutil.rmtree(root / name)
    path = root / "behave-split-30fps-keyframes.pkl"
    if keyframes is None:
        path.unlink(missing_ok=True)
    elif keyframes:
        path.write_bytes(keyframes)
    return root


def import_case(names: str, *, data=None, out: str = "x.pt", checkpoint: bytes | None = None) -> Case:
    """``import-official`` with ``data(work)`` (default a BEHAVE root) and, when given, a checkpoint file of
    ``checkpoint``'s bytes (else none at all)."""

    def make(work: Path):
        if checkpoint is not None:
            (work / "latest_checkpoint.pth").write_bytes(checkpoint)
        spec = data(work) if data is not None else f"behave:{write_behave_fixture(work / 'B')}"
        call = _task(tasks.import_official_task, checkpoint=str(work / "latest_checkpoint.pth"),
                     pca=str(work / "p.pkl"), data=spec, out=str(work / "out" / out))  # fmt: skip
        return call, names

    return Case(make)


def reconstruct_case(names: str, *, image=None, **flags) -> Case:
    """``invoke reconstruct`` of the run's first test image (or ``image(work)``'s) with ``flags``."""

    def make(work: Path, run: dict):
        photo = image(work) if image is not None else run["image"]
        kw = {"checkpoint": str(run["checkpoint"]), "image": str(photo), "object_": run["object"],
              "out": str(work / "rec"), "recipe": "none", **flags}  # fmt: skip
        kw = {k: v.format(work=work) if isinstance(v, str) else v for k, v in kw.items()}
        return _task(tasks.reconstruct, **kw), names.format(work=work, image=photo)

    return Case(make, needs="evalrun")


def _photo(work: Path, width: int, height: int) -> Path:
    path = work / f"photo_{width}x{height}.png"
    cv2.imwrite(str(path), np.full((height, width, 3), 128, np.uint8))
    return path


def _mask_16bit(work: Path) -> Path:
    path = work / "person.png"
    mask = np.zeros((144, 192), np.uint16)
    mask[40:100, 60:120] = 1  # a 0/1 label mask: OpenCV's 8-bit reading would make it empty
    cv2.imwrite(str(path), mask)
    return path


def train_case(names: str, *sets: str, data=None) -> Case:
    """``invoke train`` on the run's data and latent space with ``--set`` items, into ``work/train``."""

    def make(work: Path, run: dict):
        spec = data(run) if data is not None else [f"suite:{run['data']}"]
        kw = {"data": spec, "out": str(work / "train"),
              "set_": [f"latent={run['latent']}", "trainer.batch_size=2", *sets]}  # fmt: skip
        return _task(tasks.train, **kw), names

    return Case(make, needs="evalrun")


def _resume_with(*sets: str):
    """A run folder in ``work`` whose last.pt holds the run config (as the trainer writes it), then
    ``invoke train --resume`` with ``sets`` that change the run's settings."""
    from dataclasses import replace

    from eval_fixtures import save_run_checkpoint

    from hoi.config import save_config

    def make(work: Path, run: dict):
        folder = work / "train"
        cfg = replace(
            run["cfg"], out=folder, data=replace(run["cfg"].data, augmented=(f"suite:{run['data']}",))
        )
        save_run_checkpoint(folder / "checkpoints" / "last.pt", run["model"], cfg)
        save_config(cfg, folder / "config.yaml")
        return _task(
            tasks.train, out=str(folder), resume=True, set_=list(sets)
        ), "--resume: data.crop.size (64 → 128) differs from"

    return Case(make, needs="evalrun")


def _mismatched_checkpoint(work: Path, run: dict):
    """The run's weights under a stored run config whose head is twice as wide: the model it builds does
    not fit them, and the message lists the keys briefly."""
    state = torch.load(run["checkpoint"], weights_only=True)
    stored = json.loads(state["run_config"])
    stored["model"]["head_hidden"] *= 2
    state["run_config"] = json.dumps(stored)
    path = work / "wide.pt"
    save_checkpoint(path, state)
    return _task(tasks.evaluate, checkpoint=str(path), data=f"suite:{run['data']}", out=str(work / "ev")), (
        f"{path}: the model does not fit its weights: "
    )


def _cuda_device() -> str:
    return "cuda:99" if torch.cuda.is_available() else "cuda"


BRACE = "shard-{0..2000000}.tar"


# --- the catalogue ------------------------------------------------------------------------------------------

CASES: dict[str, Case] = {
    # flags and ranges
    "flag-instances-0": render_flags("instances", instances=0),
    "flag-instances-neg": render_flags("instances", instances=-1),
    "flag-instances-float": render_flags("instances", instances=1.5),
    "flag-instances-text": render_flags("instances", instances="many"),
    "flag-views-0": render_flags("views", views=0),
    "flag-views-101": render_flags("views", views=101),
    "flag-workers-0": render_flags("workers", workers=0),
    "flag-workers-neg": render_flags("workers", workers=-1),
    "flag-seed-neg": render_flags("seed", seed=-1),
    "flag-seed-2^32": render_flags("seed", seed=2**32),
    "flag-resolution-huge": render_flags("resolution", resolution="100000,100000"),
    "flag-resolution-tiny": render_flags("resolution", resolution="8,8"),
    "flag-resolution-one": render_flags("resolution", resolution="64"),
    "flag-resolution-three": render_flags("resolution", resolution="64,48,3"),
    "flag-resolution-text": render_flags("resolution", resolution="a,b"),
    "flag-ratio-1.5": render_flags("min_visible_ratio", min_visible_ratio=1.5),
    "flag-ratio-neg": render_flags("min_visible_ratio", min_visible_ratio=-0.1),
    "flag-ratio-nan": render_flags("min_visible_ratio", min_visible_ratio=".nan"),
    "flag-redraws-neg": render_flags("view_redraws", view_redraws=-1),
    "flag-spp-0": render_flags("pathtrace_spp", pathtrace_spp=0),
    "flag-shard-I=N": render_flags("shard", shard="2/2"),
    "flag-shard-neg": render_flags("shard", shard="-1/2"),
    "flag-shard-N=0": render_flags("shard", shard="1/0"),
    "flag-shard-text": render_flags("shard", shard="x"),
    "flag-source": render_flags("source", source="bogus"),
    "flag-renderer": render_flags("renderer", renderer="bogus"),
    "flag-body": render_flags("body", body="bogus"),
    "flag-layout": render_flags("layout", layout="bogus"),
    "flag-color-format": render_flags("color_format", color_format="gif"),
    "flag-exr": render_flags("exr_compression", exr_compression="lzma"),
    "flag-bool": render_flags("contact_sheet", contact_sheet="maybe"),
    "flag-gender": render_flags("gender", gender="other"),
    "flag-out-empty": Case(lambda w: (_task(tasks.render, out=""), "out")),
    "set-fill-reversed": render_set("cameras.fill", "cameras.fill=[0.9,0.4]"),
    "set-fill-zero": render_set("cameras.fill", "cameras.fill=[0,0.5]"),
    "set-elevation": render_set("cameras.elevation_deg", "cameras.elevation_deg=[-95,0]"),
    "set-roll-90": render_set("cameras.roll_deg", "cameras.roll_deg=90"),
    "set-max-tries-0": render_set("cameras.max_tries", "cameras.max_tries=0"),
    "set-temperature": render_set("appearance.temperature_k", "appearance.temperature_k=[100,200]"),
    "set-bald-prob": render_set("appearance.bald_prob", "appearance.bald_prob=2"),
    "set-lights": render_set("appearance.n_point_lights", "appearance.n_point_lights=[0,5]"),
    "set-age": render_set("synthetic.age_range", "synthetic.age_range=[0.5,1.5]"),
    "set-max-draws": render_set("synthetic.max_draws", "synthetic.max_draws=0"),
    "set-pose-noise": render_set("synthetic.pose_noise", "synthetic.pose_noise=-1"),
    "set-objects-unknown": render_set("synthetic.objects", "synthetic.objects=[nosuch]"),
    "set-objects-empty": render_set("synthetic.objects", "synthetic.objects=[]"),
    "set-interactions-unknown": render_set("synthetic.interactions", "synthetic.interactions=[bogus]"),
    "set-no-equals": render_set("views", "views"),
    "set-no-key": render_set("=3", "=3"),
    "set-bad-yaml": render_set("views", "views=[1,"),
    "set-unknown": render_set("nokey", "nokey=1"),
    "set-unknown-nested": render_set("cameras.nokey", "cameras.nokey=1"),
    "set-section-scalar": render_set("cameras", "cameras=3"),
    "set-readme-example-bad": render_set("min_visible_ratio", "cameras.fill=[0.5,0.7],min_visible_ratio=1.4"),
    "set-repeated-bad": render_set("views", "cameras.fill=[0.5,0.7]", "views=0"),
    # YAML config files
    "yaml-missing": render_yaml(None, ""),
    "yaml-not-utf8": render_yaml("views: 3\nsplit: caf\xe9\n".encode("latin-1"), ""),
    "yaml-syntax": render_yaml("views: [1, 2\n", ""),
    "yaml-top-list": render_yaml("- 1\n- 2\n", ""),
    "yaml-unknown-key": render_yaml("viewz: 3\n", ""),
    "yaml-wrong-type": render_yaml("views: many\n", ""),
    "yaml-section-scalar": render_yaml("cameras: 3\n", ""),
    "yaml-range": render_yaml("instances: 0\n", ""),
    "yaml-deep": render_yaml("[" * 20_000 + "]" * 20_000, ""),
    "yaml-huge": render_yaml("split: " + "x" * (2 << 20) + "\n", ""),
    "yaml-binary": render_yaml(b"\x00\x01\x02\xff\xfe", ""),
    "yaml-directory": render_yaml(None, "", make_dir=True),
    "yaml-tabs": render_yaml("cameras:\n\tfill: [0.4, 0.8]\n", ""),
    # meshes
    "mesh-missing": mesh("absent.ply", None, FileNotFoundError),
    "mesh-empty": mesh("empty.ply", b""),
    "mesh-garbage": mesh("garbage.ply", b"\x00\xff" * 64),
    "mesh-face-too-big": mesh("big.ply", _PLY_HEAD + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
    "mesh-face-negative": mesh("neg.ply", _PLY_HEAD + "0 0 0\n1 0 0\n0 1 0\n3 0 1 -1\n"),
    "mesh-obj-2d-vertex": mesh("short.obj", "v 0 0 0\nv 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n"),
    "mesh-obj-face-range": mesh("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
    "mesh-obj-no-faces": mesh("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
    "mesh-nan-vertex": mesh("nan.ply", _PLY_HEAD + "0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n"),
    "mesh-ply-truncated": Case(
        lambda w: (
            (lambda p: (p.write_bytes(_binary_ply_truncated(w)), lambda: load_object_mesh(p))[1])(
                w / "t.ply"
            ),
            str(w / "t.ply"),
        ),
        ValueError,
    ),
    "mesh-obj-text": mesh("text.obj", "hello world\nthis is no mesh\n"),
    # pickles: code execution, bombs, depth, garbage
    "pkl-os-system": pkl("os_system", UnsafePickleError),
    "pkl-eval": pkl("eval", UnsafePickleError),
    "pkl-subprocess": pkl("subprocess", UnsafePickleError),
    "pkl-torch-global": pkl("torch_global", UnsafePickleError),
    "pkl-persistent-id": pkl("persistent_id", UnsafePickleError),
    "pkl-ndarray-bomb": pkl("ndarray_bomb", FileLimitError),
    "pkl-ndarray-2d-bomb": pkl("ndarray_2d_bomb", FileLimitError),
    "pkl-object-state-bomb": pkl("object_state_bomb", FileLimitError),
    "pkl-shared-nest-bomb": pkl("shared_nest", FileLimitError),
    "pkl-deep-list": pkl("deep_list", FileLimitError),
    "pkl-deep-key": pkl("deep_key", FileLimitError),
    "pkl-self-reference": pkl("self_list", FileLimitError),
    "pkl-zlib-codec": pkl("zlib_codec", UnsafePickleError),
    "pkl-reconstruct-other": pkl("reconstruct_other", UnsafePickleError),
    "pkl-truncated": pkl("truncated"),
    "pkl-empty": pkl("empty"),
    "pkl-text": pkl("text"),
    "pkl-missing": Case(_missing_pickle, FileNotFoundError),
    # OpenPose JSON
    "openpose-not-json": openpose("{people: oops"),
    "openpose-deep": openpose("[" * 100_000 + "]" * 100_000),
    "openpose-people-not-list": openpose('{"people": 3}'),
    "openpose-74-numbers": openpose(_kp([1.0] * 74)),
    "openpose-strings": openpose(_kp(["a"] * 75)),
    "openpose-nan": openpose(_kp([1.0] * 74 + [float("nan")])),
    "openpose-not-utf8": openpose(b'{"people": [], "x": "\xff\xfe"}'),
    "openpose-top-list": openpose("[1, 2, 3]"),
    "openpose-person-not-dict": openpose('{"people": [5]}'),
    "openpose-huge": openpose('{"people": []}', big=17 << 20),
    "openpose-nested-keypoints": openpose(_kp([[1.0, 2.0, 3.0]] * 25)),
    # BEHAVE / InterCap / EPro-PnP roots and files
    "behave-root-missing": behave_root("missing"),
    "behave-root-file": behave_root("file"),
    "behave-no-sequences": behave_root("no_sequences"),
    "behave-split-not-json": behave_root("split:{train: [", ValueError),
    "behave-split-deep": behave_root("split:" + "[" * 50_000 + "]" * 50_000, ValueError),
    "behave-split-wrong-type": behave_root('split:{"train": 3, "test": []}', ValueError),
    "behave-fit-code": behave_fit(lambda w: _pickle_bytes("os_system", w), UnsafePickleError),
    "behave-fit-bomb": behave_fit(_shared_nest(30), FileLimitError),
    "behave-fit-ndarray-bomb": behave_fit(lambda w: _pickle_bytes("ndarray_bomb", w), FileLimitError),
    "behave-fit-wrong-size": behave_fit(
        pickle.dumps({"pose": np.zeros(150), "betas": np.zeros(10), "trans": [0] * 3})
    ),
    "behave-fit-not-dict": behave_fit(pickle.dumps([1, 2, 3])),
    "behave-fit-missing-key": behave_fit(pickle.dumps({"pose": np.zeros(156)})),
    "behave-fit-nan": behave_fit(
        pickle.dumps({"pose": np.full(156, np.nan), "betas": np.zeros(10), "trans": [0] * 3})
    ),
    "behave-fit-truncated": behave_fit(lambda w: _pickle_bytes("truncated", w)),
    "behave-npz-claims-80GiB": behave_npz(_npz_claiming((10**10,)), FileLimitError),
    "behave-npz-garbage": behave_npz(b"PK\x03\x04 not really a zip"),
    "intercap-root-missing": Case(
        lambda w: ((lambda: InterCapDataset(w / "absent")), str(w / "absent")), FileNotFoundError
    ),
    "intercap-res-code": intercap_res(lambda w: _pickle_bytes("subprocess", w), UnsafePickleError),
    "intercap-res-bomb": intercap_res(lambda w: _pickle_bytes("shared_nest", w), FileLimitError),
    "intercap-res-not-list": intercap_res(pickle.dumps({"a": 1})),
    "intercap-res-deep": intercap_res(lambda w: _pickle_bytes("deep_list", w), FileLimitError),
    "epropnp-wrong-shape": epropnp(
        pickle.dumps({"x3d": np.zeros((10, 2)), "x2d": np.zeros((10, 2)), "w2d": np.zeros((10, 2))})
    ),
    "epropnp-bomb": epropnp(lambda w: _pickle_bytes("object_state_bomb", w), FileLimitError),
    "epropnp-code": epropnp(lambda w: _pickle_bytes("eval", w), UnsafePickleError),
    # manifests (ids, shapes, missing files), read through `invoke latent`
    "manifest-id-dot": manifest([_line(".")]),
    "manifest-id-dotdot": manifest([_line("..")]),
    "manifest-id-absolute": manifest([_line("/tmp/elsewhere")]),
    "manifest-id-parent": manifest([_line("../x")]),
    "manifest-id-nested": manifest([_line("a/b")]),
    "manifest-id-empty": manifest([_line("")]),
    "manifest-id-hidden": manifest([_line(".hidden")]),
    "manifest-id-int": manifest(['{"instance_id": 5}']),
    "manifest-line-list": manifest(["[1, 2, 3]"]),
    "manifest-no-id": manifest(['{"views": 1}']),
    "manifest-not-json": manifest(["{oops", _line("inst0")]),
    "manifest-duplicate": manifest([_line("inst0"), _line("inst0")]),
    "manifest-deep-line": manifest(["[" * 50_000 + "]" * 50_000, _line("inst0")]),
    "manifest-missing": Case(
        lambda w: (_task(tasks.latent, dataset=str(w), out=str(w / "l.safetensors")), "manifest.jsonl")
    ),
    "instance-json-missing": manifest([_line("inst0")], "instance.json", records={}),
    "instance-json-truncated": manifest(
        [_line("inst0")], "instance.json", records={"inst0": json.dumps(_instance_json())[:-40]}
    ),
    "instance-json-not-utf8": manifest(
        [_line("inst0")], "instance.json", records={"inst0": b'{"a": "\xff"}'}
    ),
    "instance-json-id-differs": manifest(
        [_line("inst0")], "instance.json", records={"inst0": _instance_json("other")}
    ),
    "instance-json-id-traversal": manifest(
        [_line("inst0")], "instance.json", records={"inst0": _instance_json("../../elsewhere/x_1_2")}
    ),
    "instance-json-pose-shape": manifest(
        [_line("inst0")],
        "pose",
        records={
            "inst0": {**_instance_json(), "instance": {**_instance_json()["instance"], "pose": [[1, 0]]}}
        },
    ),
    "instance-json-object-traversal": manifest(
        [_line("inst0")],
        "object_name",
        records={
            "inst0": {
                **_instance_json(),
                "instance": {**_instance_json()["instance"], "object_name": "../../x"},
            }
        },
    ),
    "instance-json-no-instance": manifest(
        [_line("inst0")], "instance.json", records={"inst0": {"views": []}}
    ),
    # latent task and latent files
    "latent-k-0": latent_flags("build.k", k=0),
    "latent-out-dir": latent_flags("out", out="{dir}"),
    "latent-out-suffix": latent_flags("out", out="{work}/space.pt"),
    "latent-out-empty": latent_flags("out", out=""),
    "latent-out-under-file": latent_flags("out", out="{work}/ds/manifest.jsonl/space.safetensors"),
    "latent-dataset-missing": latent_flags("absent", dataset="{work}/absent", out="{work}/l.safetensors"),
    "latent-set-max-instances": latent_flags(
        "build.max_instances", set_=["build.max_instances=0"], out="{work}/l.safetensors"
    ),
    "latent-set-anchors": latent_flags(
        "build.anchors.object_count", set_=["build.anchors.object_count=0"], out="{work}/l.safetensors"
    ),
    "latent-file-missing": latent_file(None),
    "latent-file-garbage": latent_file(b"\x00" * 64),
    "latent-file-truncated": latent_file(lambda w: _safetensors({"format": "x"})[:-5]),
    "latent-file-wrong-format": latent_file(lambda w: _safetensors({"format": "something-else"})),
    "latent-file-missing-tensor": latent_file(
        lambda w: _safetensors({"format": "stackflow-suite/latent-space", "format_version": "1"})
    ),
    # merge
    "merge-out-empty": Case(lambda w: (_task(tasks.merge, out=""), "out")),
    "merge-out-missing": Case(lambda w: (_task(tasks.merge, out=str(w / "absent")), str(w / "absent"))),
    "merge-no-shards": Case(lambda w: (_task(tasks.merge, out=str(w)), str(w))),
    "merge-corrupt-shard": Case(
        lambda w: (
            (w / "manifest.shard000-of-002.jsonl").write_text(_line("a") + "\n{oops\n" + _line("b") + "\n"),
            (_task(tasks.merge, out=str(w)), "manifest.shard000-of-002.jsonl:2"),
        )[1]
    ),
    "merge-shards-disagree": Case(
        lambda w: (
            (w / "manifest.shard000-of-002.jsonl").write_text(
                json.dumps({"instance_id": "a", "views": 1}) + "\n"
            ),
            (w / "manifest.shard001-of-002.jsonl").write_text(
                json.dumps({"instance_id": "a", "views": 2}) + "\n"
            ),
            (_task(tasks.merge, out=str(w)), "manifest.shard001-of-002.jsonl"),
        )[2]
    ),
    # --out / --root clashes
    "clash-out-equals-root": clash("equal"),
    "clash-out-inside-root": clash("inside"),
    "clash-out-holds-root": clash("parent"),
    "clash-out-is-file": clash("file"),
    "clash-out-dot": clash("dot"),
    "clash-root-missing": clash("root_missing"),
    "clash-no-root": clash("no_root"),
    # traversal: every id form leaves a sentinel beside --out untouched
    "traversal-dot": traversal("."),
    "traversal-dotdot": traversal(".."),
    "traversal-absolute": traversal("/tmp/stackflow-victim"),
    "traversal-parent-dir": traversal("../../victim"),
    "traversal-sibling": traversal("../keep.txt"),
    "traversal-official-layout": traversal("../../../../elsewhere/x_1_2", in_instance=True),
    # resume with other settings
    "resume-seed": resume("seed", seed="7"),
    "resume-resolution": resume("resolution", resolution="48,32"),
    "resume-views": resume("views", views="2"),
    "resume-appearance": resume("appearance.bald_prob", "appearance.bald_prob=0.9"),
    "resume-cameras": resume("cameras.fill", "cameras.fill=[0.3,0.6]"),
    "resume-ratio": resume("min_visible_ratio", min_visible_ratio="0.2"),
    "resume-layout": resume("layout", layout="official"),
    "resume-run-json-corrupt": resume("run.json", corrupt="run.json"),
    # training runs: a refused resume leaves the folder byte for byte; a folder without a checkpoint is no run
    "train-resume-model-does-not-fit": train_resume(width=3),
    "train-resume-last-pt-garbage": train_resume(
        lambda run: (run / "checkpoints" / "last.pt").write_bytes(b"x" * 64)
    ),
    "train-resume-last-pt-no-optimizer": train_resume(_no_optimizer),
    "train-fresh-start-into-a-run": Case(
        lambda w: (
            (_trainer(w / "run").fit(), lambda: _trainer(w / "run").fit())[1],
            str(w / "run" / "checkpoints" / "last.pt"),
        ),
        FileExistsError,
    ),
    "train-task-resume-failed-start": train_task_resume("failed"),
    "train-task-resume-no-folder": train_task_resume("absent"),
    # containment: `invoke keypoints` writes only inside --out and reads only inside --images
    "keypoints-pattern-parent": keypoints("../*.jpg", "pattern"),
    "keypoints-pattern-deep-parent": keypoints("sub/../../*.jpg", "pattern"),
    "keypoints-pattern-absolute": keypoints("{work}/*.jpg", "pattern"),
    "keypoints-out-symlink-escape": keypoints("sub/*.jpg", "keypoint file", out_link=True),
    # containment: `invoke convert` follows no symlink out of the dataset (the target is never copied)
    "convert-symlink-view-file": convert_link("inst0/k00_color.jpg"),
    "convert-symlink-instance-json": convert_link("inst0/instance.json"),
    "convert-symlink-instance-folder": convert_link("inst0"),
    "convert-symlink-side-file": convert_link("split.json"),
    "convert-symlink-template": convert_link("templates/box.ply"),
    # size bounds: build.k, refused before any allocation
    "latent-set-k-huge": latent_flags("build.k", set_=["build.k=100000"], out="{work}/l.safetensors"),
    "latent-flag-k-huge": latent_flags("build.k", k="100000", out="{work}/l.safetensors"),
    "pca-set-k-huge": Case(lambda w: (_task(tasks.pca, set_=["build.k=100000"]), "build.k")),
    # size bounds: a tar member's declared size, checked from its header before it is read
    "shard-member-huge-read-shard": shard_member("read_shard"),
    "shard-member-huge-member-bytes": shard_member("member_bytes"),
    "shard-member-huge-convert": shard_member("convert"),
    # size bounds: a `wds:` brace pattern stops expanding at the limit
    "wds-brace-pattern-huge": Case(
        lambda w: (
            lambda: resolve_shards(f"wds:{w / BRACE}", str(w / BRACE)),
            f"{str(w / BRACE)!r} expands to more than 100,000",
        ),
        FileLimitError,
    ),
    # size bounds: pixels declared by an image header, checked before decoding
    "image-png-huge-read-image": image(read_image),
    "image-png-huge-read-mask": image(read_mask),
    "image-jpeg-huge-read-image": image(read_image, _jpeg_declaring(20_000, 20_000), "big.jpg"),
    "image-png-huge-background": Case(
        lambda w: (
            (w / "bg").mkdir(),
            (w / "bg" / "big.png").write_bytes(BIG_PNG),
            (lambda: BackgroundFolder(w / "bg").load(0), str(w / "bg" / "big.png")),
        )[2],
        FileLimitError,
    ),
    "image-png-huge-shard-member": Case(_shard_png, FileLimitError),
    "keypoints-image-huge": Case(
        lambda w: (
            (w / "photos").mkdir(),
            (w / "photos" / "big.png").write_bytes(BIG_PNG),
            (
                _task(tasks.keypoints, images=str(w / "photos"), out=str(w / "kp"), pattern="*.png"),
                str(w / "photos" / "big.png"),
            ),
        )[2]
    ),
    # silent half-runs: evaluate with real observations whose files are missing (all, or some)
    "evaluate-real-observations-missing": evaluate_case(
        "{data}/000000/k00_keypoints.json: no such file, and 4 of the 4 samples", observations="real"
    ),
    "evaluate-real-observations-some-missing": evaluate_case(
        "k01_keypoints.json: no such file, and 3 of the 4 samples lack their keypoints file",
        observations="real",
        without=["correspondences"],
        data=_some_keypoints,
    ),
    "evaluate-real-correspondences-missing": evaluate_case(
        "k00_epropnp.pkl: no such file", observations="real", without=["keypoints"]
    ),
    "ablate-real-observations-missing": evaluate_case(
        "k00_keypoints.json: no such file", tasks.ablate, observations="real", limit="1"
    ),
    # silent half-runs: reconstruct with impossible cameras, a tiny photo, a 16-bit mask
    "reconstruct-focal-negative": reconstruct_case(
        "--intrinsics -500,500,96,72", intrinsics="-500,500,96,72"
    ),
    "reconstruct-focal-zero": reconstruct_case("--intrinsics 0,0,96,72", intrinsics="0,0,96,72"),
    "reconstruct-intrinsics-nan": reconstruct_case(
        "--intrinsics nan,500,96,72: the focal lengths", intrinsics=".nan,500,96,72"
    ),
    "reconstruct-image-1x1": reconstruct_case("{image}: 1 x 1 pixels", image=lambda w: _photo(w, 1, 1)),
    "reconstruct-image-20x900": reconstruct_case("20 x 900 pixels", image=lambda w: _photo(w, 20, 900)),
    "reconstruct-mask-16bit": Case(
        lambda w, run: reconstruct_case(
            "person.png: a 16-bit mask whose values stay within 0..1", person_mask=str(_mask_16bit(w))
        ).make(w, run),
        needs="evalrun",
    ),
    # silent half-runs: a latent space with k = 0 for an object; one source under two roles; no flow samples
    "pca-one-instance-per-object": Case(
        lambda w, run: (
            _task(
                tasks.pca, data=f"suite:{run['data']}", out=str(w / "l.safetensors"), set_=["test_fraction=0"]
            ),
            "one training instance each, so their latent space would have k = 0",
        ),
        needs="evalrun",
    ),
    "train-same-source-real-and-augmented": train_case(
        "is given as real and as augmented",
        data=lambda run: [f"real=suite:{run['data']}", f"augmented=suite:{run['data']}"],
    ),
    "train-same-source-twice": train_case(
        "is given twice as augmented", data=lambda run: [f"suite:{run['data']}", f"suite:{run['data']}/."]
    ),
    "train-num-samples-0": train_case(
        "losses.num_samples: 0 but loss_joint_2d_sample", "losses.num_samples=0"
    ),
    "train-resume-crop-size": _resume_with("data.crop.size=128"),
    # named errors: ranges at config read, malformed flags, the device, folders for files, kinds of data
    "train-colour-scale-reversed": train_case("data.crop.colour_scale", "data.crop.colour_scale=[1.2,0.8]"),
    "evaluate-limit-text": evaluate_case("--limit", limit="abc"),
    "reconstruct-intrinsics-text": reconstruct_case("--intrinsics", intrinsics="abc"),
    "evaluate-device-cuda-without-gpu": evaluate_case("--device cuda", device=_cuda_device()),
    "evaluate-device-unknown": evaluate_case("--device 'gpu'", device="gpu"),
    "reconstruct-device-cuda-without-gpu": reconstruct_case("--device cuda", device=_cuda_device()),
    "evaluate-checkpoint-is-folder": Case(
        lambda w, run: (
            _task(
                tasks.evaluate,
                checkpoint=str(run["checkpoint"].parent),
                data=f"suite:{run['data']}",
                out=str(w / "ev"),
            ),
            f"--checkpoint {run['checkpoint'].parent} is a folder; give a file such as {run['checkpoint']}",
        ),
        needs="evalrun",
    ),
    "evaluate-data-is-file": evaluate_case(
        "--data {ckpt} is a file", data=lambda w, run: f"suite:{run['checkpoint']}"
    ),
    "reconstruct-image-is-folder": reconstruct_case("--image {work} is a folder", image=lambda w: w),
    "evaluate-data-wds": evaluate_case("evaluate reads suite:DIR", data=lambda w, run: f"wds:{run['data']}"),
    "evaluate-intercap-root-is-a-suite-set": evaluate_case(
        "has no 'RGBD_Images' folder", data=lambda w, run: f"intercap:{run['data']}"
    ),
    "evaluate-intercap-no-split-file": evaluate_case(
        "no InterCap split file {work}/I/intercap_split.json", data=lambda w, run: f"intercap:{_intercap(w)}"
    ),
    "evaluate-intercap-split-not-a-list": evaluate_case(
        "intercap_split.json: field 'test' must be a list",
        data=lambda w, run: f"intercap:{_intercap(w, split={'train': [], 'test': 3})}",
    ),
    "evaluate-intercap-no-derived-files": evaluate_case(
        "none of the 12 test samples has every file it needs (first: 01_01_0_1_00000: no person mask",
        data=lambda w, run: f"intercap:{_intercap(w, split={'train': [], 'test': ['01_01_0']})}",
    ),
    "import-official-data-suite": import_case(
        "the release weights are BEHAVE's or InterCap's; give behave:ROOT or intercap:ROOT",
        data=lambda w: f"suite:{w}",
    ),
    "import-official-out-suffix": import_case(
        "x.ckpt does not end in .pt", data=lambda w: f"behave:{w}", out="x.ckpt"
    ),
    "import-official-no-checkpoint": import_case("latest_checkpoint.pth does not exist"),
    "import-official-not-a-torch-file": import_case(
        "latest_checkpoint.pth: not a readable torch file", checkpoint=b"not a checkpoint"
    ),
    "prepare-data-suite": Case(
        lambda w: (_task(tasks.prepare_task, data=f"suite:{w}"), "prepare reads behave:ROOT or intercap:ROOT")
    ),
    "prepare-shard-out-of-range": Case(
        lambda w: (
            _task(tasks.prepare_task, data=f"behave:{w}", shard="2/2"),
            "--shard: (2, 2) is not allowed; it needs I < N",
        )
    ),
    "prepare-intercap-no-split-file": Case(
        lambda w: (_task(tasks.prepare_task, data=f"intercap:{_intercap(w)}"), "intercap_split.json")
    ),
    "prepare-behave-empty-split": Case(
        lambda w: (
            _task(tasks.prepare_task, data=f"behave:{write_behave_fixture(w / 'B')}"),
            "the train split has no frame to prepare",
        )
    ),
    "evaluate-split-file-for-behave": evaluate_case(
        "--split-file: behave: test sets have their own split",
        data=lambda w, run: f"behave:{w}",
        split_file="{work}/split.json",
    ),
    "evaluate-behave-root-is-a-suite-set": evaluate_case(
        "has no 'sequences' folder", data=lambda w, run: f"behave:{run['data']}"
    ),
    "evaluate-behave-no-derived-files": evaluate_case(
        "none of the 8 test samples has every file it needs (first: 3_3_chairwood_sit_003_0: no un-occluded",
        data=lambda w, run: f"behave:{write_behave_fixture(w / 'B')}",
    ),
    "evaluate-behave-simulated": evaluate_case(
        "no rendered ground truth to simulate from",
        data=lambda w, run: f"behave:{w}",
        observations="simulated",
    ),
    "evaluate-behave-ext-root-is-a-suite-set": evaluate_case(
        "has no 'raw_images' folder", data=lambda w, run: f"behave-ext:{run['data']}"
    ),
    "evaluate-behave-ext-no-keyframes": evaluate_case(
        "no keyframe split {work}/E/behave-split-30fps-keyframes.pkl",
        data=lambda w, run: f"behave-ext:{_behave_ext(w, None, full=False)}",
    ),
    "evaluate-behave-ext-keyframes-code": evaluate_case(
        "{work}/E/behave-split-30fps-keyframes.pkl",
        data=lambda w, run: f"behave-ext:{_behave_ext(w, _pickle_bytes('os_system', w), full=False)}",
    ),
    "evaluate-behave-ext-keyframes-not-a-list": evaluate_case(
        "behave-split-30fps-keyframes.pkl: field 'test' is a int",
        data=lambda w, run: f"behave-ext:{_behave_ext(w, pickle.dumps({'test': 3}), full=False)}",
    ),
    "evaluate-behave-ext-keyframe-malformed": evaluate_case(
        "behave-split-30fps-keyframes.pkl: field 'test' entry 0 'Date03_Sub03_chairwood_sit/k1.color.jpg' is not",
        data=lambda w, run: f"behave-ext:{_behave_ext(w, _keyframes(f'{EXT_SEQ}/k1.color.jpg'), full=False)}",
    ),
    "evaluate-behave-ext-no-derived-files": evaluate_case(
        "none of the 2 test samples has every file it needs (first: 3_3_chairwood_sit_003.000_0: no person mask",
        data=lambda w, run: (
            f"behave-ext:{_behave_ext(w, _keyframes(*(f'{EXT_SEQ}/t0003.000/k{k}.color.jpg' for k in (1, 0))), derived=False)}"
        ),
    ),
    "evaluate-behave-ext-no-smplh": evaluate_case(  # the shared run's body is anny: no SMPL-H folder to use
        "posed by the 30 fps parameters; give --body-model-dir DIR",
        data=lambda w, run: f"behave-ext:{_behave_ext(w)}",
    ),
    "evaluate-body-model-dir-for-behave": evaluate_case(
        "--body-model-dir: behave: test sets take their ground truth from their own files",
        data=lambda w, run: f"behave:{w}",
        body_model_dir="{work}/models",
    ),
    "ablate-data-wds": evaluate_case("ablate reads suite:DIR", tasks.ablate, data=lambda w, run: f"wds:{w}"),
    "pca-data-wds": Case(lambda w: (_task(tasks.pca, data=f"wds:{w}/x.tar"), "give suite:DIR")),
    "checkpoint-model-mismatch": Case(_mismatched_checkpoint, needs="evalrun"),
    # named errors: every override is checked before the first row or sample runs
    "ablate-override-unknown-key": evaluate_case(
        "--set nosuch: unknown key", tasks.ablate, set_=["nosuch=1"]
    ),
    "ablate-override-bad-value": evaluate_case(
        "--set steps: -5 is out of range", tasks.ablate, set_=["steps=-5"]
    ),
    "evaluate-override-bad-value": evaluate_case("--set w_coor: -1.0 is out of range", set_=["w_coor=-1"]),
    # named errors: non-finite observations are the bad input, not a non-finite loss later
    "observations-K-nan": Case(
        lambda w: (
            (lambda: real_observations(np.array([[np.nan, 0, 1], [0, 500, 1], [0, 0, 1]]))),
            "K: the focal lengths",
        ),
        ValueError,
    ),
    "observations-keypoints-inf": Case(
        lambda w: (
            (lambda: Observations(K=torch.eye(3)[None], keypoints=torch.full((1, 25, 3), float("inf")))),
            "Observations.keypoints",
        ),
        ValueError,
    ),
}

RESULTS: dict[str, bool] = {}


# --- the runner ---------------------------------------------------------------------------------------------


def _snapshot(root: Path) -> dict[str, tuple]:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (p.is_dir(), st.st_size if not p.is_dir() else 0, st.st_mtime_ns)
    return out


def _message(err: BaseException) -> str:
    return err.message if isinstance(err, invoke.Exit) else str(err)


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(name, tmp_path, request, monkeypatch):
    case = CASES[name]
    monkeypatch.chdir(tmp_path)  # a relative path that escapes would land here, inside the snapshot
    monkeypatch.delenv("STACKFLOW_DEBUG", raising=False)
    work = tmp_path / "work"
    work.mkdir()
    if case.error == RESUME:
        shutil.copytree(request.getfixturevalue("rendered"), work / "run")
    RESULTS[name] = False
    shared = request.getfixturevalue(case.needs) if case.needs else None
    call, names = case.make(work) if shared is None else case.make(work, shared)
    trees = [tmp_path] + ([shared["root"]] if shared is not None else [])
    before = [_snapshot(t) for t in trees]
    expected = invoke.Exit if case.error in (TASK, RESUME) else case.error
    with pytest.raises(expected) as info:
        call()
    err = info.value
    msg = _message(err)
    if isinstance(err, invoke.Exit):
        assert err.code == 2, msg
        assert msg.startswith("error: ") and "internal error" not in msg, msg
    assert "\n" not in msg.strip(), f"not one line: {msg!r}"
    assert names in msg, f"{names!r} not named in: {msg}"
    for tree, was in zip(trees, before):
        now = _snapshot(tree)
        assert now == was, f"files changed in {tree}: {sorted(set(now) ^ set(was)) or 'contents'}"
    assert len(msg) < 600, f"{len(msg)} characters: {msg}"
    assert not (tmp_path.parent / "pwned").exists() and not Path("/tmp/stackflow-victim").exists()
    RESULTS[name] = True


def test_bounds_refuse_before_the_work(tmp_path, monkeypatch):
    """The brace pattern is refused after drawing at most the limit + 1 of its 2,000,001 names, and the
    20000 × 20000 PNG before any decoder sees it (decoding would allocate 1.1 GiB)."""
    import train.data.shards as shards

    drawn = []

    def counting(pattern):
        for name in braceexpand(pattern):
            drawn.append(name)
            yield name

    from braceexpand import braceexpand

    monkeypatch.setattr(shards, "braceexpand", counting)
    with pytest.raises(FileLimitError):
        resolve_shards(f"wds:{tmp_path / BRACE}", str(tmp_path / BRACE))
    assert len(drawn) == 100_001
    monkeypatch.setattr(cv2, "imdecode", lambda *a, **k: pytest.fail("the huge PNG reached the decoder"))
    (tmp_path / "big.png").write_bytes(BIG_PNG)
    with pytest.raises(FileLimitError):
        read_image(tmp_path / "big.png")


# --- real `invoke` subprocesses: exit status, one stderr line, --debug traceback ---------------------------


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    """Run a few `invoke` commands concurrently (each costs seconds of imports); results by name."""
    work = tmp_path_factory.mktemp("cli")
    (work / "dir").mkdir()
    env = {k: v for k, v in os.environ.items() if k != "STACKFLOW_DEBUG"}
    inv = str(ROOT / ".venv" / "bin" / "invoke")
    if not Path(inv).exists():
        inv = shutil.which("invoke") or "invoke"
    commands = {
        "plain": ([inv, "render", "--instances", "0", "--out", str(work / "out")], env),
        "debug": ([inv, "render", "--instances", "0", "--out", str(work / "out"), "--debug"], env),
    }
    procs = {
        k: subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k, (cmd, e) in commands.items()
    }
    results = {k: (p.wait(timeout=300), *p.communicate()) for k, p in procs.items()}
    return work, results


def test_cli_one_line_and_status_2(cli):
    work, results = cli
    rc, _, err = results["plain"]
    RESULTS["cli-render-subprocess"] = False
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("error: instances: 0 is out of range"), err
    assert "Traceback" not in err and not (work / "out").exists()
    RESULTS["cli-render-subprocess"] = True


def test_cli_debug_shows_the_traceback(cli):
    rc, _, err = cli[1]["debug"]
    assert rc != 0 and "Traceback (most recent call last)" in err and "ConfigError" in err, err


def test_debug_flag_and_env_reraise_in_process(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="instances"):
        tasks.render(invoke.Context(), instances="0", out=str(tmp_path / "o"), debug=True)
    monkeypatch.setenv("STACKFLOW_DEBUG", "1")
    with pytest.raises(ValueError, match="is a folder"):
        tasks.latent(invoke.Context(), out=str(tmp_path))
    monkeypatch.setenv("STACKFLOW_DEBUG", "0")
    with pytest.raises(invoke.Exit):
        tasks.latent(invoke.Context(), out=str(tmp_path))
    assert list(tmp_path.iterdir()) == []


def test_cli_help_is_derived_from_the_config():
    from hoi.config import scalar_fields
    from render.config import RenderConfig

    helps = {a.name: a.help for a in tasks.render.get_arguments()}
    assert set(scalar_fields(RenderConfig)) | {"config", "set_", "debug"} == set(helps)
    assert "int in [1, 100]" in helps["views"] and "default 12" in helps["views"]
    assert "worker processes" in helps["workers"]


def test_good_flags_still_render(tmp_path, capsys):
    """The derived flags reach the config: W x H and I/N shorthands, booleans, repeated --set."""
    import yaml

    out = tmp_path / "o u t"
    flags = dict(instances="1", views="1", resolution="32x24", contact_sheet="false", shard="0/1", seed="3")
    tasks.render(
        invoke.Context(), out=str(out), set_=["cameras.fill=[0.5,0.7],min_visible_ratio=0.2"], **flags
    )
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert (cfg["resolution"], cfg["seed"], cfg["contact_sheet"]) == ([32, 24], 3, False)
    assert (cfg["cameras"]["fill"], cfg["min_visible_ratio"]) == ([0.5, 0.7], 0.2)
    assert "render summary" in capsys.readouterr().out


# --- training runs: a failed start is no run; Ctrl-C names the command that continues ----------------------


def test_a_failed_start_is_replaced_by_the_next_fresh_start(tmp_path):
    """A start that failed before its first checkpoint leaves no run: --resume says so (a case above), and a
    fresh start reuses the folder, replacing what the failed one wrote (its log, its mix)."""
    RESULTS["train-fresh-start-after-failed-start"] = False
    run = _failed_start(tmp_path / "run", mix={"sources": ["failed"]})
    rd = RunDir(run)
    assert not rd.holds_run() and rd.log.is_file() and rd.mix.is_file()
    (run / "notes.txt").write_text("mine")  # not a run file: kept
    result = _trainer(run).fit()
    assert result.global_step == 2 and rd.last_checkpoint.is_file()
    records = [json.loads(line) for line in rd.log.read_text().splitlines()]
    assert [r["kind"] for r in records].count("start") == 1, records
    assert not rd.mix.exists(), "the failed start's mix.json is left"
    assert rd.command.read_text().count("\n") == 1 and (run / "notes.txt").read_text() == "mine"
    # the same log as a start in a new folder
    fresh = tmp_path / "fresh"
    _trainer(fresh).fit()
    strip = lambda r: {k: v for k, v in r.items() if k not in ("images_per_s", "eta_s", "time", "run")}  # noqa: E731
    again = [json.loads(line) for line in RunDir(fresh).log.read_text().splitlines()]
    assert [strip(r) for r in records if r["kind"] == "train"] == [
        strip(r) for r in again if r["kind"] == "train"
    ]
    RESULTS["train-fresh-start-after-failed-start"] = True


def _interrupted(monkeypatch, checkpoint: bool):
    """``train_main`` stood in for by one interrupted after (or before) writing its first checkpoint."""

    def interrupted(config, data, out, resume, overrides, *, argv):
        if checkpoint:
            (Path(out) / "checkpoints").mkdir(parents=True, exist_ok=True)
            (Path(out) / "checkpoints" / "last.pt").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr("train.cli.train_main", interrupted)


def _exit(call) -> invoke.Exit:
    with pytest.raises(invoke.Exit) as info:
        call()
    assert info.value.code == 130 and "\n" not in info.value.message
    return info.value


def test_interrupt_names_the_command_that_continues(tmp_path, monkeypatch):
    RESULTS["train-interrupt-message"] = False
    monkeypatch.delenv("STACKFLOW_DEBUG", raising=False)
    run = tmp_path / "run"
    c = invoke.Context()
    _interrupted(monkeypatch, checkpoint=False)
    msg = _exit(lambda: tasks.train(c, out=str(run))).message
    assert msg.startswith("error: interrupted; no checkpoint was written yet; rerun the same command"), msg
    assert "--resume" not in msg
    _interrupted(monkeypatch, checkpoint=True)
    msg = _exit(lambda: tasks.train(c, out=str(run))).message
    last = str(run / "checkpoints" / "last.pt")
    assert f"continue from {last} with the same command plus --resume" in msg and msg.endswith(" --resume"), (
        msg
    )
    msg = _exit(lambda: tasks.train(c, out=str(run), resume=True)).message
    assert f"rerun the same command to continue from {last}" in msg, msg
    # the tasks that continue by rerunning say so
    monkeypatch.setattr(tasks, "render_dataset", lambda cfg: (_ for _ in ()).throw(KeyboardInterrupt()))
    msg = _exit(lambda: tasks.render(c, out=str(tmp_path / "render"), **TINY_FLAGS)).message
    assert msg == "error: interrupted; rerun the same command to continue where it stopped", msg
    RESULTS["train-interrupt-message"] = True


# --- kills: SIGKILL mid-render leaves no half-written instance; the resume finishes -------------------------


def test_kill_leaves_nothing_half_written_and_resumes(tmp_path):
    from hoi.config import load_config
    from hoi.datasets.suite import SuiteDataset
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    RESULTS["kill-mid-render"] = False
    work = tmp_path / "work"
    work.mkdir()
    out = work / "out"
    sets = [f"out={out}", "instances=3", *TINY[1:]]
    script = (
        "from hoi.config import load_config; from render.config import RenderConfig; from render.pipeline import render_dataset; "
        f"render_dataset(load_config(RenderConfig, None, {sets!r}), progress=False)"
    )
    with open(tmp_path / "stderr.txt", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=work, env=os.environ.copy(), stderr=log)
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if any(p.is_dir() for p in out.glob(".*tmp*")):  # an instance is being written
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        code = proc.wait()
    assert code == -signal.SIGKILL, (
        f"the render ended before the kill: {(tmp_path / 'stderr.txt').read_text()}"
    )
    assert {p.name for p in work.iterdir()} <= {"out"}, "something written outside --out"
    # Every visible entry is complete (a folder that is listed or not yet listed, with its instance.json);
    # the rest are hidden temporaries. Manifest lines all parse except perhaps a torn last one.
    for p in out.iterdir():
        assert p.name.startswith(".") or p.is_file() or (p / "instance.json").is_file(), f"half-written {p}"
    lines = (out / "manifest.jsonl").read_text().splitlines() if (out / "manifest.jsonl").is_file() else []
    for n, line in enumerate(lines, 1):
        try:
            key = json.loads(line)["instance_id"]
        except json.JSONDecodeError:
            assert n == len(lines), f"manifest line {n} is torn but not the last"
            continue
        assert (out / key / "instance.json").is_file(), f"manifest lists {key} but its folder is incomplete"
    render_dataset(load_config(RenderConfig, None, sets), progress=False)
    assert len(SuiteDataset(out).instance_ids()) == 3
    assert not [p for p in out.iterdir() if p.is_dir() and p.name.startswith(".")], "stale temporary folder"
    RESULTS["kill-mid-render"] = True


def test_a_resume_may_lengthen_the_run_and_spell_its_paths_otherwise(evalrun, tmp_path, monkeypatch):
    """The settings check passes a resume with the run's own settings, with a longer schedule, and with the
    latent file and the sources reached by relative paths; it refuses a changed crop, naming only that key."""
    from dataclasses import replace

    from eval_fixtures import save_run_checkpoint

    from train.fit.run import check_resume_settings

    RESULTS["train-resume-settings-allowed"] = False
    aug = (f"suite:{evalrun['data']}",)
    cfg = replace(evalrun["cfg"], out=tmp_path / "run", data=replace(evalrun["cfg"].data, augmented=aug))
    last = save_run_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", evalrun["model"], cfg)
    check_resume_settings(cfg, last)
    check_resume_settings(
        replace(cfg, trainer=replace(cfg.trainer, max_epochs=cfg.trainer.max_epochs + 5)), last
    )
    monkeypatch.chdir(evalrun["root"])
    rel = (f"suite:{Path(evalrun['data']).relative_to(evalrun['root'])}",)
    relative = replace(
        cfg, latent=Path(cfg.latent).relative_to(evalrun["root"]), data=replace(cfg.data, augmented=rel)
    )
    check_resume_settings(relative, last)
    crop = replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=128)))
    with pytest.raises(ValueError, match=r"--resume: data\.crop\.size \(64 → 128\) differs from"):
        check_resume_settings(crop, last)
    RESULTS["train-resume-settings-allowed"] = True


def test_zz_score(capsys):
    """Print the catalogue's score (runs last: test order is file order)."""
    if len(RESULTS) < 100:
        pytest.skip("the score needs the whole catalogue (run the file, not a selection)")
    passed = sum(RESULTS.values())
    with capsys.disabled():
        print(
            f"\nSCORE: {passed} of {len(RESULTS)} bad inputs answered with a one-line error and nothing left"
        )
    failed = sorted(k for k, ok in RESULTS.items() if not ok)
    assert len(RESULTS) >= 100 and not failed, failed
