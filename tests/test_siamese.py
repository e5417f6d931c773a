"""Siamese model, pair / triplet sampling, encoder warm start and one short training run."""

import json
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lcd_jax
from lcd_jax import checkpoint
from lcd_jax.config_utils import apply_overrides, load_config, placeholder_free
from lcd_jax.data import pairs
from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError
from lcd_jax.models.siamese import build_siamese
from tests.conftest import tiny_nordland

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIAMESE = os.path.join(REPO, "configs", "siamese.py")
AE = os.path.join(REPO, "configs", "deconvnet_ae.py")
TINY = {"model.input_size": (16, 32), "model.stages": ((2,), (4,)), "model.lca_dim": 4,
        "model.hidden": (8, 4, 4), "model.embed_dim": 8}


def cross_dataset(n=30):
  frames = np.zeros((n, 8, 8), np.uint8)
  idx = np.arange(n)
  return Dataset(name="x", protocol=CROSS_TRAVERSAL, frames=frames, queries=frames.copy(),
                 gt=np.abs(idx[:, None] - idx[None, :]) <= 1, tolerance=0)


# --------------------------------------------------------------------------- pairs

def test_cross_traversal_relation():
  rel = pairs.build_relation(cross_dataset(30), neg_gap=4)
  n = 30
  R = rel.rel
  assert R.shape == (2 * n, 2 * n) and (R == R.T).all() and (np.diag(R) == 0).all()
  # summer 10 (item 10) and winter 9, 10, 11 (items n+9..n+11) are positives, winter 12 is not
  assert [R[10, n + t] for t in (9, 10, 11)] == [1, 1, 1]
  assert R[10, n + 12] == 0            # 2 frames from the true entry 11: too close for a negative
  assert R[10, n + 14] == 0            # |t - i| = 4 but 3 frames from the true entry 11
  assert R[10, n + 15] == -1           # 4 frames from every true entry of its row
  # same traversal: never positive, negative from neg_gap frames apart
  assert R[10, 13] == 0 and R[10, 14] == -1 and R[n + 3, n + 7] == -1
  assert not (R[:n, :n] == 1).any() and not (R[n:, n:] == 1).any()
  # exact positives only
  exact = pairs.build_relation(cross_dataset(30), neg_gap=4, positive_radius=0).rel
  assert exact[10, n + 10] == 1 and exact[10, n + 11] == 0 and exact[10, n + 15] == -1


def test_in_sequence_relation():
  n = 20
  gt = np.zeros((n, n), bool)
  gt[15, 3] = True                      # frame 15 revisits frame 3
  ds = Dataset(name="s", protocol=IN_SEQUENCE, frames=np.zeros((n, 8, 8), np.uint8), gt=gt)
  R = pairs.build_relation(ds, neg_gap=3).rel
  assert R[15, 3] == 1 and R[3, 15] == 1
  assert R[15, 5] == 0 and R[15, 6] == -1     # 2 vs 3 frames from the true entry 3
  assert R[15, 13] == 0 and R[15, 12] == -1   # |i - j| >= neg_gap too
  assert R[3, 16] == 0                        # 1 frame from 3's true entry 15
  assert R[0, 10] == -1 and R[0, 1] == 0


def test_sample_pairs_balanced_deterministic():
  rel = pairs.build_relation(cross_dataset(30), neg_gap=4)
  a = pairs.sample_pairs(rel, 16, seed=0, step=5)
  b = pairs.sample_pairs(rel, 16, seed=0, step=5)
  c = pairs.sample_pairs(rel, 16, seed=0, step=6)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  assert not np.array_equal(a["b"], c["b"])
  assert a["label"].sum() == 8
  r = rel.rel[a["a"], a["b"]]
  assert (r[a["label"] == 1] == 1).all() and (r[a["label"] == 0] == -1).all()
  # negatives come from the rows of the positives, and pair across traversals as the positives do
  assert set(a["a"][8:]) <= set(a["a"][:8])
  assert (rel.traversal[a["a"]] != rel.traversal[a["b"]]).all()


