"""Rendering lean images of AOI bundles with Mitsuba 3 (see :mod:`render.run`).

Importing the package points ``DRJIT_LIBLLVM_PATH`` at a working libLLVM (>= 16) if none is set, so that
Dr.Jit, whoever imports it first, never loads one it aborts on (see :mod:`render.variant`).
"""

from render.variant import prepare_environment as _prepare_environment

_prepare_environment()
