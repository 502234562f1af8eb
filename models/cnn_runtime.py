"""The weight-class CNN without PyTorch: its verified checkpoint read by NumPy, its forward pass in NumPy.

Importing PyTorch costs a process 2-3 s and about 300 MB of resident memory on a 2-core
companion board; classifying one photo with this network (:class:`models.cnn.BoxCnn`: one 5x5
convolution, ReLU, 8x8 max-pooling, one fully connected layer; optionally a second convolution
block) costs a few milliseconds. A
campaign classifies every sample's photo in its parent process, which then never imports
PyTorch on cached plans.

The checkpoint is the one :func:`models.checkpoint.load_checkpoint` reads (``cnn.pt`` with its
card ``cnn.json``, the same sha256, format and tensor-shape checks), parsed as what ``torch.save``
writes: a zip holding a pickled dict of tensors and one raw little-endian file per storage. Only
those records are accepted (:class:`_TensorUnpickler`); anything else in the pickle is refused.

The forward pass is the network's, in float32; its probabilities agree with PyTorch's to about
1e-6 (summation order), tested on rendered and decoded photos.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["CnnRuntime", "read_tensor_file"]

#: ``torch.save`` storage types this reader accepts, and their NumPy dtypes.
_STORAGE_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32}


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_: Any) -> np.ndarray:
    """The tensor a pickle record describes (a copy of its view on the storage)."""
    if not size:
        return storage[offset:offset + 1].reshape(()).copy()
    span = 1 + sum((n - 1) * s for n, s in zip(size, stride))
    if offset < 0 or offset + span > storage.size:
        raise ValueError("a tensor lies outside its storage")
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                           strides=tuple(s * storage.itemsize for s in stride))
    return np.ascontiguousarray(view)


class _TensorUnpickler(pickle.Unpickler):
    """Unpickles a ``torch.save`` dict of tensors and nothing else."""

    def __init__(self, fh: Any, archive: zipfile.ZipFile, prefix: str) -> None:
        super().__init__(fh)
        self._archive, self._prefix = archive, prefix

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return name
        if module == "collections" and name == "OrderedDict":
            return dict
        raise pickle.UnpicklingError(f"{module}.{name} is not part of a tensor checkpoint")

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and pid[1] in _STORAGE_DTYPES):
            raise pickle.UnpicklingError("unknown persistent record in the checkpoint")
        _, kind, key, _location, numel = pid
        raw = self._archive.read(f"{self._prefix}data/{key}")
        data = np.frombuffer(raw, dtype=np.dtype(_STORAGE_DTYPES[kind]).newbyteorder("<"))
        if data.size < int(numel):
            raise pickle.UnpicklingError(f"storage {key} is truncated")
        return data.astype(data.dtype.newbyteorder("="), copy=False)


def read_tensor_file(path: str | Path) -> dict[str, np.ndarray]:
    """The dict of tensors in a ``torch.save`` file, as NumPy arrays (no PyTorch needed).

    Raises
    ------
    ValueError
        If the file is not a zip written by ``torch.save`` holding a dict of tensors (legacy,
        big-endian or other pickled objects included).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            pkl = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(pkl) != 1:
                raise ValueError("no single data.pkl record")
            prefix = pkl[0][: -len("data.pkl")]
            order = f"{prefix}byteorder"
            if order in archive.namelist() and archive.read(order).strip() != b"little":
                raise ValueError("big-endian tensors")
            with archive.open(pkl[0]) as fh:
                state = _TensorUnpickler(fh, archive, prefix).load()
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError, TypeError, OSError) as exc:
        raise ValueError(f"{path} is not a tensor checkpoint ({exc})") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, np.ndarray)
                                              for k, v in state.items()):
        raise ValueError(f"{path} is not a dict of tensors")
    return state


