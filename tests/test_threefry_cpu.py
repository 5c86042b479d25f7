"""The unrolled CPU threefry (jaxclip.threefry_cpu): the bits of JAX's own lowering, fused.

The oracle is JAX's stock CPU lowering: the values below were recorded in a process that never
imported jaxclip (jax 0.10.2, the pinned version), so the rolled loop produced them.
"""

import hashlib

import jax
import numpy as np

import jaxclip
from tests.conftest import run_python

jaxclip.enable_fast_cpu_prng()  # As the CLI does; the tests below check its bits.

KEY = jax.random.PRNGKey(2026)


def _sha256(array) -> str:
    return hashlib.sha256(np.asarray(array).tobytes()).hexdigest()


def test_draws_are_the_bits_of_the_stock_lowering():
    normal = jax.random.normal(KEY, (2, 3))
    np.testing.assert_array_equal(
        np.asarray(normal),
        np.array(
            [
                [1.2900348901748657, 0.8775970935821533, 0.7577996253967285],
                [0.215767502784729, -0.6784541010856628, 1.322902798652649],
            ],
            np.float32,
        ),
    )
    assert np.asarray(jax.random.permutation(jax.random.fold_in(KEY, 7), 12)).tolist() == [
        0, 10, 2, 8, 1, 4, 11, 9, 5, 6, 3, 7,
    ]  # fmt: skip
    assert np.asarray(jax.random.key_data(jax.random.split(KEY, 2))).tolist() == [
        [3789761601, 119823817],
        [2381190641, 1119404671],
    ]
    # Whole arrays of a step's size, inside jit, as the training steps draw them.
    bits = jax.jit(lambda key: jax.random.bits(key, (512, 256)))(KEY)
    assert _sha256(bits) == "58c9370345810f86806d52de7feed6306601ac0fe3346430944e804f5a3d002d"
    noise = jax.jit(lambda key: jax.random.normal(key, (512, 256)))(jax.random.fold_in(KEY, 1))
    assert _sha256(noise) == "7366c6098002336be39c93170ed2ab47cacaf5d134b565475757f01a2636c11f"


def test_a_draw_compiles_without_the_rolled_loop():
    compiled = jax.jit(lambda key: jax.random.normal(key, (64, 32))).lower(KEY).compile()
    assert " while(" not in compiled.as_text()


def test_importing_jaxclip_leaves_the_lowering_alone_and_the_call_changes_it():
    code = """
import json, jax
import jaxclip
draw = lambda: jax.jit(lambda k: jax.random.normal(k, (64, 32))).lower(jax.random.PRNGKey(0))
stock = " while(" in draw().compile().as_text()
jaxclip.enable_fast_cpu_prng()
print(json.dumps([stock, " while(" in draw().compile().as_text()]))
"""
    (stock_has_loop, fast_has_loop), _ = run_python(code)
    assert stock_has_loop and not fast_has_loop
