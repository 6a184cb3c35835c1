"""Folding BatchNorm into the convolutions leaves the network's outputs unchanged."""
import torch

from cider_pipeline.model import CIDER, PRESETS
from cider_pipeline.model.engine import fold_batchnorm, for_inference


def _randomise_bn(model):
    g = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.2)


def test_folded_network_matches_and_has_no_batchnorm():
    torch.manual_seed(0)
    for preset in ("cider", "base"):
        model = CIDER(PRESETS[preset])
        _randomise_bn(model)
        model.eval()
        folded = fold_batchnorm(model)
        assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)) for m in folded.modules())
        n_bn = sum(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)) for m in model.modules())
        assert folded.folded_batchnorms == n_bn > 0
        B, N, H, W = 1, 3, 32, 48
        images = torch.rand(B, N, 3, H, W)
        K = torch.tensor([[40.0, 0, 24], [0, 40, 16], [0, 0, 1]]).expand(B, N, 3, 3).clone()
        R = torch.eye(3).expand(B, N, 3, 3).clone()
        t = torch.zeros(B, N, 3)
        t[:, 1, 0], t[:, 2, 0] = 0.1, -0.1
        with torch.no_grad():
            a = model(images, K, R, t, torch.tensor([1.0]), torch.tensor([4.0]), 16)
            b = folded(images, K, R, t, torch.tensor([1.0]), torch.tensor([4.0]), 16)
        torch.testing.assert_close(b["prob"], a["prob"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(b["depth"], a["depth"], rtol=1e-4, atol=1e-4)
        fast = for_inference(model)
        assert fast.regularization.heads[-1].weight.is_contiguous(memory_format=torch.channels_last_3d)
        with torch.no_grad():
            c = fast(images, K, R, t, torch.tensor([1.0]), torch.tensor([4.0]), 16)
        torch.testing.assert_close(c["prob"], a["prob"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(c["depth"], a["depth"], rtol=1e-4, atol=1e-4)
        # the original is untouched
        assert any(isinstance(m, torch.nn.BatchNorm3d) for m in model.modules())
