"""The README's library example runs, and trains what the project's own CLIP step trains."""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.clip import ClipConfig, clip_train_step, init_clip
from jaxclip.nn import adamw
from tests.import_rules import ROOT


def readme_example() -> str:
    readme = (ROOT / "README.md").read_text()
    match = re.search(r"<!-- the README example -->\n```python\n(.*?)```", readme, re.S)
    assert match, "README.md lost its example"
    return match.group(1)


def test_the_readme_example_trains_as_clip_train_step_does(capsys):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 35
    namespace = {"__name__": "readme_example"}
    exec(compile(code, "README.md example", "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()
    train = [float(line.rsplit(" ", 1)[1]) for line in printed if line.startswith("step")]
    assert len(train) == 3 and train[0] > train[1] > train[2], printed
    # At init the paired rows are no closer than any other: the loss starts near ln(batch).
    assert abs(train[0] - np.log(256)) < 0.1

    config = ClipConfig()
    params, bn_state = init_clip(jax.random.PRNGKey(0), config)
    optimizer = adamw(1e-3, weight_decay=0.01)
    state = {
        "params": params,
        "model_state": bn_state,
        "opt_state": optimizer.init(params),
        "key": jax.random.PRNGKey(0),
        "epoch": jnp.zeros((), jnp.int32),
    }
    step = jax.jit(functools.partial(clip_train_step, config=config, optimizer=optimizer))
    batch = {"audio": namespace["audio"], "video": namespace["video"]}
    for expected in train:
        state, metrics = step(state, batch, None)
        assert f"{float(metrics['loss']):.4f}" == f"{expected:.4f}"
    for ours, theirs in zip(
        jax.tree.leaves(namespace["params"]), jax.tree.leaves(state["params"]), strict=True
    ):
        np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-6)
