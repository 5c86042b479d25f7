"""Threefry on CPU as one fused pass: the same bits as JAX's own lowering, in fewer passes.

JAX lowers its PRNG hash (threefry 2x32) on CPU as a rolled loop of 5 iterations, to keep
compile times short, and on every other platform unrolled. On the CPU runtime the rolled loop
is a ``while`` thunk whose body writes the whole counter array back to memory each iteration;
unrolled, XLA fuses all 20 rounds into one element-wise pass.

Both lowerings compute the same function of the same inputs, so every key, permutation and
draw is bitwise unchanged (tests/test_threefry_cpu.py checks values recorded with JAX's own
lowering). The hook lives in JAX's private modules; where a JAX version moves them, the stock
lowering stays and only the speed-up is lost.
"""

import functools
import importlib

_MODULES = ("jax._src.random.threefry2x32", "jax._src.prng")  # Newer, then older JAX.


def _threefry_module():
    for name in _MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "threefry2x32_p") and hasattr(module, "_threefry2x32_lowering"):
            return module
    return None


def unroll_threefry_on_cpu() -> bool:
    """Registers the unrolled threefry lowering for CPU; returns whether it could."""
    module = _threefry_module()
    if module is None:
        return False
    from jax.interpreters import mlir

    unrolled = functools.partial(module._threefry2x32_lowering, use_rolled_loops=False)
    mlir.register_lowering(
        module.threefry2x32_p, mlir.lower_fun(unrolled, multiple_results=True), platform="cpu"
    )
    return True
