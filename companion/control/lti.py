"""Discrete linear state-space systems: the small part of a control toolbox the plan needs.

Pure math, no I/O. :mod:`companion.control.learning` builds the nominal tracking loop and the
error system from these blocks and :mod:`companion.control.certificate` takes the H-infinity
norm here; python-control is not imported on that path (importing it, with the scipy.signal,
scipy.stats and matplotlib it pulls in, cost a first campaign about 1.5 s of CPU in the parent
process). The tests check every function here against python-control's ``interconnect``,
``frequency_response`` and ``linfnorm``.

* :class:`StateSpace`: ``x(k+1) = A x(k) + B u(k)``, ``y(k) = C x(k) + D u(k)`` at sample time
  ``dt`` (s), with optional signal names.
* :func:`interconnect`: blocks joined by signal name (an input named like another block's output
  reads it; summing junctions are static blocks, :func:`summing_junction`).
* :meth:`StateSpace.frequency_response`: ``C (zI - A)^-1 B + D`` on the unit circle by Laub's
  Hessenberg method (slycot ``tb05ad``), the evaluation python-control uses.
* :func:`hinf_norm_slycot`: ``||sys||_inf`` by slycot ``ab13dd``.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
# At import, so that a thread-pool limit entered later (threadpoolctl) covers slycot's own OpenBLAS:
# with its default threads ab13dd took 3-4 times longer on two cores (0.04 against 0.014 s).
import slycot

__all__ = ["DigestMemo", "StateSpace", "digest", "hinf_norm_slycot", "interconnect", "ss", "summing_junction"]


@dataclass(frozen=True, eq=False)
class StateSpace:
    """A discrete linear time-invariant system.

    Attributes
    ----------
    A, B, C, D : numpy.ndarray
        ``(n, n)``, ``(n, m)``, ``(p, n)``, ``(p, m)`` matrices (units of the signals they map).
    dt : float
        Sample time, s (> 0).
    inputs, outputs : tuple of str
        Signal names (``u0..``, ``y0..`` unless given), used by :func:`interconnect`.
    name : str
        Label for messages.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    name: str = ""

    @property
    def nstates(self) -> int:
        """Number of states ``n``."""
        return self.A.shape[0]

    @property
    def ninputs(self) -> int:
        """Number of inputs ``m``."""
        return self.B.shape[1]

    @property
    def noutputs(self) -> int:
        """Number of outputs ``p``."""
        return self.C.shape[0]

    def response_at(self, z: Any) -> np.ndarray:
        """``C (zI - A)^-1 B + D`` at the complex points ``z`` (1-D): ``(p, m, len(z))``, complex."""
        x = np.atleast_1d(np.asarray(z, dtype=complex)).reshape(-1)
        n, m, p = self.nstates, self.ninputs, self.noutputs
        d = self.D[:, :, None]
        if n == 0:
            return np.broadcast_to(d, (p, m, x.size)).astype(complex)
        if n == 1:
            with np.errstate(divide="ignore", invalid="ignore"):
                return self.C[:, :, None] / (x - self.A[0, 0]) * self.B[:, :, None] + d
        out = np.empty((p, m, x.size), dtype=complex)
        # The first call reduces A to upper Hessenberg form; the others reuse it.
        at, bt, ct, g0, _, _ = slycot.tb05ad(n, m, p, x[0], self.A, self.B, self.C, job="NG")
        out[:, :, 0] = g0 + self.D
        for k in range(1, x.size):
            out[:, :, k] = slycot.tb05ad(n, m, p, x[k], at, bt, ct, job="NH")[0] + self.D
        return out

    def frequency_response(self, omega_rad: Any) -> np.ndarray:
        """The response at ``z = exp(j omega)``, ``omega`` in rad per sample: ``(p, m, len(omega))``."""
        return self.response_at(np.exp(1j * np.asarray(omega_rad, dtype=float).reshape(-1)))

    def __call__(self, z: complex) -> complex | np.ndarray:
        """The transfer function at one point ``z``: a complex number for a SISO system, else ``(p, m)``."""
        g = self.response_at(np.array([z]))[:, :, 0]
        return complex(g[0, 0]) if g.shape == (1, 1) else g

    def dcgain(self) -> complex | np.ndarray:
        """The transfer function at ``z = 1``."""
        return self(1.0)

    def subsystem(self, inputs: Sequence[int], outputs: Sequence[int], *, name: str = "") -> "StateSpace":
        """The same states with the inputs and outputs of the given indices only."""
        i, o = list(inputs), list(outputs)
        return StateSpace(self.A, self.B[:, i], self.C[o, :], self.D[np.ix_(o, i)], self.dt,
                          tuple(self.inputs[k] for k in i), tuple(self.outputs[k] for k in o), name or self.name)

    def renamed(self, *, inputs: Sequence[str] | None = None, outputs: Sequence[str] | None = None,
                name: str | None = None) -> "StateSpace":
        """The same system with other signal names."""
        return ss(self.A, self.B, self.C, self.D, self.dt, inputs=self.inputs if inputs is None else inputs,
                  outputs=self.outputs if outputs is None else outputs, name=self.name if name is None else name)