def test_sample_pk_and_triplets():
  rel = pairs.build_relation(cross_dataset(60), neg_gap=4)
  pk = pairs.sample_pk(rel, groups=4, per_group=3, seed=1, step=0)
  items, pos, neg = pk["items"], pk["pos"], pk["neg"]
  assert items.shape == (12,) and pos.shape == neg.shape == (12, 12)
  assert not (pos & neg).any() and not np.diag(pos).any()
  for g in range(4):
    anchor = items[3 * g]
    for k in (1, 2):
      assert pos[3 * g, 3 * g + k], "each group's images are positives of its anchor"
  anchors = items[::3]
  assert all(rel.rel[u, v] == -1 for u in anchors for v in anchors if u != v)
  np.testing.assert_array_equal(items, pairs.sample_pk(rel, 4, 3, seed=1, step=0)["items"])
  t = pairs.sample_triplets(rel, 10, seed=0, step=0)
  assert (rel.rel[t["a"], t["p"]] == 1).all() and (rel.rel[t["a"], t["n"]] == -1).all()


def test_hard_pk_batches_pair_look_alikes(tmp_path):
  from lcd_jax.data.specs import load_dataset
  ds = load_dataset(f"nordland:{tiny_nordland(tmp_path / 'n.npz', n=60)}")
  # make summer 50 a near copy of summer 10: the cheap descriptor must find it
  ds.frames[50] = np.clip(ds.frames[10].astype(int) + 3, 0, 255).astype(np.uint8)
  rel = pairs.build_relation(ds, neg_gap=4, positive_radius=0)
  nb = pairs.confusable_neighbours(rel, 5)
  assert nb.shape == (120, 5)
  assert (rel.rel[np.arange(120)[:, None], nb] == -1).all(), "look-alikes must be known negatives"
  assert nb[10, 0] == 50 and nb[50, 0] == 10
  anchors = pairs.sample_pk(rel, groups=8, per_group=2, seed=0, step=3, neighbours=nb, hard_fraction=0.5)["items"][::2]
  assert all(rel.rel[u, v] == -1 for u in anchors for v in anchors if u != v)
  # half of the anchors are a look-alike of the anchor drawn just before them; without hard_fraction, ~none
  def look_alikes(a):
    return sum(a[i + 1] in nb[a[i]] for i in range(len(a) - 1))
  # (a look-alike that clashes with an anchor already drawn is skipped, so count over a few steps)
  hard = sum(look_alikes(pairs.sample_pk(rel, 8, 2, 0, s, neighbours=nb, hard_fraction=0.5)["items"][::2])
             for s in range(5))
  plain = sum(look_alikes(pairs.sample_pk(rel, 8, 2, 0, s, neighbours=nb)["items"][::2]) for s in range(5))
  assert hard >= 15 and plain <= 3, (hard, plain)


def test_relation_errors():
  ds = cross_dataset(6)
  with pytest.raises(LcdError, match="neg_gap"):
    pairs.build_relation(ds, neg_gap=10)
  no_gt = Dataset(name="n", protocol=IN_SEQUENCE, frames=np.zeros((5, 8, 8), np.uint8))
  with pytest.raises(LcdError, match="ground truth"):
    pairs.build_relation(no_gt, neg_gap=2)


# --------------------------------------------------------------------------- model

def _model(head, **kw):
  config = apply_overrides(load_config(SIAMESE), {**TINY, "model.head": head, **kw})
  from lcd_jax.train import siamese
  module = siamese.build_model(config)
  return config, module, {"params": siamese.init_params(module, jax.random.key(0), config)}


