"""One way to load the project's compiled loops (numba), shared by every *_kernel module.

A kernel module keeps its numpy reference elsewhere and hands `KernelLoader` a `build(jit)`
that compiles its loops (and warms them up, so the cached machine code loads now, not in
the first frame); `jitted_build` is that build for a module of plain loops and helpers.
Callers with a `kernel="auto"|"numpy"` argument take the loops through `compiled_loops`.
The loops are compiled on first use and cached next to the module (`cache=True`); `get()`
returns None, and `error` says why, when numba is missing or `HANDTRACK_KERNEL=numpy` selects
the numpy reference.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

NUMPY_SWITCH = ("HANDTRACK_KERNEL", "numpy")


class KernelLoader:
    """Compiles once, on the first `get()`; later calls return the same kernel(s) or None."""

    def __init__(self, build: Callable[[Callable], Any], error_model: str | None = "numpy"):
        self._build = build
        self._options: dict[str, Any] = {"cache": True, "nogil": True}
        if error_model is not None:
            self._options["error_model"] = error_model
        self._kernel: Any = None
        self.error: str | None = None

    def available(self) -> bool:
        """True when the compiled loops can be used (numba importable, not switched off)."""
        return self.get() is not None

    def get(self) -> Any:
        if self._kernel is not None or self.error is not None:
            return self._kernel
        name, value = NUMPY_SWITCH
        if os.environ.get(name, "").lower() == value:
            self.error = f"switched off by {name}={value}"
            return None
        try:
            import numba
        except ImportError as exc:  # pragma: no cover - numba is a pinned dependency
            self.error = f"numba not importable ({exc})"
            return None
        self._kernel = self._build(numba.njit(**self._options))
        return self._kernel


def jitted_build(namespace: dict[str, Any], helpers: tuple[str, ...], loops: str | tuple | dict
                 ) -> Callable[[Callable], Any]:
    """The `build(jit)` of a kernel module: the `helpers` (names in `namespace`, the module's
    globals) compiled in place, so that the loops call the compiled ones; then `loops`, a name
    or a tuple or dict of names, compiled into the same shape and handed to the module's
    `_warm_up`. Returns what `get()` then gives."""

    def build(jit):
        for name in helpers:
            namespace[name] = jit(namespace[name])
        if isinstance(loops, str):
            kernels = jit(namespace[loops])
        elif isinstance(loops, dict):
            kernels = {key: jit(namespace[name]) for key, name in loops.items()}
        else:
            kernels = tuple(jit(namespace[name]) for name in loops)
        namespace["_warm_up"](kernels)
        return kernels

    return build


KERNEL_CHOICES = ("auto", "numpy")


def check_kernel_choice(kernel: str) -> str:
    """`kernel` if it is "auto" or "numpy", else a ValueError."""
    if kernel not in KERNEL_CHOICES:
        raise ValueError(f"kernel: expected 'auto' or 'numpy', got {kernel!r}")
    return kernel


def compiled_loops(kernel: str, module: str) -> Any:
    """For a caller's `kernel` argument: "auto", the compiled loops of `common.<module>` (None
    when numba is missing or switched off); "numpy", None (the caller's numpy reference)."""
    if check_kernel_choice(kernel) == "numpy":
        return None
    name = "common." + module
    loaded = sys.modules.get(name)  # (per frame on the hot path: no import machinery once loaded)
    if loaded is None:
        import importlib

        loaded = importlib.import_module(name)
    return loaded._load()


def solve_pivoted(A, b, x):
    """x = A^-1 b for a small square A by Gaussian elimination with partial pivoting (as
    LAPACK's; A and b are overwritten). Plain Python: the kernel modules compile it into their
    loops (`jit(solve_pivoted)` in their `build`)."""
    n = A.shape[0]
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(A[r, col]) > abs(A[piv, col]):
                piv = r
        if piv != col:
            for s in range(n):
                A[col, s], A[piv, s] = A[piv, s], A[col, s]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            m = A[r, col] / A[col, col]
            for s in range(col, n):
                A[r, s] -= m * A[col, s]
            b[r] -= m * b[col]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for s in range(r + 1, n):
            acc -= A[r, s] * x[s]
        x[r] = acc / A[r, r]


KERNEL_MODULES: tuple[str, ...] = (
    "common.score_kernel", "common.kinematics_kernel", "common.camera_kernel", "common.marker_pose_kernel",
    "common.ring_fit_kernel", "common.ik_kernel", "common.occluders", "common.hands_kernel",
    "common.posture_kernel", "common.root_kernel", "common.prediction_kernel",
    "common.triangulation_kernel", "common.mixture_kernel",
)


def load_all() -> dict[str, str | None]:
    """Compile every compiled loop now (or load its cached machine code): module -> None, or why
    it runs on numpy. A fresh clone compiles for about 30 s of CPU once; a service calls this
    before its first frame, so that the first frames are not spent compiling."""
    import importlib

    out: dict[str, str | None] = {}
    for name in KERNEL_MODULES:
        loader = importlib.import_module(name)._LOADER
        out[name] = None if loader.get() is not None else loader.error
    return out


def main() -> int:
    """`python -m common.kernel_loader`: compile every loop into numba's cache (make does this once)."""
    import time

    t0 = time.perf_counter()
    off = {name: why for name, why in load_all().items() if why is not None}
    print(f"compiled loops ready in {time.perf_counter() - t0:.1f} s"
          + (f"; on numpy: {off}" if off else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
