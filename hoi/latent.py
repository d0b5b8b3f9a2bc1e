"""The HO-offset latent space γ (docs/method.md §3), fitted, stored and used in anchor space.

StackFLOW runs PCA on the 3·m·n-dimensional offset vectors ``x = D y`` (135,168 numbers at 704 × 64).
Every offset vector lies in the range of ``D``, so the PCA is solved exactly in the 3(m + n)-dim
anchor space (2,304 numbers), whitened by ``G^{1/2}`` (:mod:`hoi.offsets`):

* ``Z = G^{1/2} (Y − ȳ)`` has the same Gram matrix as the centred offsets, so its eigenvectors ``w_k``
  and eigenvalues are those of the offset PCA;
* the offset-space component is ``c_k = D a_k`` with ``a_k = G^{+1/2} w_k``, stored in anchor space
  (``aᵀ G a = 1``: the ``c_k`` are orthonormal);
* encode ``γ_k = c_kᵀ (x − μ) = a_kᵀ G (y − ȳ)``; decode ``x̂ = D ŷ`` with ``ŷ = ȳ + Σ γ_k a_k``.

Decoding returns anchors ``ŷ`` whose offsets are the decoded offsets; the 3·m·n offsets are never built.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
from safetensors import safe_open
from scipy.linalg.blas import dsymv, dsyrk
from scipy.sparse.linalg import LinearOperator, eigsh
from threadpoolctl import threadpool_limits
from torch import Tensor

from hoi.io.atomic import atomic_path
from hoi.offsets import difference_adjoint, gram_apply, gram_power, materialise_offsets, stack_anchors

__all__ = ["FORMAT_VERSION", "LatentSpace", "LatentSpaceFormatError", "fit_offset_pca"]

FORMAT_VERSION = 1


class LatentSpaceFormatError(ValueError):
    """A latent-space file is missing, corrupt, or of another format version."""


@dataclass(frozen=True)
class OffsetPCA:
    """One object's PCA in anchor space. mean (m + n, 3); components (k, m + n, 3); variance (k,)."""

    mean: Tensor
    components: Tensor
    explained_variance: Tensor


def fit_offset_pca(h: Tensor, o: Tensor, k: int = 32, *, chunk: int = 512) -> OffsetPCA:
    """Exact PCA of the offsets ``o_j − h_i`` of N instances, in anchor space.

    h: (N, m, 3) body anchors (pelvis frame), o: (N, n, 3) object anchors, metres. Returns k components.
    Matches ``sklearn.decomposition.PCA(k)`` on the (N, 3·m·n) offsets up to component signs.
    Works in float64, streaming over ``chunk`` instances so peak memory is O(chunk·(m + n) + (m + n)²).
    """
    if h.dim() != 3 or o.dim() != 3 or h.shape[0] != o.shape[0] or h.shape[-1] != 3 or o.shape[-1] != 3:
        raise ValueError(f"expected h (N, m, 3) and o (N, n, 3), got {tuple(h.shape)} and {tuple(o.shape)}")
    N, m = h.shape[:2]
    n = o.shape[1]
    p = 3 * (m + n)
    if not 0 < k <= min(N - 1, p - 3):
        raise ValueError(f"k={k} must be in 1..min(N - 1, 3(m + n) − 3) = {min(N - 1, p - 3)}")
    h_np, o_np = h.detach().cpu().numpy(), o.detach().cpu().numpy()
    mean = np.concatenate([_column_sum(h_np), _column_sum(o_np)]) / N
    # A NaN or inf anywhere reaches the float64 column sums, so this one check covers every entry.
    if not np.isfinite(mean).all():
        raise ValueError("anchors contain NaN or inf; drop or replace those instances before fitting")
    scatter = _scatter_upper(h_np, o_np, mean, chunk)
    scatter /= N - 1
    evals, w = _top_eigenpairs(scatter, m, k)
    w = w.reshape(k, m + n, 3)
    # Deterministic signs: the largest-magnitude entry of each whitened component is positive.
    flat = w.reshape(k, p)
    signs = torch.sign(flat.gather(1, flat.abs().argmax(dim=1, keepdim=True)))
    w = w * signs[:, :, None]
    components = gram_power(w, m, -0.5)
    return OffsetPCA(mean=torch.from_numpy(mean), components=components, explained_variance=evals)


