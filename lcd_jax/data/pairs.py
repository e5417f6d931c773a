"""Training pairs, triplets and P x K batches from a dataset's ground truth
(seed 000's createInputOutput), deterministic in (seed, step).

Every image of the training split is an *item* of a pool: for in-sequence data
the frames 0..N-1; for cross-traversal data the database frames 0..N-1, then
the queries N..N+M-1. `Relation` holds, for every pair of items, whether it is
a known positive (+1), a known negative (-1) or neither (0, never used):
- in-sequence: positive when G marks the pair (either order); negative when
  |i - j| >= neg_gap and j is at least neg_gap frames from every true entry of
  row i (and i from those of row j).
- cross-traversal (query t, database i): positive when G[t, i] (Nordland:
  |t - i| <= 1, so summer i pairs with winter i-1, i, i+1 and the reverse);
  negative when |t - i| >= neg_gap and i is at least neg_gap frames from every
  true entry of row t. Two items of the same traversal: negative when
  |i - j| >= neg_gap, never positive.
This matches the pair rule of PROTOCOL.md; pairs of either order are drawn, as
seed 000's concatenation head is not symmetric.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lcd_jax.data import images as image_io
from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.errors import require

POSITIVE, UNKNOWN, NEGATIVE = 1, 0, -1
_SALT_PAIRS, _SALT_PK, _SALT_TRIPLETS = 11, 12, 13


def far_from_true(gt_MxN: np.ndarray, gap: int) -> np.ndarray:
  """(M, N) bool: column j is at least `gap` columns from every true entry of its row."""
  m, n = gt_MxN.shape
  cs = np.concatenate([np.zeros((m, 1), np.int32), np.cumsum(gt_MxN, axis=1, dtype=np.int32)], axis=1)
  cols = np.arange(n)
  lo = np.clip(cols - (gap - 1), 0, n)
  hi = np.clip(cols + gap, 0, n)
  return (cs[:, hi] - cs[:, lo]) == 0


@dataclasses.dataclass
class Relation:
  """Items of a dataset split and the +1 / -1 / 0 relation between every two of them."""
  images: np.ndarray          # (U, H, W) uint8
  rel: np.ndarray             # (U, U) int8, symmetric, zero diagonal
  traversal: np.ndarray       # (U,) 0 = database / sequence, 1 = queries
  index: np.ndarray           # (U,) frame index inside its traversal
  positives: np.ndarray       # (P, 2) every ordered positive pair (u, v)
  anchors: np.ndarray         # items with at least one positive


def build_relation(dataset: Dataset, neg_gap: int, images: np.ndarray | None = None,
                   positive_radius: int = -1) -> Relation:
  """The pool of `dataset` (images optionally already resized) and its relation.

  positive_radius >= 0 (cross-traversal only): train only on the true entries
  with |t - i| <= positive_radius (e.g. 0: Nordland's exact same frame, not its
  neighbours 10 s down the line); the others become "unknown", never negatives.
  """
  require(dataset.gt is not None, f"{dataset.name}: Siamese training needs ground truth; pass gt=FILE in the spec")
  require(neg_gap >= 1, f"neg_gap={neg_gap}: must be at least 1 frame")
  gt = np.asarray(dataset.gt, bool)
  if dataset.protocol == IN_SEQUENCE:
    n = len(dataset.frames)
    g = np.tril(gt, -1)
    g = g | g.T
    idx = np.arange(n)
    far = far_from_true(g, neg_gap)
    neg = far & far.T & (np.abs(idx[:, None] - idx[None, :]) >= neg_gap)
    rel = np.where(g, POSITIVE, np.where(neg, NEGATIVE, UNKNOWN)).astype(np.int8)
    traversal, index = np.zeros(n, np.int8), idx
    pool = dataset.frames if images is None else images
  else:
    m, n = gt.shape
    t, i = np.arange(m)[:, None], np.arange(n)[None, :]
    cross_neg = far_from_true(gt, neg_gap) & (np.abs(t - i) >= neg_gap)
    pos = gt & (np.abs(t - i) <= positive_radius) if positive_radius >= 0 else gt
    cross = np.where(pos, POSITIVE, np.where(cross_neg, NEGATIVE, UNKNOWN)).astype(np.int8)  # (M, N)
    def same(k):
      a = np.arange(k)
      return np.where(np.abs(a[:, None] - a[None, :]) >= neg_gap, NEGATIVE, UNKNOWN).astype(np.int8)
    rel = np.block([[same(n), cross.T], [cross, same(m)]])
    traversal = np.r_[np.zeros(n, np.int8), np.ones(m, np.int8)]
    index = np.r_[np.arange(n), np.arange(m)]
    pool = dataset.all_images() if images is None else images
  np.fill_diagonal(rel, UNKNOWN)
  require(len(pool) == len(rel), f"{dataset.name}: {len(pool)} images for {len(rel)} pool items")
  positives = np.argwhere(rel == POSITIVE)
  require(len(positives) > 0, f"{dataset.name}: the ground truth of this split has no loop closures, "
                              "so there are no positive pairs to train on; use a split or dataset with loops")
  require(bool((rel == NEGATIVE).any()), f"{dataset.name}: no pair is at least neg_gap={neg_gap} frames apart; "
                                         "lower --config.pairs.neg_gap")
  anchors = np.flatnonzero((rel == POSITIVE).any(1))
  return Relation(images=pool, rel=rel, traversal=traversal, index=index, positives=positives, anchors=anchors)


def join_relations(relations: list[Relation]) -> Relation:
  """One pool of several datasets' items: each keeps its own relation, and two items of
  different datasets are known negatives (different places)."""
  require(len(relations) > 0, "join_relations: nothing to join")
  if len(relations) == 1:
    return relations[0]
  sizes = [len(r.rel) for r in relations]
  starts = np.r_[0, np.cumsum(sizes)[:-1]]
  rel = np.full((sum(sizes),) * 2, NEGATIVE, np.int8)
  for r, s in zip(relations, starts):
    rel[s:s + len(r.rel), s:s + len(r.rel)] = r.rel
  return Relation(images=np.concatenate([r.images for r in relations]), rel=rel,
                  traversal=np.concatenate([r.traversal for r in relations]),
                  index=np.concatenate([r.index for r in relations]),
                  positives=np.concatenate([r.positives + s for r, s in zip(relations, starts)]),
                  anchors=np.concatenate([r.anchors + s for r, s in zip(relations, starts)]))


def _rng(seed: int, step: int, salt: int) -> np.random.Generator:
  return np.random.default_rng([int(seed), int(step), salt])


def _negatives_for(relation: Relation, anchors_B: np.ndarray, rng: np.random.Generator,
                   other_traversal: np.ndarray | None = None, tries: int = 16) -> np.ndarray:
  """One known negative per anchor, from the anchor's row (same traversal as
  `other_traversal` when given); rejection sampling, then the whole row as fallback."""
  u = len(relation.rel)
  out = np.empty(len(anchors_B), np.int64)
  cand = rng.integers(0, u, size=(len(anchors_B), tries))
  ok = relation.rel[anchors_B[:, None], cand] == NEGATIVE
  if other_traversal is not None:
    ok &= relation.traversal[cand] == other_traversal[:, None]
  first = ok.argmax(1)
  hit = ok.any(1)
  out[hit] = cand[hit, first[hit]]
  for k in np.flatnonzero(~hit):
    row = relation.rel[anchors_B[k]] == NEGATIVE
    if other_traversal is not None and (row & (relation.traversal == other_traversal[k])).any():
      row &= relation.traversal == other_traversal[k]
    if not row.any():  # an anchor with no negative at all: any negative pair's second item
      row = (relation.rel == NEGATIVE).any(0)
    out[k] = rng.choice(np.flatnonzero(row))
  return out


def sample_pairs(relation: Relation, batch_size: int, seed: int, step: int) -> dict:
  """A balanced batch: batch_size // 2 positive pairs, the rest negatives that
  share the positives' first items (the same row, as PROTOCOL.md draws them),
  the second item from the same traversal as the positive's.
  Returns {"a", "b": (B,) item ids, "label": (B,) float32 1 / 0}."""
  rng = _rng(seed, step, _SALT_PAIRS)
  n_pos = batch_size // 2
  n_neg = batch_size - n_pos
  pos = relation.positives[rng.integers(0, len(relation.positives), n_pos)]
  src = pos[rng.integers(0, n_pos, n_neg)] if n_pos else relation.positives[rng.integers(0, len(relation.positives), n_neg)]
  neg_b = _negatives_for(relation, src[:, 0], rng, other_traversal=relation.traversal[src[:, 1]])
  a = np.r_[pos[:, 0], src[:, 0]]
  b = np.r_[pos[:, 1], neg_b]
  label = np.r_[np.ones(n_pos, np.float32), np.zeros(n_neg, np.float32)]
  return {"a": a.astype(np.int64), "b": b.astype(np.int64), "label": label}


def sample_triplets(relation: Relation, batch_size: int, seed: int, step: int) -> dict:
  """batch_size (anchor, positive, negative) item triplets: {"a", "p", "n"}."""
  rng = _rng(seed, step, _SALT_TRIPLETS)
  pos = relation.positives[rng.integers(0, len(relation.positives), batch_size)]
  neg = _negatives_for(relation, pos[:, 0], rng, other_traversal=relation.traversal[pos[:, 1]])
  return {"a": pos[:, 0].astype(np.int64), "p": pos[:, 1].astype(np.int64), "n": neg.astype(np.int64)}


def confusable_neighbours(relation: Relation, k: int, size: tuple[int, int] = (8, 16)) -> np.ndarray:
  """(U, k) for every item the k known negatives that look most like it in a
  cheap descriptor (area-downsampled, standardised pixels; cosine): places a
  random batch rarely puts side by side, so that in-batch mining finds hard negatives."""
  x = image_io.resize(relation.images, size).reshape(len(relation.images), -1).astype(np.float32)
  x -= x.mean(1, keepdims=True)
  x /= np.linalg.norm(x, axis=1, keepdims=True) + 1e-6
  out = np.empty((len(x), k), np.int64)
  for lo in range(0, len(x), 512):
    S = x[lo:lo + 512] @ x.T
    S[relation.rel[lo:lo + 512] != NEGATIVE] = -np.inf
    out[lo:lo + 512] = np.argsort(-S, axis=1, kind="stable")[:, :k]
  return out


def sample_pk(relation: Relation, groups: int, per_group: int, seed: int, step: int,
              neighbours: np.ndarray | None = None, hard_fraction: float = 0.0) -> dict:
  """A P x K batch for triplet mining: P anchors that are known negatives of
  one another, each with K - 1 of its positives (repeats when it has fewer,
  which are positives of one another as two augmentations of one image).
  With `neighbours` (from `confusable_neighbours`), about `hard_fraction` of
  the anchors are look-alikes of anchors already drawn.
  Returns {"items": (P*K,) ids, "pos", "neg": (P*K, P*K) bool masks}."""
  require(per_group >= 2, f"pairs.per_group={per_group}: a P x K batch needs K >= 2 images per place")
  rng = _rng(seed, step, _SALT_PK)
  chosen: list[int] = []
  order = rng.permutation(relation.anchors)
  n_hard = int(round(groups * hard_fraction)) if neighbours is not None else 0
  has_pos = np.zeros(len(relation.rel), bool)
  has_pos[relation.anchors] = True

  def fits(u) -> bool:  # an anchor must be a known negative of every kept one
    return has_pos[u] and u not in chosen and (not chosen or bool(np.all(relation.rel[u, chosen] == NEGATIVE)))

  for u in order:
    if len(chosen) >= groups - n_hard:
      break
    if fits(u):
      chosen.append(int(u))
      # a look-alike of this anchor joins the batch as another anchor, while hard slots remain
      if n_hard and len(chosen) < groups:
        for v in rng.permutation(neighbours[u]):
          if fits(v):
            chosen.append(int(v))
            n_hard -= 1
            break
  for u in order:  # fill what the look-alikes did not
    if len(chosen) >= groups:
      break
    if fits(u):
      chosen.append(int(u))
  while len(chosen) < groups:  # tiny datasets: allow anchors of unknown relation (masks drop those pairs)
    chosen.append(int(order[rng.integers(len(order))]))
  items = []
  for u in chosen:
    mates = np.flatnonzero(relation.rel[u] == POSITIVE)
    pick = rng.choice(mates, per_group - 1, replace=len(mates) < per_group - 1)
    items.extend([u, *pick.tolist()])
  items = np.asarray(items, np.int64)
  pos, neg = batch_masks(relation, items)
  return {"items": items, "pos": pos, "neg": neg}


def batch_masks(relation: Relation, items_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Known-positive and known-negative masks of a batch of items (a repeated
  item is a positive of itself: two augmentations of one image)."""
  r = relation.rel[items_B[:, None], items_B[None, :]]
  same = items_B[:, None] == items_B[None, :]
  eye = np.eye(len(items_B), dtype=bool)
  return ((r == POSITIVE) | same) & ~eye, r == NEGATIVE
