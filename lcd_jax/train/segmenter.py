"""Task: train the SegNet-style segmenter on the world's per-pixel labels
(0 sky, 1 floor, 2 wall, 3 dynamic), class-weighted softmax cross-entropy.

Any dataset whose `extras["labels"]` holds (N, H, W) integer labels works; the
procedural world (`synthetic:` specs) provides them.
"""

from __future__ import annotations

import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax

from lcd_jax import models
from lcd_jax.data import images as image_io
from lcd_jax.data.preprocess import augment_batch
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import require
from lcd_jax.io_utils import save_figure
from lcd_jax.models import to_model_input

CLASS_NAMES = ("sky", "floor", "wall", "dynamic")


def resize_labels(labels_NxHxW: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """Nearest-neighbour resize of integer label maps (area averaging would invent classes)."""
  h, w = size
  if labels_NxHxW.shape[-2:] == (h, w):
    return labels_NxHxW
  return np.stack([cv2.resize(lab, (w, h), interpolation=cv2.INTER_NEAREST) for lab in labels_NxHxW])


def labelled_data(config, split: str) -> dict:
  """{"images", "labels"} of a split at the model's input size."""
  ds = load_dataset(config.data, split=split)
  labels = ds.extras.get("labels")
  require(labels is not None and np.shape(labels)[:1] == (ds.n_frames,),
          f"{config.data}: no per-pixel labels in this dataset; the segmenter trains on a synthetic: world")
  size = tuple(int(v) for v in config.model.input_size)
  return {"images": image_io.resize(ds.frames, size),
          "labels": resize_labels(np.asarray(labels, np.uint8), size)}


def build_model(config):
  return models.build(config.model)


def prepare(config):
  data = labelled_data(config, config.split)
  require(int(data["labels"].max()) < int(config.model.num_classes),
          f"{config.data}: labels reach {int(data['labels'].max())} but config.model.num_classes="
          f"{config.model.num_classes}; raise num_classes")
  return data


def init_params(module, rng, config):
  return models.init_params(module, config.model, rng)


def warm_start(params, config, workdir=None):
  return params


def weighted_cross_entropy(logits_BxHxWxC, labels_BxHxW, class_weights_C):
  """Mean of per-pixel cross-entropy weighted by the pixel's class weight (normalised by the weights)."""
  ce = optax.softmax_cross_entropy_with_integer_labels(logits_BxHxWxC, labels_BxHxW)
  w = class_weights_C[labels_BxHxW]
  return jnp.sum(ce * w) / jnp.maximum(jnp.sum(w), 1e-8)


def loss_fn(module, config):
  weights_C = jnp.asarray(tuple(float(v) for v in config.class_weights), jnp.float32)
  augment = config.augment

  def fn(params, batch, rng):
    x = to_model_input(batch["image"])
    labels = batch["label"].astype(jnp.int32)
    if augment.enabled:
      # Photometric jitter only: a shift would have to move the labels too.
      x = augment_batch(rng, x[..., 0], brightness=augment.brightness, contrast=augment.contrast)[..., None]
    logits, _ = module.apply({"params": params}, x)
    loss = weighted_cross_entropy(logits, labels, weights_C)
    pred = jnp.argmax(logits, axis=-1)
    dyn = labels == 3
    return loss, {"pixel_accuracy": jnp.mean(pred == labels),
                  "dynamic_recall": jnp.sum((pred == 3) & dyn) / jnp.maximum(jnp.sum(dyn), 1)}
  return fn


def get_batch(data, config, step: int) -> dict:
  n = len(data["images"])
  idx = np.random.default_rng([int(config.seed), int(step)]).integers(0, n, int(config.batch_size))
  images, labels = data["images"][idx], data["labels"][idx]
  flip = np.random.default_rng([int(config.seed), int(step), 1]).random(len(idx)) < 0.5
  if config.augment.enabled:  # a mirrored street is still a street
    images = np.where(flip[:, None, None], images[:, :, ::-1], images)
    labels = np.where(flip[:, None, None], labels[:, :, ::-1], labels)
  return {"image": images, "label": labels}


def confusion(pred_N, label_N, num_classes: int) -> np.ndarray:
  return np.bincount(label_N.astype(np.int64) * num_classes + pred_N, minlength=num_classes ** 2
                     ).reshape(num_classes, num_classes)


def iou_from_confusion(cm_CxC: np.ndarray) -> np.ndarray:
  """Per-class intersection over union (NaN for a class absent from both)."""
  tp = np.diag(cm_CxC).astype(np.float64)
  denom = cm_CxC.sum(0) + cm_CxC.sum(1) - tp
  return np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)


def predict(module, params, images_NxHxW: np.ndarray, batch_size: int = 64) -> np.ndarray:
  """(N, H, W) int labels (argmax of the logits)."""
  fn = jax.jit(lambda p, x: jnp.argmax(module.apply({"params": p}, to_model_input(x), method="segment"), -1))
  out = []
  for a in range(0, len(images_NxHxW), batch_size):
    out.append(np.asarray(fn(params, images_NxHxW[a:a + batch_size])))
  return np.concatenate(out)


def evaluate(module, params, data, num_classes: int) -> dict:
  pred = predict(module, params, data["images"])
  cm = confusion(pred.reshape(-1), data["labels"].reshape(-1).astype(np.int64), num_classes)
  iou = iou_from_confusion(cm)
  out = {f"iou_{CLASS_NAMES[c] if c < len(CLASS_NAMES) else c}": float(iou[c]) for c in range(num_classes)}
  out["miou"] = float(np.nanmean(iou))
  out["pixel_accuracy"] = float(np.trace(cm) / max(cm.sum(), 1))
  return out, pred


def finish(module, params, config, data, workdir):
  """Per-class IoU on the validation split (the last fifth: places unseen in training) and a picture."""
  val = labelled_data(config, "val")
  metrics, pred = evaluate(module, params, val, int(config.model.num_classes))
  idx = np.linspace(0, len(val["images"]) - 1, min(6, len(val["images"]))).astype(int)
  save_segmentation_grid(val["images"][idx], val["labels"][idx], pred[idx], os.path.join(workdir, "segmentation.png"))
  return {f"val_{k}": v for k, v in metrics.items()}


def save_segmentation_grid(images, labels, preds, path: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  n = len(images)
  aspect = images.shape[1] / images.shape[2]
  fig, axes = plt.subplots(n, 3, figsize=(10, n * 10 / 3 * aspect + 0.6), squeeze=False)
  for i in range(n):
    for j, (img, title, kw) in enumerate(((images[i], "input", dict(cmap="gray", vmin=0, vmax=255)),
                                          (labels[i], "labels", dict(cmap="viridis", vmin=0, vmax=3)),
                                          (preds[i], "prediction", dict(cmap="viridis", vmin=0, vmax=3)))):
      ax = axes[i, j]
      ax.imshow(img, **kw)
      ax.set_xticks([]), ax.set_yticks([])
      if i == 0:
        ax.set_title(title)
  save_figure(fig, path)
