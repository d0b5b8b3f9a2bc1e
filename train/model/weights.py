"""Weights into a module, strictly, with a short report of what does not fit: the keys missing, the keys
unexpected and the shapes that differ, a few of each by name and the count (torch's own message lists every
key over many lines, kilobytes for a model of another size)."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor, nn

__all__ = ["load_error", "load_weights", "mismatch"]

SHOWN = 3  # keys named per kind; the rest are counted


def _listed(keys: list[str], shown: int) -> str:
    more = f", … ({len(keys)} in all)" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def load_error(err: BaseException) -> str:
    """What ``torch.load`` says is wrong with a file, on one line: for a file ``weights_only`` refuses, the
    unpickler's own complaint without torch's paragraph about trusting sources."""
    text = " ".join(str(err).split())
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split(" Check the documentation", 1)[0].strip()
        return f"weights_only refuses it: {text}"
    return text if len(text) <= 240 else text[:240] + " …"


def mismatch(own: Mapping[str, Tensor], given: Mapping[str, Tensor], *, shown: int = SHOWN) -> str:
    """How ``given`` (a state dict) fails to fit ``own`` (the module's), on one line; ``""`` if it fits."""
    missing = sorted(set(own) - set(given))
    unexpected = sorted(set(given) - set(own))
    wrong = sorted(k for k in set(own) & set(given) if tuple(own[k].shape) != tuple(given[k].shape))
    parts = [f"{len(missing)} missing ({_listed(missing, shown)})"] if missing else []
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected ({_listed(unexpected, shown)})")
    if wrong:
        shapes = [f"{k} {tuple(given[k].shape)} for {tuple(own[k].shape)}" for k in wrong]
        parts.append(f"{len(wrong)} of another shape ({_listed(shapes, shown)})")
    return "; ".join(parts)


def load_weights(module: nn.Module, state: Mapping[str, Tensor], *, source: str, advice: str = "") -> None:
    """``module.load_state_dict(state)``, strict; a state that does not fit raises ValueError naming
    ``source`` (the file), the keys as :func:`mismatch` lists them, then ``advice`` (what to do)."""
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{source}: the weights are not a state dict (a mapping of names to tensors)")
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        what = mismatch(module.state_dict(), state) or " ".join(str(err).split())[:300]
        tail = f"; {advice}" if advice else ""
        raise ValueError(f"{source}: the model does not fit its weights: {what}{tail}") from err