def _column_sum(a: np.ndarray) -> np.ndarray:
    """(N, r, 3) → (r, 3) float64 sum over instances, without a float64 copy of ``a``."""
    return np.add.reduce(a, axis=0, dtype=np.float64)


def _scatter_upper(h: np.ndarray, o: np.ndarray, mean: np.ndarray, chunk: int) -> np.ndarray:
    """Upper triangle of the anchor scatter ``Σ (y − ȳ)(y − ȳ)ᵀ``: (p, p) float64, Fortran order.

    h (N, m, 3), o (N, n, 3), mean (m + n, 3). The whitening ``G^{1/2}`` is not applied here but in the
    eigensolver's products (O(p) per vector), and BLAS ``syrk`` fills one triangle only: half the
    flops of ``Zᵀ Z``, which is most of the fit's time. Each chunk is converted into one reused
    float64 buffer (numpy, single-threaded: no thread-pool barriers per elementwise step).
    """

    N, m = h.shape[:2]
    p = 3 * (m + o.shape[1])
    flat_mean = mean.reshape(p)
    scatter = np.zeros((p, p), order="F")
    buf = np.empty((min(chunk, N), p))
    for s in range(0, N, chunk):
        y = buf[: min(chunk, N - s)]
        y[:, : 3 * m] = h[s : s + chunk].reshape(len(y), 3 * m)
        y[:, 3 * m :] = o[s : s + chunk].reshape(len(y), p - 3 * m)
        y -= flat_mean
        # y is C-ordered (c, p), so y.T is a Fortran (p, c) matrix A: syrk's A Aᵀ = yᵀ y, no copy.
        scatter = dsyrk(1.0, y.T, beta=1.0, c=scatter, trans=0, lower=0, overwrite_c=1)
    return scatter


