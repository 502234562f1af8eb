"""Feed-forward plans kept on disk between campaigns.

A campaign needs one certified plan per predicted class and filter kind; synthesising the five
classes' plans costs about 1.3 CPU-seconds (the imports and one linear programme shared by the
classes, then about 0.03 s per class; 4.4-5 s before December 2026), a third of a small campaign's
wall time. The plans depend only on what made them,
so they are kept in a cache folder keyed by a fingerprint of all of it:

* the perception checkpoints (the CNN's and the LSTM's weights and cards, by content),
* the source of the code that turns a class into a plan (every ``.py`` file of the ``companion``
  and ``models`` packages: any change of that code is a new fingerprint),
* the pipeline configuration the plans are designed on and the carry time,
* the versions of the numerical libraries (NumPy, SciPy, slycot, PyTorch).

A plan read back is therefore the plan the same code would synthesise now. Files are written
atomically (a concurrent campaign sees a whole file or none); a file that cannot be read (torn,
foreign, another format) is ignored with a warning and synthesised again. The cache is local
and trusted like a build folder (its files are pickles: do not point it at files from others).

Location: ``$COMPANION_CACHE_DIR/plans``, else ``$XDG_CACHE_HOME/companion/plans``, else
``~/.cache/companion/plans``; ``companion campaign --no-plan-cache`` turns it off.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["PlanCache", "default_cache_dir", "plan_fingerprint"]

_LOG = logging.getLogger(__name__)

#: Bumped when the file layout changes (older files are then ignored).
FORMAT = 1
#: The perception checkpoints a plan depends on (``companion.perception.predictor.Predictor.load``).
CHECKPOINT_FILES = ("cnn.pt", "cnn.json", "lstm.pt", "lstm.json")
_ROOT = Path(__file__).resolve().parent.parent


def default_cache_dir() -> Path:
    """The plan cache folder (module docstring, "Location")."""
    env = os.environ.get("COMPANION_CACHE_DIR")
    if env:
        return Path(env) / "plans"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "companion" / "plans"


def _update_with_tree(h: Any, folder: Path, pattern: str) -> None:
    for path in sorted(folder.rglob(pattern)):
        if path.is_file() and "__pycache__" not in path.parts:
            h.update(str(path.relative_to(folder)).encode())
            h.update(path.read_bytes())


def plan_fingerprint(weights_dir: Path | None, pipeline_config: Any, carry_s: float) -> str:
    """Hex digest of everything a plan depends on (module docstring)."""
    from importlib.metadata import PackageNotFoundError, version

    from models.checkpoint import WEIGHTS_DIR

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "absent"

    libraries = "; ".join(f"{name} {installed(name)}" for name in ("numpy", "scipy", "slycot", "torch"))
    h = hashlib.sha256()
    h.update(f"format {FORMAT}; {libraries}; carry {float(carry_s)!r}; config {pipeline_config!r}".encode())
    folder = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    for name in CHECKPOINT_FILES:  # what the predictor reads (a missing file: the load fails anyway)
        path = folder / name
        h.update(name.encode() + (path.read_bytes() if path.is_file() else b"absent"))
    for package in ("companion", "models"):
        _update_with_tree(h, _ROOT / package, "*.py")
    return h.hexdigest()


class PlanCache:
    """Plans on disk under one fingerprint.

    Parameters
    ----------
    folder : Path
        The cache folder (created on the first write).
    fingerprint : str
        :func:`plan_fingerprint` of the plans' context.
    """

    def __init__(self, folder: Path, fingerprint: str) -> None:
        self.folder = Path(folder)
        self.fingerprint = fingerprint
        #: Plans read back and written by this object.
        self.hits = self.writes = 0

    def _path(self, key: tuple) -> Path:
        digest = hashlib.sha256(f"{self.fingerprint} {key!r}".encode()).hexdigest()[:32]
        return self.folder / f"plan-{digest}.pkl"

    def get(self, key: tuple) -> Any | None:
        """The plan stored under ``key`` (a tuple of plain values), or None."""
        path = self._path(key)
        try:
            with path.open("rb") as f:
                doc = pickle.load(f)
        except (FileNotFoundError, NotADirectoryError):  # not cached (or no folder: put() says why)
            return None
        except Exception as exc:  # torn, foreign or from another version: synthesise again
            _LOG.warning("plan cache: ignoring unreadable %s (%s)", path, exc)
            return None
        if not (isinstance(doc, dict) and doc.get("format") == FORMAT and doc.get("fingerprint") == self.fingerprint
                and doc.get("key") == repr(key)):
            _LOG.warning("plan cache: ignoring %s (written for another context)", path)
            return None
        self.hits += 1
        return doc["plan"]

    def put(self, key: tuple, plan: Any) -> None:
        """Store ``plan`` under ``key`` (atomically; a failure to write is logged, not raised)."""
        path = self._path(key)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".plan-", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    pickle.dump({"format": FORMAT, "fingerprint": self.fingerprint, "key": repr(key), "plan": plan}, f,
                                protocol=pickle.HIGHEST_PROTOCOL)
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            self.writes += 1
        except Exception as exc:
            _LOG.warning("plan cache: cannot write %s (%s); going on without it", path, exc)
