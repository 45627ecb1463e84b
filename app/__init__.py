"""Affecta-Context: a social robot that learns which of its behaviours fits the room it is in."""

import os

# One BLAS thread, unless the user says otherwise. Our arrays are small (a 10x10 map of a few
# attributes), so BLAS threads never pay for themselves, and OpenBLAS's idle threads spin
# after every call: measured here, they doubled the CPU time of the simulated robot loop and
# take a core from the other worker of a parallel experiment. This must run before numpy is
# imported (it reads these when it loads OpenBLAS), which is why it sits in the package root.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

from typing import TYPE_CHECKING  # noqa: E402

if TYPE_CHECKING:
    from app.hookspecs import hookimpl


def __getattr__(name: str) -> object:
    """``from app import hookimpl`` (what plugins write) imports pluggy on first use only:
    most commands (``affecta status``, ``--help``, ``map show``) load no plugin, and pluggy's
    import is a tenth of their start-up."""
    if name == "hookimpl":
        from app.hookspecs import hookimpl

        return hookimpl
    raise AttributeError(f"module 'app' has no attribute {name!r}")


__all__ = ["__version__", "hookimpl"]