def test_concat_head_compare_matches_pairs():
  config, module, variables = _model("concat")
  images = np.random.default_rng(0).integers(0, 256, (7, 16, 32), np.uint8)
  z = np.asarray(lcd_jax.encode_jit(module, variables, images))
  assert z.shape == (7, 4 * 4)       # last stage width x lca_dim
  np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def compare(za, zb):
    return lcd_jax.compare(module, variables, za, zb)
  S = np.asarray(compare(z[:5], z))          # 5 rows: not a multiple of the head's block? (block=64 > 5)
  S2 = np.asarray(compare(z[2:7], z))        # same shapes: no retrace
  assert S.shape == (5, 7)
  ia, ib = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
  want = module.apply(variables, z[ia.ravel()], z[ib.ravel()], method="pair_logits")
  np.testing.assert_allclose(S.ravel(), np.asarray(want), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(S2[:3], S[2:5], rtol=1e-5, atol=1e-6)
  # blocked evaluation with padding (N = 5 rows in blocks of 2) gives the same grid
  from lcd_jax.models.siamese import ConcatHead
  head = ConcatHead(module.feature_dim, (8, 4, 4), block=2)
  blocked = head.apply({"params": variables["params"]["head"]}, z[:5], z, method="all_pairs")
  np.testing.assert_allclose(np.asarray(blocked), S, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("distance", ["euclidean", "mahalanobis"])  # cosine: see test_losses
def test_embedding_head(distance):
  config, module, variables = _model("embedding", **{"model.distance": distance})
  images = np.random.default_rng(1).integers(0, 256, (4, 16, 32), np.uint8)
  feats = jax.jit(lambda v, x: lcd_jax.features(module, v, x))(variables, images)
  z = np.asarray(feats["low"])
  assert z.shape == (4, 8) and feats["high"].shape == (4, 4 * 8 * 4)
  S = np.asarray(lcd_jax.compare_jit(module, variables, z, z))
  d = np.asarray(module.apply(variables, z, z, method="distance_matrix"))
  # atol: on the diagonal the sqrt of a float32 cancellation (|a|^2 + |b|^2 - 2ab ~ 1e-7) is ~5e-4.
  np.testing.assert_allclose(S, 1.0 - d if distance == "cosine" else -d, rtol=1e-5, atol=1e-3)
  assert (np.argmax(S, axis=1) == np.arange(4)).all(), "every descriptor is most similar to itself"
  if distance == "mahalanobis":
    assert variables["params"]["head"]["metric_L"].shape == (8, 8)


@pytest.mark.parametrize("window", [1, 2, 3, 4, 6, 9])
def test_local_mean_is_the_mean_of_the_pixels_that_exist(window):
  from lcd_jax.models.siamese import local_mean
  x = np.random.default_rng(window).random((2, 5, 7, 1)).astype(np.float32)
  lo, hi = (window - 1) // 2, window // 2
  want = np.array([[[x[b, max(0, r - lo):r + hi + 1, max(0, c - lo):c + hi + 1, 0].mean() for c in range(7)]
                    for r in range(5)] for b in range(2)])
  np.testing.assert_allclose(np.asarray(local_mean(jnp.asarray(x), window))[..., 0], want, rtol=1e-5, atol=1e-6)


def test_patch_normalize_by_hand():
  from lcd_jax.models.siamese import patch_normalize
  x = np.zeros((1, 3, 3, 1), np.float32)
  x[0, 1, 1, 0] = 1.0
  y = np.asarray(patch_normalize(jnp.asarray(x), window=3, eps=1e-6, spread=1.0))[0, :, :, 0]
  # centre: the whole image, mean 1/9, std sqrt(8)/9 -> (8/9) / (sqrt(8)/9) = sqrt(8)
  np.testing.assert_allclose(y[1, 1], np.sqrt(8.0) + 0.5, rtol=1e-4)
  # corner (clipped to the 2 x 2 pixels that exist: 0, 0, 0, 1): mean 1/4, std sqrt(3)/4 -> -1/sqrt(3)
  np.testing.assert_allclose(y[0, 0], -1 / np.sqrt(3.0) + 0.5, rtol=1e-4)
  # even window 2: pixel (y, x) sees rows y..y+1, columns x..x+1
  y2 = np.asarray(patch_normalize(jnp.asarray(x), window=2, eps=1e-6, spread=1.0))[0, :, :, 0]
  np.testing.assert_allclose([y2[0, 0], y2[1, 1], y2[2, 2]], [-1 / np.sqrt(3.0) + 0.5, np.sqrt(3.0) + 0.5, 0.5],
                             rtol=1e-4, atol=1e-3)   # (2, 2): alone and flat -> 0 (+ 0.5)
  # invariant to a global gain and offset (the season's lighting), up to eps
  img = jnp.asarray(np.random.default_rng(0).random((2, 8, 12, 1)), jnp.float32)
  a = np.asarray(patch_normalize(img, window=4, eps=1e-4))
  b = np.asarray(patch_normalize(0.5 * img + 0.3, window=4, eps=1e-4))
  np.testing.assert_allclose(a, b, atol=2e-3)


@pytest.mark.parametrize("norm", ["patch", "patch_raw"])
def test_input_norm_patch_inside_the_model(norm):
  """encode / features (what `lcd eval` uses) apply the same normalisation as training:
  the model on raw images equals its encoder run on patch-normalised ones."""
  from lcd_jax.models.siamese import patch_normalize
  from lcd_jax.models import to_model_input
  config, module, variables = _model("embedding", **{"model.input_norm": norm, "model.patch_window": 4})
  assert variables["params"]["encoder"]["conv1"]["kernel"].shape[2] == (1 if norm == "patch" else 2)
  images = np.random.default_rng(2).integers(0, 256, (3, 16, 32), np.uint8)
  z = np.asarray(lcd_jax.encode_jit(module, variables, images))
  x = to_model_input(images)
  pn = patch_normalize(x, 4, float(config.model.patch_eps))
  enc_in = pn if norm == "patch" else jnp.concatenate([pn, x], axis=-1)
  code, _ = module.apply(variables, enc_in, method=lambda m, v: m.encoder(v))
  from lcd_jax.models.deconvnet import l2_normalize
  want = module.apply(variables, l2_normalize(code.reshape(3, -1)), method=lambda m, f: m.head_module.embed(f))
  np.testing.assert_allclose(z, np.asarray(want), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(lcd_jax.features(module, variables, images)["low"]), z, rtol=1e-5, atol=1e-5)


def test_pixel_descriptor_and_fusion():
  from lcd_jax.models.siamese import pixel_descriptor
  x = jnp.asarray([[[1.0], [0.0]], [[0.0], [0.0]]])[None]        # (1, 2, 2, 1)
  # window 2: (0, 0) sees all four pixels (1 - 1/4), the others only zeros -> [3/4, 0, 0, 0],
  # zero mean [3, -1, -1, -1] / 16, unit norm [3, -1, -1, -1] / sqrt(12)
  np.testing.assert_allclose(np.asarray(pixel_descriptor(x, 2))[0], np.array([3, -1, -1, -1]) / np.sqrt(12.0),
                             rtol=1e-5)
  # a smooth shading (a ramp) is removed where the window fits: high-pass
  ramp = jnp.broadcast_to(jnp.linspace(0, 1, 8)[None, None, :, None], (1, 6, 8, 1))
  img = jnp.asarray(np.random.default_rng(0).random((1, 6, 8, 1)), jnp.float32)
  a, b = np.asarray(pixel_descriptor(img, 3)), np.asarray(pixel_descriptor(img + 0.3 * ramp, 3))
  assert float((a @ b.T)[0, 0]) > 0.95
  # fused descriptor: unit norm, squared distance = (1 - w) x embedding's + w x pixel descriptor's
  w = 0.6
  config, module, variables = _model("embedding", **{"model.pixel_weight": w, "model.pixel_window": 4})
  images = np.random.default_rng(3).integers(0, 256, (4, 16, 32), np.uint8)
  z = np.asarray(lcd_jax.encode_jit(module, variables, images))
  assert z.shape == (4, 8 + 16 * 32)
  np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)
  plain = apply_overrides(config, {"model.pixel_weight": 0.0})
  from lcd_jax.train import siamese
  e = np.asarray(lcd_jax.encode_jit(siamese.build_model(plain), variables, images))
  from lcd_jax.models import to_model_input
  p = np.asarray(pixel_descriptor(to_model_input(images), 4))
  sq = lambda v: ((v[:, None] - v[None]) ** 2).sum(-1)  # noqa: E731
  np.testing.assert_allclose(sq(z), (1 - w) * sq(e) + w * sq(p), atol=1e-5)
  S = np.asarray(lcd_jax.compare_jit(module, variables, z, z))
  np.testing.assert_allclose(S, -np.sqrt(np.maximum(sq(z), 0)), atol=1e-3)
  with pytest.raises(LcdError, match="pixel_weight"):
    build_siamese(apply_overrides(config, {"model.distance": "mahalanobis"}).model)


def test_tta_shifts_and_training_descriptor():
  from lcd_jax.models.siamese import hshift
  from lcd_jax.models import to_model_input
  row = jnp.asarray([1.0, 2.0, 3.0]).reshape(1, 1, 3, 1)
  np.testing.assert_array_equal(np.asarray(hshift(row, 1)).ravel(), [2, 3, 3])
  np.testing.assert_array_equal(np.asarray(hshift(row, -1)).ravel(), [1, 1, 2])
  images = np.random.default_rng(4).integers(0, 256, (3, 16, 32), np.uint8)
  config, module, variables = _model("embedding", **{"model.tta_shifts": (-1, 0, 1)})
  plain = build_siamese(apply_overrides(config, {"model.tta_shifts": ()}).model)
  z = np.asarray(lcd_jax.encode_jit(module, variables, images))
  x = to_model_input(images)
  e = sum(np.asarray(plain.apply(variables, hshift(x, dx))) for dx in (-1, 0, 1))
  np.testing.assert_allclose(z, e / np.linalg.norm(e, axis=1, keepdims=True), rtol=1e-5, atol=1e-6)
  # training sees e alone (no shifts; the pixel descriptor only with pixel_in_loss)
  fused = build_siamese(apply_overrides(config, {"model.pixel_weight": 0.5}).model)
  train_z = fused.apply(variables, x, train=True, rngs={"dropout": jax.random.key(0)})
  np.testing.assert_allclose(np.asarray(train_z), np.asarray(plain.apply(variables, x)), rtol=1e-5, atol=1e-6)
  in_loss = build_siamese(apply_overrides(config, {"model.pixel_weight": 0.5, "model.pixel_in_loss": True}).model)
  assert in_loss.apply(variables, x, train=True, rngs={"dropout": jax.random.key(0)}).shape == (3, 8 + 16 * 32)


def test_ensemble_members():
  """members=2: two encoders and heads of their own init; e = [e_1, e_2] / sqrt(2), so squared
  distances are the members' mean; the triplet loss is the mean of the members' own losses."""
  from lcd_jax import losses
  from lcd_jax.train import siamese
  config, module, variables = _model("embedding", **{"model.members": 2, "loss": "triplet", "mining": "batch_all",
                                                     "augment.enabled": False})
  p = variables["params"]
  assert set(p) == {"encoder", "encoder1", "head", "head1"}
  assert not np.allclose(p["encoder"]["conv1"]["kernel"], p["encoder1"]["conv1"]["kernel"])
  images = np.random.default_rng(5).integers(0, 256, (8, 16, 32), np.uint8)
  z = np.asarray(lcd_jax.encode_jit(module, variables, images))
  single = build_siamese(apply_overrides(config, {"model.members": 1}).model)
  e1 = np.asarray(single.apply({"params": {"encoder": p["encoder"], "head": p["head"]}},
                               jnp.asarray(images, jnp.float32)[..., None] / 255.0))
  e2 = np.asarray(single.apply({"params": {"encoder": p["encoder1"], "head": p["head1"]}},
                               jnp.asarray(images, jnp.float32)[..., None] / 255.0))
  np.testing.assert_allclose(z, np.concatenate([e1, e2], 1) / np.sqrt(2.0), rtol=1e-5, atol=1e-6)
  pos = np.zeros((8, 8), bool)
  for i in range(0, 8, 2):
    pos[i, i + 1] = pos[i + 1, i] = True
  neg = ~pos & ~np.eye(8, dtype=bool)
  loss, _ = siamese.loss_fn(module, config)(p, {"x": images, "pos": pos, "neg": neg}, jax.random.key(0))
  want = [losses.MINING["batch_all"](losses.pairwise_euclidean(jnp.asarray(e), jnp.asarray(e)), pos, neg,
                                     float(config.margin))[0] for e in (e1, e2)]
  np.testing.assert_allclose(float(loss), float(np.mean(want)), rtol=1e-4)


def test_hog_descriptor_matches_the_baseline():
  from lcd_jax.eval.baselines import hog
  from lcd_jax.models.siamese import hog_descriptor
  images = np.random.default_rng(6).integers(0, 256, (3, 32, 64), np.uint8)
  want = hog(images)
  want /= np.linalg.norm(want, axis=1, keepdims=True)
  got = np.asarray(hog_descriptor(jnp.asarray(images, jnp.float32)[..., None] / 255.0))
  assert got.shape == (3, 3 * 7 * 4 * 9)
  np.testing.assert_allclose(got, want, atol=2e-4)
  # by hand: a vertical step edge (columns 0..3 dark, 4..7 bright) in one 8 x 8 cell, one block of 1 cell:
  # the column gradient (x[c + 1] - x[c - 1]) is 255 at columns 3 and 4, rows 0..7 -> angle 0, bin 0 only
  step = jnp.zeros((1, 8, 8, 1)).at[:, :, 4:].set(1.0)
  h = np.asarray(hog_descriptor(step, cell=8, block=1))[0]
  np.testing.assert_allclose(h, np.eye(9)[0], atol=1e-6)


def test_gamma_and_blur_jitter():
  from lcd_jax.train import siamese
  x = jnp.asarray(0.1 + 0.8 * np.random.default_rng(0).random((4, 6, 8)), jnp.float32)
  g = np.asarray(siamese.gamma_jitter(jax.random.key(0), x, 0.5))
  # each image is x ** g_i with one g_i in [exp(-0.5), exp(0.5)]
  for i in range(4):
    gi = np.log(g[i, 0, 0]) / np.log(float(x[i, 0, 0]))
    assert np.exp(-0.5) - 1e-4 <= gi <= np.exp(0.5) + 1e-4
    np.testing.assert_allclose(g[i], np.asarray(x[i]) ** gi, rtol=1e-4)
  flat = jnp.full((2, 5, 5), 0.3, jnp.float32)
  np.testing.assert_allclose(np.asarray(siamese.blur_jitter(jax.random.key(1), flat, 1.0)), 0.3, rtol=1e-6)
  delta = jnp.zeros((1, 5, 5), jnp.float32).at[0, 2, 2].set(1.0)
  out = np.asarray(siamese.blur_jitter(jax.random.key(2), delta, 1.0))[0]
  a = 1.0 - out[2, 2]          # centre: 1 + a * (1/4 - 1) -> the blend weight is (1 - centre) / 0.75
  a /= 0.75
  assert 0.0 <= a <= 1.0
  np.testing.assert_allclose([out[2, 1], out[1, 1], out[0, 0]], [a * 0.125, a * 0.0625, 0.0], atol=1e-6)


def test_build_errors():
  config = load_config(SIAMESE)
  for field, value, match in (("head", "mlp", "model.head"), ("distance", "l3", "model.distance"),
                              ("dropout", 1.5, "dropout"), ("input_norm", "x", "input_norm"),
                              ("patch_window", 0, "patch_window"), ("pixel_weight", 1.0, "pixel_weight")):
    bad = apply_overrides(config, {f"model.{field}": value})
    with pytest.raises(LcdError, match=match):
      build_siamese(bad.model)


# --------------------------------------------------------------------------- warm start

def fake_ae_workdir(path, **overrides):
  """An autoencoder workdir (config.json + checkpoint) with known random weights, without training."""
  from lcd_jax.train import loop
  config = apply_overrides(load_config(AE), {"model.input_size": (16, 32), "model.stages": ((2,), (4,)),
                                             "model.lca_dim": 4, **overrides})
  abstract = loop.abstract_state(config)
  rng = np.random.default_rng(3)
  state = jax.tree.map(lambda s: jnp.asarray(rng.standard_normal(s.shape).astype(s.dtype)), abstract)
  os.makedirs(path, exist_ok=True)
  with open(os.path.join(path, "config.json"), "w") as f:
    json.dump(placeholder_free(config), f)
  mngr = checkpoint.manager(str(path))
  checkpoint.save(mngr, 1, state)
  mngr.close()
  return str(path), state.params


def test_warm_start_copies_encoder_only(tmp_path):
  from lcd_jax.train import siamese
  ae_dir, ae_params = fake_ae_workdir(tmp_path / "ae")
  config, module, variables = _model("embedding", **{"init": "autoencoder", "init_from": ae_dir})
  params = siamese.warm_start(variables["params"], config)
  chex.assert_trees_all_close(params["encoder"], ae_params["encoder"])
  chex.assert_trees_all_close(params["head"], variables["params"]["head"])
  assert siamese.warm_start(variables["params"], apply_overrides(config, {"init": "scratch"})) is variables["params"]


def test_warm_start_errors(tmp_path):
  from lcd_jax.train import siamese
  ae_dir, _ = fake_ae_workdir(tmp_path / "ae", **{"model.lca_dim": 6})
  config, module, variables = _model("embedding", **{"init": "autoencoder", "init_from": ae_dir})
  with pytest.raises(LcdError, match="encoder does not fit this model.*lca_enc"):
    siamese.warm_start(variables["params"], config)
  with pytest.raises(LcdError, match="no config.json"):
    siamese.warm_start(variables["params"], apply_overrides(config, {"init_from": str(tmp_path / "nowhere")}))
  with pytest.raises(LcdError, match="init_from"):
    siamese.warm_start(variables["params"], apply_overrides(config, {"init_from": None}))


def test_config_errors(tmp_path):
  from lcd_jax.train import siamese
  config = apply_overrides(load_config(SIAMESE), {"data": f"nordland:{tiny_nordland(tmp_path / 'n.npz')}"})
  with pytest.raises(LcdError, match="model.head=embedding"):
    siamese.prepare(apply_overrides(config, {"loss": "contrastive"}))
  with pytest.raises(LcdError, match="per_group"):
    siamese.prepare(apply_overrides(config, {"loss": "triplet", "model.head": "embedding", "batch_size": 7}))
  with pytest.raises(LcdError, match="config.loss"):
    siamese.prepare(apply_overrides(config, {"loss": "hinge"}))


def test_cutout_and_mirror(tmp_path):
  from lcd_jax.train import siamese
  x = jnp.asarray(np.random.default_rng(0).random((3, 10, 20)), jnp.float32)
  y = np.asarray(jax.jit(siamese.cutout, static_argnums=2)(jax.random.key(0), x, 0.3))
  for i in range(3):
    changed = y[i] != np.asarray(x[i])
    rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
    assert len(rows) == 3 and len(cols) == 6, "one 3 x 6 box per image"
    np.testing.assert_allclose(y[i][changed], float(x[i].mean()), rtol=1e-5)
  # mirror: whole P x K groups flip together, deterministically per step
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{tiny_nordland(tmp_path / 'n.npz')}", "loss": "triplet", "model.head": "embedding",
      "pairs.neg_gap": 3, "pairs.positive_radius": 0, "batch_size": 8, "augment.mirror": True})
  data = siamese.prepare(config)
  b = siamese.get_batch(data, config, 7)
  plain = siamese.get_batch(data, apply_overrides(config, {"augment.mirror": False}), 7)
  flipped = [bool((b["x"][i] != plain["x"][i]).any()) for i in range(8)]
  assert flipped[0::2] == flipped[1::2] and any(flipped)
  for i in np.flatnonzero(flipped):
    np.testing.assert_array_equal(b["x"][i], plain["x"][i][:, ::-1])
  np.testing.assert_array_equal(b["x"], siamese.get_batch(data, config, 7)["x"])


