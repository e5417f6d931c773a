"""Bags of binary words: a flat Hamming k-medians vocabulary of ORB descriptors, TF-IDF vectors
and DBoW2's L1 score.

The `bow` baseline (eval/baselines.py) and the detector's word row (detector/word_row.py) share
it. A vector is the L1-normalised tf x idf histogram of an image's words; two vectors score
s = 1 - 0.5 |v1 - v2|_1 = sum_w min(v1_w, v2_w), in [0, 1]; an image without a keypoint has the
zero vector and no score (-inf).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from lcd_jax.errors import require
from lcd_jax.io_utils import atomic_save_npz, open_npz

DESCRIPTOR_BYTES = 32   # ORB's 256-bit descriptors


@dataclasses.dataclass(frozen=True, eq=False)   # holds arrays: compared by identity
class Vocabulary:
  centres: np.ndarray    # (K, 32) uint8: packed binary word centres
  idf: np.ndarray        # (K,) float32: log(images / images containing the word)
  settings: dict = dataclasses.field(default_factory=dict)   # how its descriptors were made
  unpacked: np.ndarray = dataclasses.field(init=False, repr=False)   # (256, K) float32 bits, for assign_words

  def __post_init__(self):
    object.__setattr__(self, "unpacked", _unpack_centres(self.centres))   # once: half of a frame's assignment

  def __len__(self) -> int:
    return len(self.centres)


def _hamming_to_one(packed_NxB8: np.ndarray, centre_B8: np.ndarray) -> np.ndarray:
  return np.bitwise_count(packed_NxB8 ^ centre_B8[None, :]).sum(axis=1, dtype=np.int64)


def _unpack_centres(centres_KxB8: np.ndarray) -> np.ndarray:
  return np.ascontiguousarray(np.unpackbits(centres_KxB8, axis=1).astype(np.float32).T)


def assign_words(packed_NxB8: np.ndarray, centres_KxB8: np.ndarray, chunk: int = 16384,
                 unpacked: np.ndarray | None = None) -> np.ndarray:
  """Nearest centre (Hamming) of each packed binary descriptor, (N,) int64 (unpacked: the
  centres' `Vocabulary.unpacked` bits, when known)."""
  CT = _unpack_centres(centres_KxB8) if unpacked is None else unpacked
  c_ones = CT.sum(axis=0)
  out = np.empty(len(packed_NxB8), np.int64)
  for lo in range(0, len(packed_NxB8), chunk):
    bits = np.unpackbits(packed_NxB8[lo:lo + chunk], axis=1).astype(np.float32)
    # Hamming = |a| + |c| - 2 a.c, exact for 0/1 vectors (|a| is the same for every centre); one BLAS matmul per chunk
    dist = c_ones[None, :] - 2.0 * (bits @ CT)
    out[lo:lo + chunk] = dist.argmin(axis=1)
  return out


def hamming_kmedians(packed_NxB8: np.ndarray, k: int, rng: np.random.Generator, iters: int = 8) -> np.ndarray:
  """Flat k-medians over packed binary descriptors with Hamming distance.

  DBoW2's clustering in one level: k-means++ seeding, then Lloyd iterations
  whose centroid is the bitwise majority of the members. (N, B/8) uint8 in,
  (k', B/8) uint8 centres out (k' <= k when there are fewer distinct points).
  """
  n = len(packed_NxB8)
  k = min(k, n)
  centres = [packed_NxB8[rng.integers(n)]]
  d_min = _hamming_to_one(packed_NxB8, centres[0]).astype(np.float64)
  for _ in range(1, k):
    p = d_min ** 2
    if p.sum() <= 0:
      break
    centres.append(packed_NxB8[rng.choice(n, p=p / p.sum())])
    d_min = np.minimum(d_min, _hamming_to_one(packed_NxB8, centres[-1]))
  C = np.asarray(centres, np.uint8)
  for _ in range(iters):
    assign = assign_words(packed_NxB8, C)
    order = np.argsort(assign, kind="stable")
    used, starts = np.unique(assign[order], return_index=True)
    bits = np.unpackbits(packed_NxB8[order], axis=1).astype(np.float32)
    sums = np.add.reduceat(bits, starts, axis=0)
    counts = np.diff(np.r_[starts, len(order)])[:, None]
    newC = C.copy()
    newC[used] = np.packbits(sums * 2 > counts, axis=1)  # bitwise majority (ties -> 0)
    if np.array_equal(newC, C):
      break
    C = newC
  return C


def _nonempty(descriptors) -> np.ndarray:
  return np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if descriptors is None else np.asarray(descriptors, np.uint8)


def _words(descriptor_lists, centres, unpacked=None) -> list[np.ndarray]:
  """Word ids of each image's descriptors (one batched assignment)."""
  descs = [_nonempty(d) for d in descriptor_lists]
  if not any(len(d) for d in descs):
    return [np.zeros(0, np.int64) for _ in descs]
  words = assign_words(np.concatenate(descs), centres, unpacked=unpacked)
  return np.split(words, np.cumsum([len(d) for d in descs])[:-1])


def fit(descriptor_lists, *, size: int = 500, seed: int = 0, max_descriptors: int = 50_000,
        settings: dict | None = None) -> Vocabulary:
  """A vocabulary of `size` words from each image's (N_i, 32) ORB descriptors (None = no keypoint)."""
  descs = [_nonempty(d) for d in descriptor_lists]
  require(any(len(d) for d in descs), f"bag of words: none of the {len(descs)} vocabulary images has an ORB keypoint")
  rng = np.random.default_rng(seed)
  allD = np.concatenate(descs)
  if len(allD) > max_descriptors:
    allD = allD[rng.choice(len(allD), max_descriptors, replace=False)]
  centres = hamming_kmedians(allD, size, rng)
  df = np.zeros(len(centres))
  for w in _words(descs, centres):
    df[np.unique(w)] += 1
  idf = np.log(len(descs) / np.maximum(df, 1)).astype(np.float32)
  return Vocabulary(centres, idf, dict(settings or {}))


def vectors(vocab: Vocabulary, descriptor_lists) -> np.ndarray:
  """(N, K) L1-normalised TF-IDF vectors (zero where an image has no keypoint)."""
  V = np.zeros((len(descriptor_lists), len(vocab)), np.float32)
  for i, w in enumerate(_words(descriptor_lists, vocab.centres, vocab.unpacked)):
    if len(w):
      V[i] = np.bincount(w, minlength=len(vocab)) / len(w) * vocab.idf   # tf * idf
  s = V.sum(axis=1, keepdims=True)
  return np.where(s > 0, V / np.where(s > 0, s, 1.0), 0.0).astype(np.float32)


def scores(q_MxK: np.ndarray, db_NxK: np.ndarray) -> np.ndarray:
  """(M, N) L1 scores; -inf where either vector is zero (no keypoint, no score)."""
  q_MxK, db_NxK = np.atleast_2d(q_MxK), np.atleast_2d(db_NxK)
  S = np.zeros((len(q_MxK), len(db_NxK)), np.float32)
  for i, v in enumerate(q_MxK):
    nz = np.flatnonzero(v)   # the few words of the query: sum_w min over them
    if len(nz):
      G = np.take(db_NxK, nz, axis=1)   # np.take gathers columns ~6x faster than fancy indexing
      S[i] = np.minimum(G, v[nz][None, :], out=G).sum(axis=1)
  S[q_MxK.sum(axis=1) == 0] = -np.inf
  S[:, db_NxK.sum(axis=1) == 0] = -np.inf
  return S


def save(path: str, vocab: Vocabulary) -> None:
  """Writes the vocabulary atomically (.npz)."""
  atomic_save_npz(path, centres=vocab.centres, idf=vocab.idf, settings=np.array(json.dumps(vocab.settings)))


def load(path: str) -> Vocabulary:
  """A vocabulary written by `save`; one-line errors for a missing, unreadable or malformed file."""
  with open_npz(path, unreadable="not a readable word vocabulary", fix="fit it again (words.fit) and save it") as z:
    require({"centres", "idf", "settings"} <= set(z.files),
            f"{path}: not a word vocabulary (needs centres, idf, settings); fit it again and save it")
    centres, idf, settings = z["centres"], z["idf"], json.loads(str(z["settings"]))
  return checked(centres, idf, settings, path)


def checked(centres, idf, settings: dict, where: str) -> Vocabulary:
  """A Vocabulary from stored arrays, or a one-line error naming `where` they came from."""
  centres, idf = np.asarray(centres), np.asarray(idf)
  require(centres.ndim == 2 and centres.shape[1] == DESCRIPTOR_BYTES and len(centres) > 0 and idf.shape == (len(centres),),
          f"{where}: malformed word vocabulary (centres {centres.shape}, idf {idf.shape}); fit it again and save it")
  return Vocabulary(centres.astype(np.uint8), idf.astype(np.float32), dict(settings))