def _top_eigenpairs(C: np.ndarray, m: int, k: int) -> tuple[Tensor, Tensor]:
    """Largest k eigenpairs of the whitened scatter ``S = G^{1/2} C G^{1/2}``: values (k,), vectors (k, p).

    C: (p, p) anchor scatter, upper triangle filled, Fortran order; p = 3(m + n). ``S`` is never formed
    for ARPACK (scipy), which needs only products ``S v = G^{1/2} C G^{1/2} v`` (a symmetric BLAS product
    plus two closed-form O(p) whitenings) and O(p·k) workspace; for k close to p a full eigh of the
    explicit ``S`` is used.
    """

    p = C.shape[0]

    def whiten(v: np.ndarray) -> np.ndarray:  # G^{1/2} on the columns of a (p, c) array
        y = torch.from_numpy(np.ascontiguousarray(v.T)).reshape(-1, p // 3, 3)
        return gram_power(y, m, 0.5).reshape(-1, p).T.numpy()

    if k >= p // 2:
        full = np.triu(C) + np.triu(C, 1).T
        S = whiten(whiten(full).T)
        evals, evecs = np.linalg.eigh((S + S.T) / 2)
        return (
            torch.from_numpy(evals[::-1][:k].copy()).clamp_min(0.0),
            torch.from_numpy(evecs[:, ::-1][:, :k].T.copy()),
        )

    def matvec(v: np.ndarray) -> np.ndarray:
        return whiten(dsymv(1.0, C, whiten(v.reshape(p, 1))[:, 0], lower=0)[:, None])[:, 0]

    op = LinearOperator((p, p), matvec=matvec, dtype=np.float64)
    # A fixed, seeded start vector (deterministic results); a constant one would lie in G's null space.
    v0 = np.random.default_rng(0).standard_normal(p)
    # ARPACK's steps are vector-sized BLAS calls: thread start-up and barriers cost more than they save
    # (3-5x slower with two threads on a busy 2-core machine), so BLAS runs single-threaded here.
    with threadpool_limits(limits=1, user_api="blas"):
        vals, vecs = eigsh(op, k=k, which="LA", v0=v0, tol=0.0)
    order = np.argsort(vals)[::-1]
    return torch.from_numpy(vals[order].copy()).clamp_min(0.0), torch.from_numpy(vecs[:, order].T.copy())


@dataclass(frozen=True)
class LatentSpace:
    """Per-object latent spaces sharing one set of body anchors.

    * ``object_names``: O names, in label order;
    * ``body_anchor_indices`` (m,) int64 vertex indices into the body mesh (part-major);
    * ``object_anchor_indices`` (O, n) int64 vertex indices into each centred template (−1 if sampled
      off-vertex), ``object_anchors`` (O, n, 3) their centred-template positions, metres;
    * ``mean`` (O, m + n, 3), ``components`` (O, k, m + n, 3), ``explained_variance`` (O, k), float64;
    * ``body_model``: the body model the anchors index ('anny', 'smplh', …); ``meta``: free JSON (config).
    """

    object_names: tuple[str, ...]
    body_anchor_indices: Tensor
    object_anchor_indices: Tensor
    object_anchors: Tensor
    mean: Tensor
    components: Tensor
    explained_variance: Tensor
    body_model: str
    meta: dict

    @property
    def m(self) -> int:
        return int(self.body_anchor_indices.shape[0])

    @property
    def n(self) -> int:
        return int(self.object_anchor_indices.shape[1])

    @property
    def k(self) -> int:
        return int(self.components.shape[1])

    def label(self, name: str) -> int:
        """Index of an object name; unknown names raise with the valid ones listed."""
        try:
            return self.object_names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown object {name!r}; this latent space has {list(self.object_names)}"
            ) from None

    # --- encode / decode -------------------------------------------------------------------------------

    def _gather(self, labels: Tensor, dtype) -> tuple[Tensor, Tensor]:
        labels = torch.as_tensor(labels, dtype=torch.long)
        return self.mean[labels].to(dtype), self.components[labels].to(dtype)

    def encode(self, h: Tensor, o: Tensor, labels: Tensor) -> Tensor:
        """γ (B, k) from body anchors h (B, m, 3), object anchors o (B, n, 3), object labels (B,)."""
        mean, comps = self._gather(labels, h.dtype)
        gy = gram_apply(stack_anchors(h, o) - mean, self.m)
        return torch.einsum("bkac,bac->bk", comps, gy)

    def encode_offsets(self, offsets: Tensor, labels: Tensor) -> Tensor:
        """γ (B, k) from dense offsets (B, m, n, 3) (e.g. official data): ``γ = Aᵀ Dᵀ (x − μ)``."""
        mean, comps = self._gather(labels, offsets.dtype)
        v = difference_adjoint(offsets - materialise_offsets(mean, self.m))
        return torch.einsum("bkac,bac->bk", comps, v)

    def decode(self, gamma: Tensor, labels: Tensor) -> Tensor:
        """Anchors ŷ (B, m + n, 3) whose offsets ``D ŷ`` are the decoded offsets of γ (B, k)."""
        mean, comps = self._gather(labels, gamma.dtype)
        return mean + torch.einsum("bk,bkac->bac", gamma, comps)

    def decode_offsets(self, gamma: Tensor, labels: Tensor) -> Tensor:
        """Dense decoded offsets (B, m, n, 3). O(m·n) memory: for interop and tests."""
        return materialise_offsets(self.decode(gamma, labels), self.m)

    # --- persistence: safetensors, no pickle -------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write one ``.safetensors`` file atomically (:func:`hoi.io.atomic.atomic_path`)."""

        path = Path(path)
        tensors = {
            "body_anchor_indices": self.body_anchor_indices.to(torch.int64).contiguous(),
            "object_anchor_indices": self.object_anchor_indices.to(torch.int64).contiguous(),
            "object_anchors": self.object_anchors.double().contiguous(),
            "mean": self.mean.double().contiguous(),
            "components": self.components.double().contiguous(),
            "explained_variance": self.explained_variance.double().contiguous(),
        }
        header = {
            "format": "stackflow-suite/latent-space",
            "format_version": str(FORMAT_VERSION),
            "object_names": json.dumps(list(self.object_names)),
            "body_model": self.body_model,
            "meta": json.dumps(self.meta),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:  # fsynced, renamed; a failure leaves no temporary file
            safetensors.torch.save_file(tensors, str(tmp), metadata=header)

    @classmethod
    def load(cls, path: str | Path) -> LatentSpace:
        """Read a file written by :meth:`save`; any corruption raises :class:`LatentSpaceFormatError`."""

        path = Path(path)
        if not path.is_file():
            raise LatentSpaceFormatError(f"{path}: no such latent-space file")
        try:
            with safe_open(str(path), framework="pt") as f:
                header = f.metadata() or {}
                tensors = {key: f.get_tensor(key) for key in f.keys()}
        except Exception as err:  # safetensors raises several types for truncated/garbled files
            raise LatentSpaceFormatError(f"{path}: not a readable safetensors file ({err})") from err
        if header.get("format") != "stackflow-suite/latent-space":
            raise LatentSpaceFormatError(f"{path}: header field 'format' is {header.get('format')!r}")
        if header.get("format_version") != str(FORMAT_VERSION):
            raise LatentSpaceFormatError(
                f"{path}: format_version {header.get('format_version')!r}, this code reads {FORMAT_VERSION}"
            )
        fields = ("body_anchor_indices", "object_anchor_indices", "object_anchors", "mean", "components")
        for key in (*fields, "explained_variance"):
            if key not in tensors:
                raise LatentSpaceFormatError(f"{path}: missing tensor {key!r}")
        try:
            names = tuple(json.loads(header["object_names"]))
            meta = json.loads(header.get("meta", "{}"))
        except (KeyError, json.JSONDecodeError) as err:
            raise LatentSpaceFormatError(
                f"{path}: header field 'object_names'/'meta' is not valid JSON"
            ) from err
        space = cls(
            object_names=names,
            body_anchor_indices=tensors["body_anchor_indices"],
            object_anchor_indices=tensors["object_anchor_indices"],
            object_anchors=tensors["object_anchors"],
            mean=tensors["mean"],
            components=tensors["components"],
            explained_variance=tensors["explained_variance"],
            body_model=header.get("body_model", ""),
            meta=meta,
        )
        space.validate(source=str(path))
        return space

    def validate(self, source: str = "latent space") -> None:
        """Check that every field agrees in shape; raise :class:`LatentSpaceFormatError` naming the field."""
        O, m, n = len(self.object_names), self.m, self.n
        expect = {
            "object_anchor_indices": (O, n),
            "object_anchors": (O, n, 3),
            "mean": (O, m + n, 3),
            "components": (O, self.components.shape[1], m + n, 3),
            "explained_variance": (O, self.components.shape[1]),
        }
        for key, shape in expect.items():
            got = tuple(getattr(self, key).shape)
            if got != shape:
                raise LatentSpaceFormatError(f"{source}: field {key!r} has shape {got}, expected {shape}")
        for key in ("object_anchors", "mean", "components", "explained_variance"):
            if not torch.isfinite(getattr(self, key)).all():
                raise LatentSpaceFormatError(f"{source}: field {key!r} contains NaN or inf")
