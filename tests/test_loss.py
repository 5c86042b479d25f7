import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from jaxclip.clip.loss import symmetric_infonce_loss


def naive_reference(audio, video, logit_scale):
    """Loop-level NumPy rendering of the original's loss."""
    a = audio / np.linalg.norm(audio, axis=1, keepdims=True)
    v = video / np.linalg.norm(video, axis=1, keepdims=True)
    logits_per_video = np.exp(logit_scale) * v @ a.T

    def cross_entropy(logits):
        total = 0.0
        for i, row in enumerate(logits):
            row = row.astype(np.float64)
            total += np.log(np.sum(np.exp(row - row.max()))) + row.max() - row[i]
        return total / len(logits)

    return cross_entropy(logits_per_video), cross_entropy(logits_per_video.T)


def random_pair(seed, batch=16, dim=8):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(batch, dim)).astype(np.float32), rng.normal(size=(batch, dim)).astype(
        np.float32
    )


def test_loss_matches_naive_reference():
    audio, video = random_pair(0)
    scale = np.float32(np.log(1 / 0.07))
    loss, metrics = symmetric_infonce_loss(audio, video, scale)
    v2a, a2v = naive_reference(audio, video, scale)
    np.testing.assert_allclose(metrics["loss_v2a"], v2a, rtol=1e-5)
    np.testing.assert_allclose(metrics["loss_a2v"], a2v, rtol=1e-5)
    np.testing.assert_allclose(loss, (v2a + a2v) / 2, rtol=1e-5)


def test_swapping_modalities_swaps_directions_and_keeps_loss():
    audio, video = random_pair(1)
    loss, metrics = symmetric_infonce_loss(audio, video, jnp.float32(2.0))
    swapped_loss, swapped = symmetric_infonce_loss(video, audio, jnp.float32(2.0))
    np.testing.assert_allclose(loss, swapped_loss, rtol=1e-6)
    np.testing.assert_allclose(metrics["loss_a2v"], swapped["loss_v2a"], rtol=1e-6)
    np.testing.assert_allclose(metrics["acc_a2v"], swapped["acc_v2a"])


def test_aligned_embeddings_give_perfect_accuracy():
    audio = np.eye(8, dtype=np.float32) * 3.0
    loss, metrics = symmetric_infonce_loss(audio, audio * 0.5, jnp.float32(np.log(100.0)))
    assert metrics["acc_a2v"] == 1.0 and metrics["acc_v2a"] == 1.0
    assert loss < 1e-3


def test_gradients_match_finite_differences_and_are_finite():
    audio, video = random_pair(2, batch=6, dim=5)
    audio, video = audio.astype(np.float64), video.astype(np.float64)
    with jax.enable_x64(True):

        def loss_of(a, v, s):
            return symmetric_infonce_loss(a, v, s)[0]

        check_grads(loss_of, (audio, video, np.float64(1.3)), order=1, modes=["rev"], atol=1e-6)
    grads = jax.grad(lambda a, v, s: symmetric_infonce_loss(a, v, s)[0], argnums=(0, 1, 2))(
        audio.astype(np.float32), video.astype(np.float32), jnp.float32(2.6)
    )
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_diagonal_is_argmax_agrees_with_numpy_argmax_ties_included():
    # Oracle: NumPy's argmax, which picks the first of tied maxima. Rows and columns get ties
    # before, at and after the diagonal, as duplicated embeddings produce them.
    from jaxclip.clip.loss import diagonal_is_argmax

    rng = np.random.default_rng(7)
    logits = rng.integers(-3, 4, size=(64, 64)).astype(np.float32)  # Many exact ties.
    np.fill_diagonal(logits, rng.integers(2, 4, size=64))
    logits[5, :] = -np.inf
    logits[5, 5] = 0.0  # A row whose only finite entry is its diagonal.
    for axis in (0, 1):
        expected = np.argmax(logits, axis=axis) == np.arange(64)
        assert 0 < expected.sum() < 64
        ours = np.asarray(diagonal_is_argmax(jnp.asarray(logits), axis))
        np.testing.assert_array_equal(ours, expected)


def test_masked_accuracy_ranks_only_the_real_candidates():
    """Three real pairs whose match is good but not perfect, and three padded rows built to
    beat every real match in both directions. Worked by hand: each real audio e_i meets its
    video (e_i + e_{i+1}/2)/|.| at 0.894, other real videos at 0.447 at most, so both
    accuracies are 1; had the padded rows competed (audio = a real video, video = a real
    audio: cosine 1), both would be 0."""
    eye = np.eye(4, dtype=np.float32)
    real_audio = eye[:3]
    real_video = (eye[:3] + 0.5 * eye[1:4]) / np.sqrt(1.25)
    audio = jnp.asarray(np.concatenate([real_audio, real_video]))
    video = jnp.asarray(np.concatenate([real_video, real_audio]))
    mask = jnp.asarray([True] * 3 + [False] * 3)
    _, masked = symmetric_infonce_loss(audio, video, jnp.asarray(0.0), mask)
    assert float(masked["acc_a2v"]) == 1.0 and float(masked["acc_v2a"]) == 1.0
    _, alone = symmetric_infonce_loss(audio[:3], video[:3], jnp.asarray(0.0))
    assert float(alone["acc_a2v"]) == 1.0 and float(alone["acc_v2a"]) == 1.0
    _, unmasked = symmetric_infonce_loss(audio, video, jnp.asarray(0.0))  # The trap is real.
    assert float(unmasked["acc_a2v"]) < 1.0 and float(unmasked["acc_v2a"]) < 1.0
