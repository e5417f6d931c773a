"""Task: train seed 000's Siamese network on ground-truth pairs of `config.data`.

Losses (`config.loss`): "bce" (pair logits; concat or embedding head),
"contrastive" (embedding head, margin), "triplet" (embedding head, P x K
batches mined by `config.mining`: batch_all | batch_hard | semi_hard).
Initialisation (`config.init`): "scratch", or "autoencoder": the encoder
weights of the autoencoder workdir `config.init_from`, or, when that is unset,
of an autoencoder the training loop trains first in `<workdir>/pretrain` (`config.pretrain`,
see `pretraining`).
`config.tune_fraction` > 0 holds the last part of the training split out of
training (Siamese and autoencoder alike) and scores it too, for tuning without
touching the validation split. `config.select.every` > 0 picks the training step that scores
best on held-out data (`config.select.data`, else the tune slice; `train/selection.py`).
`finish` scores the validation split: `workdir/val_metrics.json` (and `tune_metrics.json`).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax import api, losses, models
from lcd_jax.api import Model
from lcd_jax.batching import batched
from lcd_jax.data import images as image_io
from lcd_jax.data import mixture
from lcd_jax.data import pairs as pair_data
from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.data.preprocess import augment_batch
from lcd_jax.errors import LcdError, require
from lcd_jax.eval import protocol
from lcd_jax.io_utils import atomic_write_json
from lcd_jax.models import to_model_input, whitening
from lcd_jax.models.siamese import join_members

INITS = ("scratch", "autoencoder")
SELECT_METRICS = ("r_at_1", "r_at_100p", "ap")
PRETRAIN_SUBDIR = "pretrain"


def _size(config) -> tuple[int, int]:
  return tuple(int(v) for v in config.model.input_size)


def _check(config) -> None:
  require(config.loss in losses.LOSSES, f"config.loss={config.loss!r}: use one of {', '.join(losses.LOSSES)}")
  require(config.loss == "bce" or config.model.head == "embedding",
          f"config.loss={config.loss} needs a distance: set --config.model.head=embedding "
          "(the concat head gives logits; train it with --config.loss=bce)")
  require(config.loss != "triplet" or config.mining in losses.MINING,
          f"config.mining={config.mining!r}: use one of {', '.join(losses.MINING)}")
  require(config.init in INITS, f"config.init={config.init!r}: use one of {', '.join(INITS)}")
  require(0.0 <= float(config.tune_fraction) < 1.0, f"config.tune_fraction={config.tune_fraction}: must be in [0, 1)")
  require(int(config.select.every) >= 0 and config.select.metric in SELECT_METRICS,
          f"config.select.every={config.select.every}, metric={config.select.metric!r}: use every >= 0 steps "
          f"(0 = off) and a metric of {', '.join(SELECT_METRICS)}")
  require(int(config.select.every) == 0 or float(config.tune_fraction) > 0 or str(config.select.data),
          f"config.select.every={config.select.every} picks a step on held-out data: set --config.select.data "
          "(a dataset spec not trained on) or --config.tune_fraction (e.g. 0.2) to hold a slice of the training split out")
  if config.loss == "triplet":
    k = int(config.pairs.per_group)
    require(k >= 2 and int(config.batch_size) % k == 0,
            f"config.batch_size={config.batch_size} must be a multiple of config.pairs.per_group={k} (>= 2) "
            "for P x K triplet batches")


def split_datasets(config) -> list[tuple[Dataset, Dataset | None]]:
  """Per part of `config.data` (`SPEC;SPEC;...`): (training part, tuning part or None) of `config.split`."""
  out = []
  f = float(config.tune_fraction)
  for ds in mixture.load_parts(config.data, split=config.split):
    if f <= 0:
      out.append((ds, None))
    else:
      tune = ds.split("val", f)
      out.append((ds.split("train", f), dataclasses.replace(tune, name=f"{ds.name} tune slice (last {f:g})")))
  return out


def build_model(config):
  return models.build(config.model)


def prepare(config):
  _check(config)
  split = split_datasets(config)
  size = _size(config)
  relation = pair_data.join_relations([
      pair_data.build_relation(train_ds, int(config.pairs.neg_gap), images=image_io.resize(train_ds.all_images(), size),
                               positive_radius=int(config.pairs.positive_radius))
      for train_ds, _ in split])
  hard = float(config.pairs.hard_fraction)
  neighbours = pair_data.confusable_neighbours(relation, 8) if config.loss == "triplet" and hard > 0 else None
  # Only parts whose tune slice revisits a place can score a model.
  tunes = [t for _, t in split if t is not None and t.gt is not None and t.gt.any()]
  select = None
  if int(config.select.every) > 0:
    where = str(config.select.data)
    select = [d for d in mixture.load_parts(where) if d.gt is not None and d.gt.any()] if where else tunes
    require(select, f"config.select.every={config.select.every}: "
                    + (f"select.data={where} has no loop closure to score" if where else
                       f"no tune slice of {config.data} has a loop closure (tune_fraction={config.tune_fraction}); "
                       "raise --config.tune_fraction, train on longer sequences or name held-out --config.select.data"))
  return {"relation": relation, "neighbours": neighbours, "train": [d for d, _ in split], "tune": tunes or None,
          "select": select}


def init_params(module, rng, config):
  return models.init_params(module, config.model, rng)


# --------------------------------------------------------------------------- initialisation

def pretrain_config(config, n_train_frames: int | None = None):
  """The autoencoder config trained for `init=autoencoder` without `init_from`:
  `config.pretrain` with the data, split, seed and encoder shape of `config`
  (and, with tune_fraction, only the frames the Siamese trains on)."""
  c = config.pretrain.copy_and_resolve_references()
  data = str(config.data)
  if n_train_frames is not None and float(config.tune_fraction) > 0:
    require(len(mixture.parts(data)) == 1, "config.init=autoencoder with tune_fraction > 0 needs one dataset "
                                           "in config.data (pretrain with config.init_from instead)")
    data = f"{data},limit={int(n_train_frames)}"  # limit applies after the split
  with c.unlocked():
    c.data, c.split, c.seed = data, str(config.split), int(config.seed)
    c.model.input_size = tuple(config.model.input_size)
    c.model.stages = tuple(tuple(s) for s in config.model.stages)
    c.model.lca_dim = int(config.model.lca_dim)
    c.model.activation = str(config.model.activation)
  return c


def encoder_source(init_dir: str):
  """(model config, encoder params) of a trained workdir (autoencoder or Siamese)."""
  model = api.load(init_dir)
  params = model.variables["params"]
  require("encoder" in params, f"{init_dir}: this workdir's model has no encoder to initialise from; "
                               "pass an autoencoder (configs/deconvnet_ae.py) workdir as --config.init_from")
  return model.config.model, params["encoder"]


def load_encoder(params, encoder, source: str):
  """`params` with its encoder replaced by `encoder`, which must have the same tree and shapes."""
  want = jax.tree_util.tree_flatten_with_path(params["encoder"])[0]
  got = jax.tree_util.tree_flatten_with_path(encoder)[0]
  want_shapes = {jax.tree_util.keystr(k): np.shape(v) for k, v in want}
  got_shapes = {jax.tree_util.keystr(k): np.shape(v) for k, v in got}
  if want_shapes != got_shapes:
    diff = sorted(k for k in set(want_shapes) | set(got_shapes) if want_shapes.get(k) != got_shapes.get(k))
    k = diff[0]
    raise LcdError(f"{source}: its encoder does not fit this model ({k}: {got_shapes.get(k)} there, "
                   f"{want_shapes.get(k)} here); use the same model.input_size, model.stages and "
                   "model.lca_dim as that autoencoder, or --config.init=scratch")
  enc = jax.tree.map(lambda w, v: jnp.asarray(v, dtype=jnp.asarray(w).dtype), params["encoder"], encoder)
  return {**params, "encoder": enc}


def pretraining(config, workdir: str):
  """(autoencoder config, its workdir) that the loop trains first for init=autoencoder without
  init_from, in `<workdir>/pretrain`; None when nothing needs pretraining."""
  if config.init != "autoencoder" or config.init_from is not None:
    return None
  train_ds, _ = split_datasets(config)[0]
  return pretrain_config(config, train_ds.n_frames), os.path.join(workdir, PRETRAIN_SUBDIR)


def warm_start(params, config, workdir: str | None = None):
  """init=autoencoder: encoder weights from `init_from`, or from the autoencoder the loop trained
  in `<workdir>/pretrain` (`pretraining`)."""
  if config.init == "scratch":
    return params
  init_from = config.init_from
  if init_from is None:
    require(workdir is not None,
            "config.init=autoencoder without config.init_from needs the workdir to pretrain in; "
            "pass --config.init_from=AE_WORKDIR (train one with configs/deconvnet_ae.py)")
    init_from = os.path.join(workdir, PRETRAIN_SUBDIR)
  source, encoder = encoder_source(init_from)
  theirs, ours = str(source.get("activation", "elu")), str(config.model.activation)
  require(theirs == ours, f"{init_from}: its encoder uses activation {theirs}, this model {ours}; "
                          f"set --config.model.activation={theirs}")
  return load_encoder(params, encoder, init_from)


# --------------------------------------------------------------------------- loss

def cutout(rng: jax.Array, x_BxHxW: jax.Array, fraction: float) -> jax.Array:
  """Per image, one rectangle of `fraction` of each side (anywhere) set to the image's mean:
  the embedding must not hang on any one part of the view (seasons change parts of it)."""
  b, h, w = x_BxHxW.shape
  ch, cw = max(1, int(round(h * fraction))), max(1, int(round(w * fraction)))
  k_y, k_x = jax.random.split(rng)
  y0 = jax.random.randint(k_y, (b, 1, 1), 0, h - ch + 1)
  x0 = jax.random.randint(k_x, (b, 1, 1), 0, w - cw + 1)
  yy, xx = jnp.arange(h)[None, :, None], jnp.arange(w)[None, None, :]
  box_BxHxW = (yy >= y0) & (yy < y0 + ch) & (xx >= x0) & (xx < x0 + cw)
  return jnp.where(box_BxHxW, x_BxHxW.mean(axis=(1, 2), keepdims=True), x_BxHxW)


def gamma_jitter(rng: jax.Array, x_BxHxW: jax.Array, amount: float) -> jax.Array:
  """Per image x ** g, log g ~ U(-amount, amount): a non-linear change of tone
  (snow, low sun) that brightness / contrast jitter cannot make. x in [0, 1]."""
  g_B = jnp.exp(jax.random.uniform(rng, (x_BxHxW.shape[0],), minval=-amount, maxval=amount))
  return jnp.power(jnp.clip(x_BxHxW, 1e-6, 1.0), g_B[:, None, None])


def blur_jitter(rng: jax.Array, x_BxHxW: jax.Array, amount: float) -> jax.Array:
  """Per image a blend towards its [1, 2, 1] / 4 (separable, edge-replicated) 3 x 3 blur,
  by a weight ~ U(0, amount): focus, motion and snow-softened detail."""
  p = jnp.pad(x_BxHxW, ((0, 0), (1, 1), (1, 1)), mode="edge")
  v = 0.25 * p[:, :-2] + 0.5 * p[:, 1:-1] + 0.25 * p[:, 2:]
  blurred = 0.25 * v[:, :, :-2] + 0.5 * v[:, :, 1:-1] + 0.25 * v[:, :, 2:]
  a_B = jax.random.uniform(rng, (x_BxHxW.shape[0],), minval=0.0, maxval=amount)[:, None, None]
  return x_BxHxW + a_B * (blurred - x_BxHxW)


def loss_fn(module, config):
  kind, margin, augment = config.loss, float(config.margin), config.augment
  mining = losses.MINING.get(config.mining)

  def aug(rng, x_BxHxW):
    x = to_model_input(x_BxHxW)[..., 0]
    if augment.enabled:
      k_photo, k_cut = jax.random.split(rng)
      k_gamma, k_blur = jax.random.split(jax.random.fold_in(rng, 1))  # old configs keep their keys
      if float(augment.get("gamma", 0.0)) > 0:
        x = gamma_jitter(k_gamma, x, float(augment.gamma))
      if float(augment.get("blur", 0.0)) > 0:
        x = blur_jitter(k_blur, x, float(augment.blur))
      x = augment_batch(k_photo, x, brightness=float(augment.brightness), contrast=float(augment.contrast),
                        shift=int(augment.shift))
      if float(augment.cutout) > 0:
        x = cutout(k_cut, x, float(augment.cutout))
    return x[..., None]

  def fn(params, batch, rng):
    k_aug, k_drop = jax.random.split(rng)
    variables = {"params": params}
    if kind == "triplet" and int(module.members) > 1:  # an ensemble: every member on its own distances
      es = module.apply(variables, aug(k_aug, batch["x"]), train=True, method="member_embeddings",
                        rngs={"dropout": k_drop})
      per = [mining(module.apply(variables, e, e, method="distance_matrix"), batch["pos"], batch["neg"], margin)
             for e in es]
      loss, active = sum(l for l, _ in per) / len(per), sum(a for _, a in per) / len(per)
      z = join_members(es)
      D = module.apply(variables, z, z, method="distance_matrix")
    elif kind == "triplet":
      z = module.apply(variables, aug(k_aug, batch["x"]), train=True, rngs={"dropout": k_drop})
      D = module.apply(variables, z, z, method="distance_matrix")
      loss, active = mining(D, batch["pos"], batch["neg"], margin)
    if kind == "triplet":
      d_pos = jnp.sum(jnp.where(batch["pos"], D, 0.0)) / jnp.maximum(jnp.sum(batch["pos"]), 1)
      d_neg = jnp.sum(jnp.where(batch["neg"], D, 0.0)) / jnp.maximum(jnp.sum(batch["neg"]), 1)
      return loss, {"active": active, "d_pos": d_pos, "d_neg": d_neg}
    b = batch["a"].shape[0]
    x = aug(k_aug, jnp.concatenate([batch["a"], batch["b"]]))
    k_enc, k_head = jax.random.split(k_drop)
    z = module.apply(variables, x, train=True, rngs={"dropout": k_enc})
    za, zb = z[:b], z[b:]
    label = batch["label"]
    if kind == "bce":
      logits = module.apply(variables, za, zb, train=True, method="pair_logits", rngs={"dropout": k_head})
      acc = jnp.mean((logits >= 0) == (label > 0.5))
      return losses.bce_with_logits(logits, label), {"accuracy": acc}
    d = module.apply(variables, za, zb, method="pair_distance")
    same = label > 0.5
    metrics = {"d_pos": jnp.sum(jnp.where(same, d, 0)) / jnp.maximum(jnp.sum(same), 1),
               "d_neg": jnp.sum(jnp.where(same, 0, d)) / jnp.maximum(jnp.sum(~same), 1)}
    return losses.contrastive_loss(d, same, margin), metrics
  return fn


def get_batch(data, config, step: int) -> dict:
  rel = data["relation"]
  seed, bs = int(config.seed), int(config.batch_size)
  mirror = bool(config.augment.enabled and config.augment.mirror)
  flips = np.random.default_rng([seed, int(step), 21])
  if config.loss == "triplet":
    k = int(config.pairs.per_group)
    pk = pair_data.sample_pk(rel, bs // k, k, seed, step, neighbours=data.get("neighbours"),
                             hard_fraction=float(config.pairs.hard_fraction))
    x = rel.images[pk["items"]]
    if mirror:  # a mirrored place is a new place: flip whole groups, so positives stay aligned
      x = np.where(np.repeat(flips.random(bs // k) < 0.5, k)[:, None, None], x[:, :, ::-1], x)
    return {"x": x, "pos": pk["pos"], "neg": pk["neg"]}
  p = pair_data.sample_pairs(rel, bs, seed, step)
  a, b = rel.images[p["a"]], rel.images[p["b"]]
  if mirror:
    f = (flips.random(bs) < 0.5)[:, None, None]
    a, b = np.where(f, a[:, :, ::-1], a), np.where(f, b[:, :, ::-1], b)
  return {"a": a, "b": b, "label": p["label"]}


def after_training(module, params, config, data):
  """model.whiten = "pairs": fits every descriptor part's whitening map (models/whitening.py) on
  the training pool's positive pairs, as `describe` sees those images (test-time shifts included)."""
  if str(config.model.whiten) == "none":
    return params
  rel = data["relation"]
  fn = jax.jit(lambda v, x: module.apply(v, to_model_input(x), method="eval_parts"))
  variables = {"params": params}
  parts = batched(lambda x: fn(variables, x), rel.images, int(config.eval.batch_size))
  fitted = dict(params)
  for name, x in parts.items():
    fitted[f"{whitening.PREFIX}{name}"] = whitening.fit(x, rel.positives, float(config.model.whiten_shrink),
                                                        int(config.model.whiten_dims[name]))
  return fitted