# --------------------------------------------------------------------------- training

def test_train_from_autoencoder_and_load(tmp_path):
  """A few steps of triplet training from an autoencoder's encoder, the val
  metrics file, then the trained workdir through the public API."""
  from lcd_jax.train.loop import train_and_evaluate
  data = tiny_nordland(tmp_path / "nord.npz")
  ae_dir, ae_params = fake_ae_workdir(tmp_path / "ae")
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{data}", "loss": "triplet", "model.head": "embedding", "mining": "semi_hard",
      "init": "autoencoder", "init_from": ae_dir, "pairs.neg_gap": 3, "eval.neg_gap": 3, "tune_fraction": 0.25,
      "batch_size": 8, "num_steps": 4, "warmup_steps": 1, "log_every": 2, "checkpoint_every": 4})
  work = str(tmp_path / "siamese")
  result = train_and_evaluate(config, work, progress=False)
  assert result.summary["step"] == 4 and np.isfinite(result.summary["final"]["loss"])
  with open(os.path.join(work, "val_metrics.json")) as f:
    val = json.load(f)
  assert val["n_frames"] == 8 and val["protocol"]["n_queries"] == 8      # the last fifth of 40 frames
  assert {"r_at_1", "r_at_100p", "ap"} <= set(val["protocol"])
  assert {"accuracy", "precision", "recall", "f1", "roc_auc", "threshold"} <= set(val["pairs"])
  assert os.path.exists(os.path.join(work, "tune_metrics.json"))
  model = lcd_jax.load(work)
  z = model.describe(np.load(data)["winter"][:5])
  assert z.shape == (5, 8) and model.similarity(z, z).shape == (5, 5)
  # four steps moved the encoder away from the autoencoder's weights, but started there
  moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                       model.variables["params"]["encoder"], ae_params["encoder"])
  assert 0 < max(jax.tree.leaves(moved)) < 0.1


