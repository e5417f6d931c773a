"""Seed 000's Siamese network: twin DeconvNet encoders (shared weights), concat head, BCE on GT pairs.

lcd train --config configs/siamese.py --workdir runs/siamese [--config.data=SPEC]
  [--config.init=autoencoder [--config.init_from=AE_WORKDIR]]
  [--config.loss=contrastive|triplet --config.model.head=embedding]
"""

import os

import ml_collections
from ml_collections import config_dict

from lcd_jax.config_utils import load_module


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = "siamese"
  c.data = "synthetic:frames=2000,seed=0"   # any dataset spec with ground truth
  c.split = "train"                         # train = all but the last fifth (held out for validation)
  c.tune_fraction = 0.0                     # > 0: also hold the last part of the train split out, and score it
  c.select = ml_collections.ConfigDict()
  c.select.every = 0                        # > 0: score held-out data every N steps; the model is the best step
  c.select.metric = "ap"                    # by r_at_1 | r_at_100p | ap there
  c.select.data = ""                        # held-out dataset spec(s) to score ("": the tune slice)
  c.seed = 0

  c.model = ml_collections.ConfigDict()
  c.model.name = "siamese"
  c.model.input_size = (96, 336)            # (H, W), divisible by 2 ** len(stages)
  c.model.stages = ((2, 3), (5, 8), (5,))   # the autoencoder's encoder (seed 002 widths)
  c.model.lca_dim = 40
  c.model.activation = "elu"                # the encoder's (as the autoencoder's: elu | relu | leaky_relu)
  c.model.branch_feature = "code"           # code: the LCA code (seed 000) | high: the pre-LCA maps
  c.model.head = "concat"                   # concat (seed 000: 4 dense layers -> logit) | embedding
  c.model.hidden = (256, 64, 16)            # concat head: hidden widths (+ the output layer = 4 dense layers)
  c.model.embed_dim = 128                   # embedding head: projection width
  c.model.distance = "euclidean"            # embedding head: cosine | euclidean | mahalanobis (learned)
  c.model.dropout = 0.0                     # on the head's inputs / hidden layers
  c.model.input_norm = "none"               # none | standardize (per image: removes global brightness / contrast)
  #                                           | patch (local contrast, SeqSLAM-style) | patch_raw (both, 2 channels)
  c.model.patch_window = 8                  # patch / patch_raw: neighbourhood side (pixels, sliding)
  c.model.patch_eps = 0.02                  # patch / patch_raw: added to the local std (pixels in [0, 1])
  c.model.pixel_weight = 0.0                # > 0 (embedding head): fuse e with a high-passed-pixel descriptor, weight w
  c.model.pixel_window = 4                  # pixel_weight > 0: its local-mean window (pixels)
  c.model.hog_weight = 0.0                  # > 0 (embedding head): fuse HOG in too, weight v (w + v + c < 1)
  c.model.hog_coarse_weight = 0.0           # > 0 (embedding head): fuse HOG of 16-pixel cells in too, weight c
  c.model.pixel_in_loss = False             # pixel_weight > 0: train on the fused distance too (else e alone)
  c.model.tta_shifts = ()                   # embedding head, describe only: average e over these horizontal shifts
  c.model.members = 1                       # embedding head: > 1 trains an ensemble of encoders + heads (e joined)
  c.model.whiten = "none"                   # embedding head: pairs = whiten each descriptor part with a map fitted
                                            # after training on the training pairs (models/whitening.py)
  c.model.whiten_shrink = 1.0               # whiten = pairs: shrinkage s (eigenvalues + s x their mean)
  c.model.whiten_dims = ml_collections.ConfigDict({"net": 0, "pixel": 0, "hog": 0, "hog_coarse": 0})
  #                                           whiten = pairs: the most dimensions each part keeps (its
  #                                           principal ones after whitening); 0: all

  c.loss = "bce"                            # bce | contrastive | triplet
  c.margin = 0.5                            # contrastive / triplet margin (distance units)
  c.mining = "batch_hard"                   # triplet: batch_all | batch_hard | semi_hard
  c.pairs = ml_collections.ConfigDict()
  c.pairs.neg_gap = 10                      # negatives at least this many frames from any positive
  c.pairs.per_group = 2                     # triplet: K images per place in a P x K batch
  c.pairs.positive_radius = -1              # cross-traversal: >= 0 keeps only GT positives with |t - i| <= it
  c.pairs.hard_fraction = 0.0               # triplet: share of P x K anchors drawn as look-alikes of others

  c.init = "scratch"                        # scratch | autoencoder
  c.init_from = config_dict.placeholder(str)  # autoencoder workdir; unset: pretrain in <workdir>/pretrain
  c.pretrain = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "deconvnet_ae.py")).get_config()
  c.pretrain.num_steps = 500                # its data, split, seed and encoder shape follow this config

  c.optimizer = "adamw"                     # adam | adamw | sgd
  c.learning_rate = 1e-3
  c.weight_decay = 1e-4
  c.grad_clip = 1.0
  c.schedule = "cosine"
  c.warmup_steps = 50
  c.num_steps = 1500
  c.batch_size = 32

  c.augment = ml_collections.ConfigDict()
  c.augment.enabled = True
  c.augment.brightness = 0.2
  c.augment.contrast = 0.2
  c.augment.shift = 4
  c.augment.cutout = 0.0                    # > 0: one box of this fraction of each side set to the image mean
  c.augment.mirror = False                  # flip both images of a pair (a whole P x K group) left-right
  c.augment.gamma = 0.0                     # > 0: x ** exp(U(-gamma, gamma)) per image
  c.augment.blur = 0.0                      # > 0: blend each image towards its 3x3 blur by U(0, blur)

  c.eval = ml_collections.ConfigDict()
  c.eval.neg_gap = 10                       # pair metrics: PROTOCOL.md's neg_gap
  c.eval.max_pairs = 4000
  c.eval.batch_size = 256

  c.log_every = 50
  c.checkpoint_every = 250
  c.max_to_keep = 2
  return c
