"""Seed 002's DeconvNet autoencoder (layer table defaults), reconstruction loss.

lcd train --config configs/deconvnet_ae.py --workdir runs/ae [--config.data=nordland:PATH --config.model.input_size=(32,64)]
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = "autoencoder"
  c.data = "synthetic:frames=2000,seed=0"   # any dataset spec
  c.split = "train"                         # train = all but the last fifth (held out for validation)
  c.seed = 0

  c.model = ml_collections.ConfigDict()
  c.model.name = "deconvnet_ae"
  c.model.input_size = (96, 336)            # (H, W), divisible by 2 ** len(stages)
  c.model.stages = ((2, 3), (5, 8), (5,))   # conv widths per pooled stage (seed 002)
  c.model.lca_dim = 40                      # LCA-enc output per channel: descriptor = 5 x 40
  c.model.activation = "elu"                # elu | relu | leaky_relu (relu units die at these widths)

  c.loss = "mse"                            # mse | l1
  c.optimizer = "adam"                      # adam | adamw | sgd
  c.learning_rate = 3e-3
  c.weight_decay = 0.0
  c.grad_clip = 1.0                         # global-norm clip; 0 disables
  c.schedule = "cosine"                     # cosine | constant
  c.warmup_steps = 50
  c.num_steps = 1500
  c.batch_size = 32

  c.augment = ml_collections.ConfigDict()
  c.augment.enabled = False
  c.augment.brightness = 0.2
  c.augment.contrast = 0.2
  c.augment.shift = 4

  c.log_every = 50
  c.checkpoint_every = 250
  c.max_to_keep = 2
  return c
