"""What the local engine's fork server loads before it forks a campaign worker.

Importing this module makes the process single-threaded (one BLAS / OpenMP thread,
:func:`lab.engines.single_threaded_worker`) and loads the in-process flight's code and compiled
kernels (:func:`lab.campaign.warm_worker`). The fork server does it once; every worker forked
from it starts with all of it in memory instead of loading it again (about 1.7 s per worker on
this machine's two cores, where the workers also compete with the parent's perception).
A failure here is logged and left to the workers, which then load what they need themselves.

When numba first compiles or loads a kernel it checks whether SciPy's BLAS can be imported (for
``np.dot`` and ``np.linalg`` in compiled code), and that import loads all of ``scipy.linalg``:
about 0.5 s of the server's start, which the parent's perception waits on. No kernel of the
flight uses BLAS (they compile from an empty cache with the check answered "no"), so the server
answers it "no" while it loads (a ``None`` entry in ``sys.modules`` makes the import fail) and
removes the entry afterwards: SciPy imports normally later, here and in the workers. A kernel
that one day uses BLAS fails to compile in the workers with numba's error naming SciPy.

Ctrl-C is ignored here and in the workers: the parent takes it (it keeps the finished flights
and cancels the rest, :meth:`lab.engines.LocalEngine.shutdown`), a worker finishes the sample in
hand, and nothing prints a traceback from the middle of an import.
"""

from __future__ import annotations

import logging
import signal
import sys

signal.signal(signal.SIGINT, signal.SIG_IGN)

from lab.engines import single_threaded_worker  # noqa: E402 - after the signal: imports take a second

single_threaded_worker()
_BLAS = "scipy.linalg.cython_blas"
_hide_blas = _BLAS not in sys.modules
if _hide_blas:
    sys.modules[_BLAS] = None  # type: ignore[assignment] - numba's BLAS check: "not available"
try:
    from lab.campaign import warm_worker

    warm_worker()
except Exception:  # noqa: BLE001 - the fork server must live: a worker loads the code on its own
    logging.getLogger(__name__).exception("loading the flight code in the fork server failed")
finally:
    if _hide_blas and _BLAS in sys.modules and sys.modules[_BLAS] is None:
        del sys.modules[_BLAS]
