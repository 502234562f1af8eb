"""Saving and verified loading of network checkpoints with their JSON model cards.

A checkpoint is ``NAME.pt`` (a plain dict of tensors saved by ``torch.save``; loaded only with
``weights_only=True``, never as an arbitrary pickle) next to ``NAME.json`` (the model card). The
card records the architecture (``config``), the tensor shapes, and the file's sha256 hash;
:func:`load_checkpoint` checks all three and says exactly what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

if TYPE_CHECKING:  # torch is imported where a checkpoint is read or written, not to name the error
    import torch

__all__ = ["CheckpointError", "WEIGHTS_DIR", "file_sha256", "load_checkpoint", "load_checkpoint_arrays", "load_into",
           "save_checkpoint"]

log = logging.getLogger(__name__)

#: Where the shipped checkpoints live.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: Checkpoint layout version written to and required from cards.
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint or its card is missing, corrupt, or does not match the network."""


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(module: torch.nn.Module, out_dir: str | Path, name: str, card: Mapping[str, Any]) -> Path:
    """Write ``out_dir/name.pt`` and ``out_dir/name.json``; returns the card path.

    The card gets ``format_version``, ``tensor_shapes``, ``file`` and ``sha256`` added.
    """
    import torch

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    pt_path = out / f"{name}.pt"
    torch.save(state, pt_path)
    full = dict(card)
    full.update(
        format_version=FORMAT_VERSION,
        file=pt_path.name,
        sha256=file_sha256(pt_path),
        size_bytes=pt_path.stat().st_size,
        tensor_shapes={k: list(v.shape) for k, v in state.items()},
    )
    card_path = out / f"{name}.json"
    card_path.write_text(json.dumps(full, indent=2) + "\n")
    return card_path


def load_checkpoint(weights_dir: str | Path | None, name: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read and verify ``name.pt`` against ``name.json`` in ``weights_dir`` (default: shipped).

    Returns
    -------
    (state_dict, card)

    Raises
    ------
    CheckpointError
        Missing card or weights, unreadable card, hash mismatch (corrupt or replaced file), a file
        that is not a plain tensor dict, or tensor names/shapes different from the card's.
    """
    pt_path, card, shapes = _verified_file(weights_dir, name)
    import torch

    try:
        state = torch.load(pt_path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for bad files; all mean "unreadable"
        raise CheckpointError(f"{name} checkpoint: {pt_path} cannot be read as tensors ({type(exc).__name__})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{name} checkpoint: {pt_path} is not a dict of tensors")
    _check_shapes(name, {k: tuple(v.shape) for k, v in state.items()}, shapes)
    return state, card


def load_checkpoint_arrays(weights_dir: str | Path | None, name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """:func:`load_checkpoint` without PyTorch: the same checks, the tensors as NumPy arrays
    (:func:`models.cnn_runtime.read_tensor_file`).

    Raises
    ------
    CheckpointError
        As :func:`load_checkpoint`.
    """
    from models.cnn_runtime import read_tensor_file

    pt_path, card, shapes = _verified_file(weights_dir, name)
    try:
        state = read_tensor_file(pt_path)
    except ValueError as exc:
        raise CheckpointError(f"{name} checkpoint: {exc}") from None
    _check_shapes(name, {k: tuple(v.shape) for k, v in state.items()}, shapes)
    return state, card


def _verified_file(weights_dir: str | Path | None, name: str) -> tuple[Path, dict[str, Any], dict[str, tuple]]:
    """``(weights path, card, tensor shapes of the card)`` once the card is read and the file's hash checked."""
    directory = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    card_path, pt_path = directory / f"{name}.json", directory / f"{name}.pt"
    if not card_path.is_file():
        raise CheckpointError(f"{name} checkpoint: model card {card_path} is missing")
    try:
        card = json.loads(card_path.read_text())
        expected_hash = str(card["sha256"])
        shapes = {str(k): tuple(int(d) for d in v) for k, v in card["tensor_shapes"].items()}
        version = int(card.get("format_version", -1))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{name} checkpoint: model card {card_path} is unreadable ({exc})") from None
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{name} checkpoint: card format {version}, this build reads {FORMAT_VERSION}")
    if not pt_path.is_file():
        raise CheckpointError(f"{name} checkpoint: weights file {pt_path} is missing")
    actual_hash = file_sha256(pt_path)
    if actual_hash != expected_hash:
        raise CheckpointError(
            f"{name} checkpoint: {pt_path} is corrupt or was replaced (sha256 {actual_hash[:12]}..., "
            f"card says {expected_hash[:12]}...)"
        )
    return pt_path, card, shapes


def _check_shapes(name: str, got: dict[str, tuple], shapes: dict[str, tuple]) -> None:
    if got != shapes:
        missing = sorted(set(shapes) - set(got))
        extra = sorted(set(got) - set(shapes))
        wrong = sorted(k for k in set(got) & set(shapes) if got[k] != shapes[k])
        raise CheckpointError(
            f"{name} checkpoint: tensors do not match the card (missing {missing}, unexpected {extra}, "
            f"wrong shape {[(k, got[k], shapes[k]) for k in wrong]})"
        )


def load_into(module: torch.nn.Module, state: Mapping[str, torch.Tensor], name: str) -> None:
    """``module.load_state_dict(state)`` with a :class:`CheckpointError` on any mismatch."""
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if expected != got:
        wrong = sorted(k for k in set(expected) | set(got) if expected.get(k) != got.get(k))
        raise CheckpointError(
            f"{name} checkpoint does not fit the network: "
            + ", ".join(f"{k}: file {got.get(k)} vs network {expected.get(k)}" for k in wrong)
        )
    module.load_state_dict(state)
    module.eval()
