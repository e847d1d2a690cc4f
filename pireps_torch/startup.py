"""The cyclic garbage collector around the import of torch and the exit of the CLI.

Importing the package (torch, tensorboard, hydra) and the picture's matplotlib creates about
240 000 long-lived objects. The collector's full passes over them while they are being
created find nothing to free, and so do its passes at interpreter exit; together they cost
every run of the CLI 0.5-0.9 s, whatever its length (docs/performance.md, "Start-up and
exit").
"""

from __future__ import annotations

import atexit
import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def collection_deferred() -> Iterator[None]:
    """No cyclic collection inside the block; the collector is left as it was found."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()


def freeze_imported() -> None:
    """For a process that this package runs (the CLI): move every object alive now (the
    imported modules) out of the collector's sight, and do so again at exit, so that
    neither the run's own full collections nor the exit pass over them (`gc.freeze`).
    Objects are still freed by reference counting, and finalizers and ``atexit`` handlers
    run as usual; only garbage cycles among the frozen objects stay uncollected."""
    gc.freeze()
    atexit.register(gc.freeze)
