"""SegNet-style segmenter for dynamic-object masking (seed 001's preprocessing).

Trains on the procedural world's labels (0 sky, 1 floor, 2 wall, 3 dynamic);
the detector then uses it with `lcd detect --mask segmenter:WORKDIR`.

lcd train --config configs/segmenter.py --workdir runs/seg [--config.num_steps=300]
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = "segmenter"
  c.data = "synthetic:frames=2000,seed=0,dynamic=160"  # many moving objects: more dynamic pixels to learn from
  c.split = "train"                         # train = all but the last fifth (val, for the IoU in finish)
  c.seed = 0

  c.model = ml_collections.ConfigDict()
  c.model.name = "segmenter"
  c.model.input_size = (96, 336)            # (H, W), divisible by 2 ** len(stages); the detector resizes
  c.model.stages = ((16, 16), (32, 32), (48,))  # conv widths per pooled stage; the decoder mirrors them
  c.model.num_classes = 4

  c.class_weights = (1.0, 1.0, 1.0, 4.0)   # sky, floor, wall, dynamic: moving objects are ~3 % of pixels

  c.optimizer = "adam"                      # adam | adamw | sgd
  c.learning_rate = 3e-3
  c.weight_decay = 0.0
  c.grad_clip = 1.0
  c.schedule = "cosine"                     # cosine | constant
  c.warmup_steps = 50
  c.num_steps = 1500
  c.batch_size = 16

  c.augment = ml_collections.ConfigDict()
  c.augment.enabled = True                  # brightness / contrast jitter and horizontal flips
  c.augment.brightness = 0.2
  c.augment.contrast = 0.2
  c.augment.shift = 0                       # unused: shifting would misalign the labels

  c.log_every = 50
  c.checkpoint_every = 250
  c.max_to_keep = 2
  return c