def test_workdir_of_an_older_version_loads_with_the_config_files_defaults(tmp_path):
  """A config.json written before a field existed loads with that field from configs/siamese.py,
  the one home of defaults (no default repeated in the model code)."""
  from lcd_jax.train.loop import train_and_evaluate
  data = tiny_nordland(tmp_path / "nord.npz")
  config = apply_overrides(load_config(SIAMESE), {**TINY, "data": f"nordland:{data}", "num_steps": 1,
                                                  "pairs.neg_gap": 3, "eval.neg_gap": 3, "batch_size": 8,
                                                  "warmup_steps": 1, "log_every": 1, "checkpoint_every": 1})
  work = str(tmp_path / "old")
  train_and_evaluate(config, work, progress=False)
  path = os.path.join(work, "config.json")
  with open(path) as f:
    saved = json.load(f)
  for key in ("input_norm", "hog_weight", "whiten", "tta_shifts"):
    del saved["model"][key]
  with open(path, "w") as f:
    json.dump(saved, f)
  model = lcd_jax.load(work)
  defaults = load_config(SIAMESE).model
  assert model.config.model.input_norm == defaults.input_norm and model.config.model.whiten == defaults.whiten
  assert model.describe(np.load(data)["winter"][:2]).shape[0] == 2


def test_checkpoint_selection_keeps_the_step_best_on_the_tune_slice(tmp_path):
  """select.every scores the tune slice every N steps; the workdir's model is the best step's
  parameters (recomputed here from the loaded model), the scores are on disk, and a run resumed
  halfway selects exactly as an unbroken one."""
  from lcd_jax.train import selection
  from lcd_jax.train import siamese as task
  from lcd_jax.train.loop import train_and_evaluate
  data = tiny_nordland(tmp_path / "nord.npz")
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{data}", "loss": "triplet", "model.head": "embedding", "mining": "semi_hard",
      "pairs.neg_gap": 3, "eval.neg_gap": 3, "tune_fraction": 0.25, "batch_size": 8, "num_steps": 6,
      "warmup_steps": 1, "log_every": 2, "checkpoint_every": 2, "learning_rate": 0.05,
      "select.every": 2, "select.metric": "ap"})
  work = str(tmp_path / "run")
  result = train_and_evaluate(config, work, progress=False)
  chosen = selection.load(work, "ap")
  assert sorted(chosen.scores) == [2, 4, 6] and chosen.best_step == max(chosen.scores, key=chosen.scores.get)
  assert result.summary["selected_step"] == chosen.best_step
  model = lcd_jax.load(work)
  data_split = task.prepare(config)
  rescored = task.select_score(model.module, model.variables["params"], config, data_split)
  assert rescored == pytest.approx(chosen.best_score, abs=1e-6)
  # Interrupted after step 2 and resumed: the same scores and the same selected parameters.
  split = str(tmp_path / "split")
  train_and_evaluate(config, split, stop_at_step=2, progress=False)
  train_and_evaluate(config, split, progress=False)
  assert selection.load(split, "ap").scores == pytest.approx(chosen.scores)
  a, b = model.variables["params"], lcd_jax.load(split).variables["params"]
  jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)
  with pytest.raises(LcdError, match="tune_fraction"):
    train_and_evaluate(apply_overrides(config, {"tune_fraction": 0.0}), str(tmp_path / "bad"), progress=False)
  no_loops = "synthetic:frames=300,seed=1,blocks=2,loops=3,speed=0.5,size=32x64,exclude=20"
  with pytest.raises(LcdError, match="no tune slice .* has a loop closure"):
    train_and_evaluate(apply_overrides(config, {"data": no_loops, "tune_fraction": 0.05}), str(tmp_path / "bad2"),
                       progress=False)
  assert not os.path.exists(tmp_path / "bad2")   # refused before anything was written
  # Held-out data of its own instead of a tune slice: scored, and the same step rule.
  other = str(tmp_path / "other")
  train_and_evaluate(apply_overrides(config, {"tune_fraction": 0.0, "select.data": f"nordland:{data},split=val"}),
                     other, progress=False)
  assert sorted(selection.load(other, "ap").scores) == [2, 4, 6]