# --------------------------------------------------------------------------- evaluation

def _scalars(d: dict) -> dict:
  return {k: (float(v) if isinstance(v, (float, np.floating)) else int(v))
          for k, v in d.items() if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)}


def _similarity(model, dataset: Dataset, config) -> np.ndarray:
  bs = int(config.eval.batch_size)
  db = model.describe(dataset.frames, batch_size=bs)
  q = db if dataset.queries is None else model.describe(dataset.queries, batch_size=bs)
  return model.similarity(q, db)


def evaluate(model, dataset: Dataset, config) -> dict:
  """Protocol metrics (R@1, R@100P, AP) and pair metrics of a trained Siamese `model` on `dataset`."""
  S = _similarity(model, dataset, config)
  place = _scalars(protocol.evaluate_similarity(S, dataset))
  in_seq = dataset.protocol == IN_SEQUENCE
  pairs, labels = protocol.balanced_pairs(dataset.gt, neg_gap=int(config.eval.neg_gap), in_sequence=in_seq,
                                          rng=np.random.default_rng(int(config.seed)),
                                          max_pairs=int(config.eval.max_pairs))
  scores = S[pairs[:, 0], pairs[:, 1]]
  if model.config.model.head == "concat":
    threshold, rule = 0.0, "sigmoid 0.5 (logit 0)"
  else:
    threshold, rule = protocol.choose_threshold(scores, labels), "chosen on these pairs (best accuracy)"
  pair = _scalars(protocol.pair_metrics(scores, labels, threshold))
  return {"dataset": dataset.name, "protocol_name": dataset.protocol, "n_frames": dataset.n_frames,
          "protocol": place, "pairs": {**pair, "n_pairs": int(len(labels))}, "threshold_rule": rule}


