"""Losses and distances of lcd_jax.losses against values worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax import losses

# Every call goes through one jit (one compile per test), not op-by-op dispatch.
jit = jax.jit

# Four embeddings: 0, 1 share a place, 2, 3 share another. Distances chosen so
# that each mining rule picks a different triplet (worked out in the tests).
D = jnp.array([[0.0, 1.0, 2.0, 3.0],
               [1.0, 0.0, 0.5, 4.0],
               [2.0, 0.5, 0.0, 2.0],
               [3.0, 4.0, 2.0, 0.0]])
POS, NEG = losses.masks_from_labels(jnp.array([0, 0, 1, 1]))


def test_masks_from_labels():
  np.testing.assert_array_equal(POS, [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]])
  np.testing.assert_array_equal(NEG, [[0, 0, 1, 1], [0, 0, 1, 1], [1, 1, 0, 0], [1, 1, 0, 0]])


def test_bce_with_logits():
  # log(1 + e^0) = 0.693147, log(1 + e^2) = 2.126928, log(1 + e^-1) = 0.313262
  got = jit(losses.bce_with_logits)(jnp.array([0.0, 2.0, -1.0]), jnp.array([1.0, 0.0, 0.0]))
  assert float(got) == pytest.approx((0.693147 + 2.126928 + 0.313262) / 3, abs=1e-5)
  # stable for large logits (a naive log(sigmoid) gives inf)
  assert float(jit(losses.bce_with_logits)(jnp.array([200.0]), jnp.array([0.0]))) == pytest.approx(200.0)
  assert float(jit(losses.bce_with_logits)(jnp.array([200.0]), jnp.array([1.0]))) == pytest.approx(0.0, abs=1e-6)


def test_contrastive_loss():
  # positive at 0.5: 0.5 * 0.25; negative at 0.2 with margin 1: 0.5 * 0.8^2; negative past the margin: 0
  got = jit(losses.contrastive_loss)(jnp.array([0.5, 0.2, 1.5]), jnp.array([True, False, False]), 1.0)
  assert float(got) == pytest.approx((0.125 + 0.32 + 0.0) / 3, abs=1e-6)


def test_triplet_loss_explicit():
  got = jit(losses.triplet_loss)(jnp.array([1.0, 0.2]), jnp.array([0.5, 1.0]), 0.3)
  assert float(got) == pytest.approx((0.8 + 0.0) / 2)


def test_batch_hard():
  # anchor 0: farthest pos 1, nearest neg 2 -> 0;  anchor 1: 1 - 0.5 + 1 = 1.5
  # anchor 2: 2 - 0.5 + 1 = 2.5;                   anchor 3: 2 - 3 + 1 -> 0
  loss, active = jit(losses.batch_hard_triplet_loss)(D, POS, NEG, 1.0)
  assert float(loss) == pytest.approx((0 + 1.5 + 2.5 + 0) / 4)
  assert float(active) == pytest.approx(0.5)


def test_batch_all():
  # 8 valid triplets; active: (1,0,2) 1.5, (2,3,0) 1.0, (2,3,1) 2.5 -> mean over the 3 active
  loss, active = jit(losses.batch_all_triplet_loss)(D, POS, NEG, 1.0)
  assert float(loss) == pytest.approx(5.0 / 3)
  assert float(active) == pytest.approx(3 / 8)


def test_semi_hard():
  # (0,1): nearest neg beyond 1 is 2 -> 0; (1,0): beyond 1 is 4 -> 0; (3,2): beyond 2 is 3 -> 0;
  # (2,3): no negative beyond d=2 (2 is not > 2), fall back to the farthest (2) -> 2 - 2 + 1 = 1
  loss, active = jit(losses.semi_hard_triplet_loss)(D, POS, NEG, 1.0)
  assert float(loss) == pytest.approx(1.0 / 4)
  assert float(active) == pytest.approx(1 / 4)


def test_mining_ignores_unknown_pairs():
  # Make (1, 2) neither positive nor negative: anchor 1's nearest negative becomes 3 (d=4),
  # anchor 2's becomes 0 (d=2): batch hard = (0 + 0 + 1 + 0) / 4.
  neg = NEG.at[1, 2].set(False).at[2, 1].set(False)
  loss, _ = jit(losses.batch_hard_triplet_loss)(D, POS, neg, 1.0)
  assert float(loss) == pytest.approx(0.25)
  # an anchor with no negative at all is skipped, not counted as zero
  neg0 = NEG.at[0].set(False)
  loss, _ = jit(losses.batch_hard_triplet_loss)(D, POS, neg0, 1.0)
  assert float(loss) == pytest.approx((1.5 + 2.5 + 0) / 3)


def test_distances():
  a = jnp.array([[3.0, 4.0], [1.0, 0.0]])
  b = jnp.array([[0.0, 0.0], [0.0, 1.0]])
  L = jnp.array([[2.0, 0.0], [0.0, 0.0]])   # only the first coordinate counts, twice

  @jit
  def all_distances(a, b, L):
    return {"euc": losses.euclidean_distance(a, b), "cos": losses.cosine_distance(a, b),
            "cos_self": losses.cosine_distance(a, a), "mah": losses.mahalanobis_distance(a, b, L),
            "grid_euc": losses.pairwise_euclidean(a, b), "grid_cos": losses.pairwise_cosine(a, b),
            "grid_mah": losses.pairwise_mahalanobis(a, b, L)}
  d = jax.device_get(all_distances(a, b, L))
  np.testing.assert_allclose(d["euc"], [5.0, np.sqrt(2)], rtol=1e-6)
  np.testing.assert_allclose(d["cos"], [1.0, 1.0], atol=1e-6)      # (3,4) vs 0: cos taken as 0
  np.testing.assert_allclose(d["cos_self"], [0.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(d["mah"], [6.0, 2.0], rtol=1e-6)
  # the all-pairs forms agree with the aligned ones on the diagonal, and by hand off it
  np.testing.assert_allclose(np.diag(d["grid_euc"]), d["euc"], rtol=1e-5)
  np.testing.assert_allclose(d["grid_euc"], [[5.0, np.sqrt(18)], [1.0, np.sqrt(2)]], rtol=1e-5)
  np.testing.assert_allclose(d["grid_cos"], [[1.0, 0.2], [1.0, 1.0]], atol=1e-5)
  np.testing.assert_allclose(d["grid_mah"], [[6.0, 6.0], [2.0, 2.0]], rtol=1e-5)


def test_gradients_finite_at_zero_distance():
  # a frame paired with its own augmentation has d = 0: sqrt's gradient must not be inf / NaN
  x = jnp.ones((2, 3))

  @jit
  def grads(a):
    g1 = jax.grad(lambda a: losses.contrastive_loss(losses.euclidean_distance(a, x), jnp.array([True, False]), 1.0))(a)
    g2 = jax.grad(lambda a: jnp.sum(losses.pairwise_euclidean(a, x)))(a)
    return g1, g2
  for g in grads(x):
    assert bool(np.all(np.isfinite(np.asarray(g))))


def test_losses_jit_and_grad():
  e = jnp.asarray(np.random.default_rng(0).standard_normal((6, 4)), jnp.float32)  # jax.random compiles slowly on CPU
  pos, neg = losses.masks_from_labels(jnp.array([0, 0, 1, 1, 2, 2]))
  for name, fn in losses.MINING.items():
    val, grad = jax.jit(jax.value_and_grad(lambda e: fn(losses.pairwise_euclidean(e, e), pos, neg, 0.5)[0]))(e)
    assert np.isfinite(float(val)) and bool(jnp.all(jnp.isfinite(grad))), name
    assert float(val) > 0, f"{name}: random embeddings should violate a 0.5 margin somewhere"