def ss(a: Any, b: Any, c: Any, d: Any, dt: float, *, inputs: Sequence[str] | None = None,
       outputs: Sequence[str] | None = None, name: str = "") -> StateSpace:
    """A :class:`StateSpace` from array-likes (an empty ``A`` is a static gain ``D``).

    Raises
    ------
    ValueError
        If the shapes are inconsistent, the names do not match them, or ``dt`` is not > 0.
    """
    d2 = np.atleast_2d(np.asarray(d, dtype=float))
    a2 = np.asarray(a, dtype=float)
    n = 0 if a2.size == 0 else int(math.isqrt(a2.size))
    a2 = a2.reshape(n, n)
    b2 = np.asarray(b, dtype=float).reshape(n, -1) if n else np.zeros((0, d2.shape[1]))
    c2 = np.asarray(c, dtype=float).reshape(-1, n) if n else np.zeros((d2.shape[0], 0))
    if b2.shape[1] != d2.shape[1] or c2.shape[0] != d2.shape[0]:
        raise ValueError(f"{name}: inconsistent shapes A{a2.shape} B{b2.shape} C{c2.shape} D{d2.shape}")
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"{name}: sample time must be > 0 s, got {dt!r}")
    ins = tuple(inputs) if inputs is not None else tuple(f"u{i}" for i in range(d2.shape[1]))
    outs = tuple(outputs) if outputs is not None else tuple(f"y{i}" for i in range(d2.shape[0]))
    if len(ins) != d2.shape[1] or len(outs) != d2.shape[0]:
        raise ValueError(f"{name}: {len(ins)} input and {len(outs)} output names for D{d2.shape}")
    return StateSpace(a2, b2, c2, d2, float(dt), ins, outs, name)


def summing_junction(terms: Sequence[str], output: str, dt: float, *, name: str = "") -> StateSpace:
    """A static block ``output = sum of terms``; a term ``"-x"`` is subtracted."""
    signs = [-1.0 if t.startswith("-") else 1.0 for t in terms]
    return ss(np.zeros((0, 0)), None, None, [signs], dt, inputs=[t.lstrip("-") for t in terms], outputs=[output],
              name=name)