def _mean_metrics(runs: list[dict]) -> dict:
  """One metrics dict of several datasets' (`evaluate`'s form): their means, and each run under "parts"."""
  if len(runs) == 1:
    return runs[0]
  mean = lambda key: {k: float(np.mean([r[key][k] for r in runs])) for k in runs[0][key]
                      if all(k in r[key] for r in runs)}
  return {"dataset": mixture.SEPARATOR.join(r["dataset"] for r in runs), "protocol_name": "mean of parts",
          "protocol": mean("protocol"), "pairs": mean("pairs"), "threshold_rule": runs[0]["threshold_rule"],
          "parts": runs}


def select_score(module, params, config, data) -> float:
  """`config.select.metric` on the held-out selection data (the mean over its parts), for
  `train/selection.py`: `config.select.data`, or else the tune slice. Whitening maps are fitted
  only after training, so a step is scored on the unwhitened descriptor (an unfitted map that
  keeps `whiten_dims` would crop it)."""
  if module.whiten != "none":
    module = module.clone(whiten="none")
    params = {k: v for k, v in params.items() if not k.startswith(whitening.PREFIX)}
  model = Model(config=config, module=module, variables={"params": params})
  metric = str(config.select.metric)
  return float(np.mean([protocol.evaluate_similarity(_similarity(model, ds, config), ds)[metric]
                        for ds in data["select"]]))


def finish(module, params, config, data, workdir):
  model = Model(config=config, module=module, variables={"params": params})
  out = {}
  vals = [ds for ds in mixture.load_parts(config.data, split="val") if ds.gt is not None and ds.gt.any()]
  if vals:
    out["val"] = _mean_metrics([evaluate(model, ds, config) for ds in vals])
    atomic_write_json(os.path.join(workdir, "val_metrics.json"), out["val"])
  else:
    print(f"{config.data}: its validation split has no loop closures; no val_metrics.json "
          f"(evaluate with lcd eval --workdir {workdir} --dataset SPEC)")
  if data.get("tune"):
    out["tune"] = _mean_metrics([evaluate(model, ds, config) for ds in data["tune"]])
    atomic_write_json(os.path.join(workdir, "tune_metrics.json"), out["tune"])
  return {f"{name}_{k}": v for name, m in out.items() for k, v in {**m["protocol"], **{
      f"pair_{pk}": pv for pk, pv in m["pairs"].items()}}.items()
          if k in ("r_at_1", "r_at_100p", "ap", "pair_accuracy", "pair_f1", "pair_roc_auc")}
