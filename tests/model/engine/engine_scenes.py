"""Inputs shared by the engine's tests (a helper module, not a test file)."""
import math

import torch


def scene(B=1, N=3, H=32, W=32, seed=0):
    """A fronto-parallel plane at depth 2 seen by cameras translated along x (as in
    tests/model/test_model_network.py): source view i is the reference texture shifted by 4 i
    pixels."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(B, 3, H, W + 4 * N, generator=g)
    images = torch.stack([tex[..., 4 * i:4 * i + W] for i in range(N)], dim=1)
    K = torch.tensor([[32.0, 0.0, W / 2], [0.0, 32.0, H / 2], [0.0, 0.0, 1.0]]).expand(B, N, 3, 3).clone()
    R = torch.eye(3).expand(B, N, 3, 3).clone()
    t = torch.zeros(B, N, 3)
    t[..., 0] = -0.25 * torch.arange(N, dtype=torch.float32)     # camera centre at +0.25 i along x
    return images, K, R, t, torch.full((B,), 1.0), torch.full((B,), 4.0)


def random_bn_stats(model, seed=0):
    """Non-trivial eval statistics, so the folded / per-slab BatchNorm is really exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
    return model


def rot_y(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                        dtype=torch.float64)


def sweep(B=2, S=3, C=32, H=6, W=7, D=5, seed=0):
    """Cost volume inputs (float64, as tests/model/test_model_cost_volume.py's): random features,
    sources turned and shifted."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    src = torch.randn(B, S, C, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[6.0, 0.0, 3.5], [0.0, 6.0, 3.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K_ref = K.expand(B, 3, 3).clone()
    K_src = K.expand(B, S, 3, 3).clone()
    R_ref = torch.eye(3, dtype=torch.float64).expand(B, 3, 3).clone()
    t_ref = torch.zeros(B, 3, dtype=torch.float64)
    R_src = torch.stack([torch.stack([rot_y(2.0 * (s + 1) * (b + 1)) for s in range(S)]) for b in range(B)])
    t_src = torch.stack([torch.stack([torch.tensor([-0.1 * (s + 1), 0.03 * b, 0.02], dtype=torch.float64)
                                      for s in range(S)]) for b in range(B)])
    depths = torch.linspace(1.0, 3.0, D, dtype=torch.float64).expand(B, D).clone()
    return ref, src, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths
