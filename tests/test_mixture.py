"""Mixture training data (`SPEC;SPEC;...`) and joined Siamese relations of several datasets."""

import numpy as np
import pytest

from lcd_jax.data import images as image_io
from lcd_jax.data import mixture, pairs
from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError
from tests.conftest import tiny_nordland


def test_parts_splits_and_drops_blanks():
  """`a;b; ;c` names three specs (blank parts dropped, whitespace stripped); one spec is a list of one."""
  assert mixture.parts("a;b; ;c") == ["a", "b", "c"]
  assert mixture.parts(" npz:/x.npz,gt=gt ") == ["npz:/x.npz,gt=gt"]
  for empty in ("", " ; ;", ";"):
    with pytest.raises(LcdError, match="at least one dataset spec"):
      mixture.parts(empty)


def test_load_parts_and_all_images(tmp_path, tiny_npz):
  """Every part gets the same options (split=train cuts each); all_images stacks every part's images
  (both traversals of a cross-traversal part) resized to one size, in order."""
  nordland = "nordland:" + tiny_nordland(tmp_path / "n.npz", n=40)
  text = f"{nordland}; {tiny_npz}"
  full = mixture.load_parts(text)
  train = mixture.load_parts(text, split="train")
  assert [d.protocol for d in train] == [CROSS_TRAVERSAL, IN_SEQUENCE]
  assert [d.n_frames for d in full] == [40, 48]
  assert [d.n_frames for d in train] == [32, 38]
  assert len(train[0].queries) == 32
  np.testing.assert_array_equal(train[1].frames, full[1].frames[:38])
  imgs = mixture.all_images(text, (16, 32), split="train")
  assert imgs.shape == (32 + 32 + 38, 16, 32) and imgs.dtype == np.uint8
  np.testing.assert_array_equal(imgs[:32], train[0].frames)          # summer, already 16x32
  np.testing.assert_array_equal(imgs[32:64], train[0].queries)       # then winter
  np.testing.assert_array_equal(imgs[64:], image_io.resize(train[1].frames, (16, 32)))
  with pytest.raises(LcdError, match="at least one dataset spec"):
    mixture.load_parts(" ; ")
  one = mixture.load_parts(tiny_npz)
  assert len(one) == 1 and one[0].n_frames == load_dataset(tiny_npz).n_frames


def _cross(n=30):
  frames = np.full((n, 8, 8), 1, np.uint8)
  idx = np.arange(n)
  return Dataset(name="x", protocol=CROSS_TRAVERSAL, frames=frames, queries=frames + 1,
                 gt=np.abs(idx[:, None] - idx[None, :]) <= 1, tolerance=0)


def _loop(n=40):
  """In-sequence: frames 25..34 revisit frames 5..14."""
  gt = np.zeros((n, n), bool)
  gt[np.arange(25, 35), np.arange(5, 15)] = True
  return Dataset(name="s", protocol=IN_SEQUENCE, frames=np.full((n, 8, 8), 7, np.uint8), gt=gt)


def test_join_relations_blocks_and_offsets():
  """Each dataset keeps its relation on the diagonal block, cross-dataset pairs are NEGATIVE, and
  positives / anchors / images / traversal / index are shifted and concatenated in order."""
  a, b = pairs.build_relation(_cross(30), neg_gap=4), pairs.build_relation(_loop(40), neg_gap=4)
  j = pairs.join_relations([a, b])
  na, nb = len(a.rel), len(b.rel)
  assert (na, nb) == (60, 40) and j.rel.shape == (100, 100)
  np.testing.assert_array_equal(j.rel[:na, :na], a.rel)
  np.testing.assert_array_equal(j.rel[na:, na:], b.rel)
  assert (j.rel[:na, na:] == pairs.NEGATIVE).all() and (j.rel[na:, :na] == pairs.NEGATIVE).all()
  assert (j.rel == j.rel.T).all() and (np.diag(j.rel) == pairs.UNKNOWN).all()
  # positives: exactly the two sets, the second shifted by na, and all of them positive in the joined rel
  want = {tuple(p) for p in a.positives} | {(u + na, v + na) for u, v in b.positives}
  assert {tuple(p) for p in j.positives} == want and len(j.positives) == len(a.positives) + len(b.positives)
  assert (j.rel[j.positives[:, 0], j.positives[:, 1]] == pairs.POSITIVE).all()
  np.testing.assert_array_equal(j.anchors, np.r_[a.anchors, b.anchors + na])
  np.testing.assert_array_equal(j.anchors, np.flatnonzero((j.rel == pairs.POSITIVE).any(1)))
  assert j.images.shape == (100, 8, 8)
  assert (j.images[:30] == 1).all() and (j.images[30:60] == 2).all() and (j.images[60:] == 7).all()
  np.testing.assert_array_equal(j.traversal, np.r_[a.traversal, b.traversal])
  np.testing.assert_array_equal(j.index, np.r_[a.index, b.index])
  assert pairs.join_relations([a]) is a
  with pytest.raises(LcdError, match="nothing to join"):
    pairs.join_relations([])


def test_pk_batches_of_a_joined_relation_keep_positives_within_one_dataset():
  """P x K batches drawn from two joined datasets: every positive pair lies inside one dataset,
  every cross-dataset pair is a known negative, and anchors come from both datasets."""
  a, b = pairs.build_relation(_cross(30), neg_gap=4), pairs.build_relation(_loop(40), neg_gap=4)
  j = pairs.join_relations([a, b])
  part = np.r_[np.zeros(len(a.rel), int), np.ones(len(b.rel), int)]
  anchor_parts = set()
  for step in range(8):
    batch = pairs.sample_pk(j, groups=4, per_group=3, seed=0, step=step)
    items, pos, neg = batch["items"], batch["pos"], batch["neg"]
    p = part[items]
    same = p[:, None] == p[None, :]
    assert pos.any() and not (pos & ~same).any()
    assert neg[~same].all()
    for g in range(4):                       # each group: its anchor and K - 1 positives, one dataset
      assert len(set(p[g * 3:(g + 1) * 3])) == 1
    anchor_parts |= set(p[::3].tolist())
    pair = pairs.sample_pairs(j, batch_size=16, seed=0, step=step)
    pos_pairs = pair["label"] == 1
    assert (part[pair["a"][pos_pairs]] == part[pair["b"][pos_pairs]]).all()
    assert (j.rel[pair["a"], pair["b"]] == np.where(pos_pairs, pairs.POSITIVE, pairs.NEGATIVE)).all()
  assert anchor_parts == {0, 1}