class CnnRuntime:
    """:class:`models.cnn.BoxCnn`'s forward pass in NumPy, from its tensors and model card.

    Parameters
    ----------
    state : mapping of str to numpy.ndarray
        ``conv.weight`` ``(C, 3, k, k)``, ``conv.bias`` ``(C,)``, with a second block
        ``conv2.weight`` ``(C2, C, k2, k2)`` and ``conv2.bias`` ``(C2,)``, then ``fc.weight``
        ``(n, C_last * s * s)``, ``fc.bias`` ``(n,)`` (the checkpoint's tensors).
    config : mapping
        The card's ``config`` (``kernel_px``, ``pool_px``, ``input_px`` and, for a second block,
        ``conv2_channels``, ``conv2_kernel_px``, ``pool2_px``, as :class:`models.cnn.CnnConfig`;
        missing keys take that class's defaults).
    flip_average : bool, default False
        Average the probabilities over :data:`models.image.FLIP_VIEWS` of each input (the card's
        ``inference.flip_average``: a checkpoint trained and selected that way).

    Raises
    ------
    ValueError
        If the tensors do not fit that architecture.
    """

    def __init__(self, state: dict[str, np.ndarray], config: dict[str, Any], flip_average: bool = False) -> None:
        try:
            k, pool, side = int(config.get("kernel_px", 5)), int(config.get("pool_px", 8)), int(config.get("input_px", 64))
            c2 = int(config.get("conv2_channels", 0))
            k2, pool2 = int(config.get("conv2_kernel_px", 3)), int(config.get("pool2_px", 2))
            cw, cb = (np.asarray(state[n], np.float32) for n in ("conv.weight", "conv.bias"))
            fw, fb = (np.asarray(state[n], np.float32) for n in ("fc.weight", "fc.bias"))
            blocks = [(cw, cb, k, pool)]
            if c2:
                blocks.append((*(np.asarray(state[n], np.float32) for n in ("conv2.weight", "conv2.bias")), k2, pool2))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"the CNN's tensors or card are incomplete ({exc})") from None
        c_in, s = 3, side
        for w, b, kk, pp in blocks:
            c = w.shape[0]
            if w.shape != (c, c_in, kk, kk) or b.shape != (c,) or pp < 1 or s % pp:
                raise ValueError("the CNN's tensors do not fit its card's architecture")
            c_in, s = c, s // pp
        if fw.shape[1:] != (c_in * s * s,) or fb.shape != fw.shape[:1]:
            raise ValueError("the CNN's tensors do not fit its card's architecture")
        self.input_px = side
        self.flip_average = bool(flip_average)
        # per block: weights (C_in k k, C_out), rows ordered (channel, row, column); bias; kernel; pool
        self._blocks = [(w.reshape(w.shape[0], -1).T.copy(), b, kk, pp) for w, b, kk, pp in blocks]
        self._fw, self._fb = fw.T.copy(), fb
        # the first block's four flipped kernels and their biases (:meth:`_first_block_views`), made on first use
        self._flipped: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_classes(self) -> int:
        """Number of output classes."""
        return int(self._fb.size)

    def probabilities(self, batch: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """Softmax probabilities ``(batch, n_classes)`` for preprocessed inputs ``(batch, 3, H, W)``
        (or one ``(3, H, W)``), as :func:`models.cnn.predict_proba`."""
        x = np.asarray(batch, dtype=np.float32)
        if x.ndim == 3:
            x = x[None]
        side = self.input_px
        if x.shape[1:] != (3, side, side):
            raise ValueError(f"inputs must be (batch, 3, {side}, {side}), got {x.shape}")
        h = x.transpose(0, 2, 3, 1)                                                          # (n, H, W, C)
        if self.flip_average:
            from models.image import average_views

            return average_views(self._forward(self._first_block_views(h)), x.shape[0])
        w, b, k, pool = self._blocks[0]
        return self._forward(_conv_relu_pool(h, w, b, k, pool))

    def _first_block_views(self, h: np.ndarray) -> np.ndarray:
        """The first block's output for the :data:`models.image.FLIP_VIEWS` of inputs ``(n, H, W, C)``,
        view-major ``(4 n, H', W', C')`` as :func:`models.image.flip_views` orders them.

        A convolution of a flipped image is the flipped convolution, with the flipped kernel, of
        the image ('same' padding, odd kernel); max-pooling over windows that tile the map, the
        bias and the ReLU commute with the flip. So one im2col of the photo and one matrix product
        with the four flipped kernels give all four views (the photo's columns are built once, not
        four times)."""
        w, b, k, pool = self._blocks[0]
        c_out = w.shape[1]
        if self._flipped is None:
            kern = w.reshape(w.shape[0] // (k * k), k, k, c_out)
            flipped = np.concatenate([kern, kern[:, :, ::-1], kern[:, ::-1, :], kern[:, ::-1, ::-1]], axis=3)
            self._flipped = (np.ascontiguousarray(flipped.reshape(w.shape[0], 4 * c_out)), np.tile(b, 4))
        pooled = _conv_relu_pool(h, *self._flipped, k, pool)                                # (n, H', W', 4 C')
        views = [pooled[..., v * c_out:(v + 1) * c_out] for v in range(4)]
        # back to each view's own orientation: identity, horizontal, vertical, both
        return np.ascontiguousarray(np.concatenate([views[0], views[1][:, :, ::-1], views[2][:, ::-1, :],
                                                    views[3][:, ::-1, ::-1]]))

    def _forward(self, h: np.ndarray) -> np.ndarray:
        """Softmax probabilities from the first block's output ``(n, H', W', C)`` (float32)."""
        n = h.shape[0]
        for w, b, k, pool in self._blocks[1:]:
            h = _conv_relu_pool(h, w, b, k, pool)
        c, s = h.shape[3], h.shape[1]
        logits = h.transpose(0, 3, 1, 2).reshape(n, c * s * s) @ self._fw + self._fb          # torch.flatten order
        logits -= logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)


def _conv_relu_pool(h: np.ndarray, w: np.ndarray, b: np.ndarray, k: int, pool: int) -> np.ndarray:
    """One block: 'same' convolution, ReLU, max-pooling, on feature maps ``(n, H, W, C_in)``.

    Parameters
    ----------
    h : numpy.ndarray
        ``float32`` ``(n, H, W, C_in)``; ``H`` and ``W`` divisible by ``pool``.
    w : numpy.ndarray
        ``(C_in k k, C_out)``, rows ordered (channel, row, column).
    b : numpy.ndarray
        ``(C_out,)`` bias.
    k : int
        Odd kernel side (px).
    pool : int
        Pooling window and stride (px, >= 1).

    Returns
    -------
    numpy.ndarray
        ``(n, H // pool, W // pool, C_out)``.
    """
    n, side_h, side_w, c_in = h.shape
    p = k // 2
    padded = np.pad(h, ((0, 0), (p, p), (p, p), (0, 0)))
    windows = np.lib.stride_tricks.sliding_window_view(padded, (k, k), axis=(1, 2))       # (n, H, W, C_in, k, k)
    cols = windows.reshape(n * side_h * side_w, c_in * k * k)
    conv = cols @ w                                                                          # (n H W, C_out)
    c = conv.shape[1]
    # pool first, in two passes (rows, then columns): the bias and the ReLU are monotonic per channel,
    # so they commute with the max and are applied to the pooled map, pool^2 times fewer values
    rows = conv.reshape(n * (side_h // pool), pool, side_w * c).max(axis=1)
    pooled = rows.reshape(n, side_h // pool, side_w // pool, pool, c).max(axis=3)
    pooled += b
    return np.maximum(pooled, 0.0, out=pooled)