def test_selection_swaps_in_an_earlier_best_step(tmp_path, monkeypatch):
  """When an earlier step scored best, its parameters (not the last step's) become the model."""
  from lcd_jax.train import selection
  from lcd_jax.train import siamese as task
  from lcd_jax.train.loop import train_and_evaluate
  data = tiny_nordland(tmp_path / "nord.npz")
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{data}", "loss": "triplet", "model.head": "embedding", "mining": "semi_hard",
      "pairs.neg_gap": 3, "eval.neg_gap": 3, "tune_fraction": 0.25, "batch_size": 8, "num_steps": 4,
      "warmup_steps": 1, "log_every": 2, "checkpoint_every": 2, "learning_rate": 0.05, "select.every": 2})
  seen = {}
  real = task.select_score

  def score(module, params, config, data):   # the real score, with step 2 made the best
    seen[len(seen) + 1] = jax.tree.map(np.asarray, params)
    return real(module, params, config, data) + (10.0 if len(seen) == 1 else 0.0)
  monkeypatch.setattr(task, "select_score", score)
  work = str(tmp_path / "run")
  train_and_evaluate(config, work, progress=False)
  assert selection.load(work, "ap").best_step == 2
  loaded = lcd_jax.load(work).variables["params"]
  jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), y), loaded, seen[1])
  assert any(not np.array_equal(np.asarray(x), y) for x, y in zip(jax.tree.leaves(loaded), jax.tree.leaves(seen[2])))
