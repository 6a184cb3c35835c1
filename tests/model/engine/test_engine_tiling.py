"""Tiled inference equals the untiled forward where the overlap covers the receptive field; the
tile planner respects its budget."""
import pytest
import torch

from cider_pipeline.model import CIDER, PRESETS
from cider_pipeline.model.engine import estimate_bytes, for_inference, plan_tile, tiled_forward


def _model(preset):
    """The packaged weights for 'cider'; for other presets random weights whose BatchNorm
    statistics are shrunk so that the outputs vary over the image (plain random weights give
    a constant depth, which would make the comparison vacuous)."""
    if preset == "cider":
        from cider_pipeline.weights import load_network
        model, _ = load_network(None)
    else:
        torch.manual_seed(0)
        model = CIDER(PRESETS[preset])
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_var.fill_(0.01)
    return for_inference(model.eval())


def _input(B=1, N=3, H=160, W=224):
    g = torch.Generator().manual_seed(1)
    images = torch.rand(B, N, 3, H, W, generator=g)
    K = torch.tensor([[150.0, 0, W / 2], [0, 150, H / 2], [0, 0, 1]]).expand(B, N, 3, 3).clone()
    R = torch.eye(3).expand(B, N, 3, 3).clone()
    t = torch.zeros(B, N, 3)
    t[:, 1, 0], t[:, 2, 0] = 0.1, -0.12
    return images, K, R, t, torch.tensor([1.0]), torch.tensor([4.0])


@pytest.mark.parametrize("preset,tile,overlap", [("cider", 16, 32), ("cider", 20, 32), ("base", 12, 20)])
def test_tiled_equals_untiled(preset, tile, overlap):
    """With the overlap at least the regularisation's receptive field (+-28 feature pixels for the
    cascade, +-16 from an aligned pixel, up to +-19 otherwise, for one U-Net) every depth and confidence agrees to 1e-4 relative / 1e-5 absolute."""
    model = _model(preset)
    inp = _input()
    with torch.inference_mode():
        ref = model(*inp, 24)
    got = tiled_forward(model, *inp, 24, tile=tile, overlap=overlap)
    assert got["depth"].shape == ref["depth"].shape == (1, 40, 56)
    assert ref["depth"].std() > 0.2          # not a constant map
    torch.testing.assert_close(got["depth"], ref["depth"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got["confidence"], ref["confidence"], rtol=1e-4, atol=1e-5)


def test_small_overlap_differs_only_near_tile_borders():
    """Without overlap a tile's volume has zero padding at its inner border: the maps change near
    that border, and only there.  Farther from it than the cascade regularisation's receptive
    field (+-28 feature pixels) a pixel sees just what the untiled run sees, so its depth and
    confidence are the untiled ones."""
    model = _model("cider")
    inp = _input()                                   # a 40 x 56 feature map
    with torch.inference_mode():
        ref = model(*inp, 24)
    got = tiled_forward(model, *inp, 24, tile=48, overlap=0)   # two tiles: columns [0, 48) and [48, 56)
    assert ref["depth"].std() > 0.2                  # not a constant map
    far = slice(0, 48 - 28)                          # the columns beyond the receptive field of column 48
    for key in ("depth", "confidence"):
        torch.testing.assert_close(got[key][..., far], ref[key][..., far], rtol=1e-4, atol=1e-5)
    near = slice(44, 52)                             # four columns on either side of the border
    assert (got["depth"][..., near] - ref["depth"][..., near]).abs().amax() > 0.1


def test_plan_tile():
    cfg = PRESETS["cider"]
    big = estimate_bytes(cfg, 512, 768, 192, 5)
    assert plan_tile(cfg, 512, 768, 192, 5, budget=big) is None
    s = plan_tile(cfg, 512, 768, 192, 5, budget=big // 4)
    assert s is not None and s % 8 == 0 and s < 768
    assert estimate_bytes(cfg, min(512, s + 64), min(768, s + 64), 192, 5, tiled=True) <= big // 4
    with pytest.raises(MemoryError):
        plan_tile(cfg, 512, 768, 192, 5, budget=10 ** 6)
