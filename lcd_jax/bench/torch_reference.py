"""A PyTorch (CPU, eager) copy of the DeconvNet autoencoder, for `lcd bench`.

Same layers as `lcd_jax.models.deconvnet.DeconvNetAE` (seed 002's table): the
weights are copied from the JAX parameter tree, so descriptors and
reconstructions agree to float tolerance (tested). torch is an optional extra
(`pip install 'lcd_jax[bench]'`) and is imported only here; `available()`
says whether it is installed.
"""

from __future__ import annotations

import numpy as np


def available() -> bool:
  try:
    import torch  # noqa: F401
  except ImportError:
    return False
  return True


def _torch():
  import torch
  return torch


def build(params: dict, stages=((2, 3), (5, 8), (5,)), input_size=(96, 336), activation: str = "elu"):
  """A torch `nn.Module` computing the JAX model with `params` (the Flax "params" tree)."""
  torch = _torch()
  nn = torch.nn
  F = torch.nn.functional
  acts = {"elu": F.elu, "relu": torch.relu, "leaky_relu": lambda x: F.leaky_relu(x, 0.1)}
  if activation not in acts:
    raise ValueError(f"activation {activation!r}: use one of {', '.join(acts)}")
  act = acts[activation]

  class ChannelwiseDense(nn.Module):
    def __init__(self, kernel_CxPxK, bias_CxK):
      super().__init__()
      self.kernel = nn.Parameter(torch.from_numpy(np.array(kernel_CxPxK, np.float32)))
      self.bias = nn.Parameter(torch.from_numpy(np.array(bias_CxK, np.float32)))

    def forward(self, x_BxCxP):
      return torch.einsum("bcp,cpk->bck", x_BxCxP, self.kernel) + self.bias

  def conv(p):  # flax (3, 3, in, out) cross-correlation -> Conv2d (out, in, 3, 3)
    k = np.asarray(p["kernel"], np.float32)
    m = nn.Conv2d(k.shape[2], k.shape[3], 3, padding=1)
    with torch.no_grad():
      m.weight.copy_(torch.from_numpy(k.transpose(3, 2, 0, 1).copy()))
      m.bias.copy_(torch.from_numpy(np.array(p["bias"], np.float32)))
    return m

  def deconv(p):  # flax ConvTranspose (stride 1, SAME) == correlation with its kernel;
    # ConvTranspose2d correlates with the spatially flipped (in, out) kernel.
    k = np.asarray(p["kernel"], np.float32)
    m = nn.ConvTranspose2d(k.shape[2], k.shape[3], 3, padding=1)
    with torch.no_grad():
      m.weight.copy_(torch.from_numpy(k[::-1, ::-1].transpose(2, 3, 0, 1).copy()))
      m.bias.copy_(torch.from_numpy(np.array(p["bias"], np.float32)))
    return m

  enc, dec = params["encoder"], params["decoder"]
  factor = 2 ** len(stages)
  plane = (input_size[0] // factor, input_size[1] // factor)

  class DeconvNetAE(nn.Module):
    def __init__(self):
      super().__init__()
      n = sum(len(s) for s in stages)
      self.convs = nn.ModuleList([conv(enc[f"conv{i + 1}"]) for i in range(n)])
      self.deconvs = nn.ModuleList([deconv(dec[f"deconv{i + 1}"]) for i in range(n)])
      self.lca_enc = ChannelwiseDense(enc["lca_enc"]["kernel"], enc["lca_enc"]["bias"])
      self.lca_dec = ChannelwiseDense(dec["lca_dec"]["kernel"], dec["lca_dec"]["bias"])
      self.pool = nn.MaxPool2d(2, 2, return_indices=True)   # first max wins on ties, like the JAX switches
      self.unpool = nn.MaxUnpool2d(2, 2)

    def encode(self, x_Bx1xHxW):
      x, switches, i = x_Bx1xHxW, [], 0
      for stage in stages:
        for _ in stage:
          x = act(self.convs[i](x))
          i += 1
        x, idx = self.pool(x)
        switches.append((idx, x.shape))
      b, c = x.shape[:2]
      return self.lca_enc(x.reshape(b, c, -1)), x, switches

    def describe(self, x_Bx1xHxW):
      code, _, _ = self.encode(x_Bx1xHxW)
      z = code.reshape(code.shape[0], -1)
      return z / torch.sqrt((z * z).sum(1, keepdim=True) + 1e-8)

    def forward(self, x_Bx1xHxW):
      code, _, switches = self.encode(x_Bx1xHxW)
      b, c = code.shape[:2]
      x = act(self.lca_dec(code))   # (B, C, h*w)
      x = x.reshape(b, c, *plane)
      n = len(self.deconvs)
      j = 0
      for s in reversed(range(len(stages))):
        idx, shape = switches[s]
        x = self.unpool(x, idx, output_size=(shape[2] * 2, shape[3] * 2))
        for _ in stages[s]:
          x = self.deconvs[j](x)
          j += 1
          if j < n:
            x = act(x)
      return torch.sigmoid(x)

  return DeconvNetAE()