def interconnect(blocks: Sequence[StateSpace], inputs: Sequence[str], outputs: Sequence[str]) -> StateSpace:
    """Join ``blocks`` by signal name: every block input reads the block output of the same name
    (if any) plus the external input of the same name (if listed in ``inputs``).

    The states are the blocks' in their order. With ``y = C x + D u`` and ``u = K y + W w`` stacked
    over the blocks, ``y = (I - D K)^-1 (C x + D W w)``.

    Parameters
    ----------
    blocks : sequence of StateSpace
        The blocks, one sample time; a signal name may be the output of one block only.
    inputs, outputs : sequence of str
        External inputs (block-input names) and outputs (block-output names) of the result.

    Raises
    ------
    ValueError
        For mixed sample times, a signal produced twice, an unknown output, or an algebraic loop
        without a solution.
    """
    dt = blocks[0].dt
    if any(not math.isclose(b.dt, dt, rel_tol=1e-12) for b in blocks):
        raise ValueError("interconnect: blocks of different sample times")
    a = _block_diag([b.A for b in blocks])
    b_ = _block_diag([b.B for b in blocks])
    c = _block_diag([b.C for b in blocks])
    d = _block_diag([b.D for b in blocks])
    in_names = [s for blk in blocks for s in blk.inputs]
    out_names = [s for blk in blocks for s in blk.outputs]
    if len(set(out_names)) != len(out_names):
        raise ValueError(f"interconnect: a signal is produced by two blocks ({out_names})")
    k = np.array([[1.0 if i == o else 0.0 for o in out_names] for i in in_names]).reshape(len(in_names), -1)
    w = np.array([[1.0 if i == e else 0.0 for e in inputs] for i in in_names]).reshape(len(in_names), -1)
    unknown = [o for o in outputs if o not in out_names]
    if unknown:
        raise ValueError(f"interconnect: unknown outputs {unknown}")
    sel = np.array([[1.0 if o == s else 0.0 for s in out_names] for o in outputs])
    loop = np.eye(len(out_names)) - d @ k
    try:
        m_c, m_dw = np.linalg.solve(loop, c), np.linalg.solve(loop, d @ w)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"interconnect: algebraic loop without a solution ({exc})") from None
    bk = b_ @ k
    return StateSpace(a + bk @ m_c, b_ @ w + bk @ m_dw, sel @ m_c, sel @ m_dw, dt, tuple(inputs), tuple(outputs))


def _block_diag(mats: Sequence[np.ndarray]) -> np.ndarray:
    rows, cols = sum(m.shape[0] for m in mats), sum(m.shape[1] for m in mats)
    out = np.zeros((rows, cols))
    i = j = 0
    for m in mats:
        out[i:i + m.shape[0], j:j + m.shape[1]] = m
        i, j = i + m.shape[0], j + m.shape[1]
    return out


def hinf_norm_slycot(sys: StateSpace, tol: float = 1e-10) -> tuple[float, float]:
    """``(||sys||_inf, peak frequency in rad/sample)`` by slycot ``ab13dd`` (the L-infinity norm;
    equal to the H-infinity norm for a stable ``sys``). Raises slycot's errors as they are."""
    n, m, p = sys.nstates, sys.ninputs, sys.noutputs
    if n == 0:
        return float(np.linalg.svd(sys.D, compute_uv=False)[0]), 0.0
    jobd = "Z" if not np.any(sys.D) else "D"
    gpeak, fpeak = slycot.ab13dd("D", "I", "S", jobd, n, m, p, sys.A.copy(), np.eye(n), sys.B.copy(), sys.C.copy(),
                          sys.D.copy(), tol)
    return float(gpeak), float(fpeak)


class DigestMemo:
    """Results already computed in this process, keyed by a :func:`digest`; bounded, the least
    recently used dropped first. The values are shared, so they must be immutable (frozen
    dataclasses, tuples, read-only arrays).

    Parameters
    ----------
    max_items : int
        Entries kept, default 32, >= 1.
    """

    def __init__(self, max_items: int = 32) -> None:
        if not (isinstance(max_items, int) and max_items >= 1):
            raise ValueError(f"max_items must be an integer >= 1, got {max_items!r}")
        self.max_items = max_items
        self._items: OrderedDict[bytes, Any] = OrderedDict()

    def get(self, key: bytes) -> Any | None:
        """The value stored under ``key``, or None."""
        value = self._items.get(key)
        if value is not None:
            self._items.move_to_end(key)
        return value

    def put(self, key: bytes, value: Any) -> Any:
        """Store ``value`` under ``key`` and return it."""
        self._items[key] = value
        self._items.move_to_end(key)
        if len(self._items) > self.max_items:
            self._items.popitem(last=False)
        return value


def digest(*items: Any) -> bytes:
    """SHA-256 of arrays (their bytes and shapes), systems (their matrices and sample time) and
    other values (their ``repr``): a key for memoising results that depend on them only."""
    h = hashlib.sha256()
    for it in items:
        if isinstance(it, StateSpace):
            for mat in (it.A, it.B, it.C, it.D):
                h.update(repr(mat.shape).encode())
                h.update(np.ascontiguousarray(mat).tobytes())
            h.update(repr(it.dt).encode())
        elif isinstance(it, np.ndarray):
            h.update(repr((it.dtype.str, it.shape)).encode())
            h.update(np.ascontiguousarray(it).tobytes())
        else:
            h.update(repr(it).encode())
    return h.digest()
