"""Fusion with a bounded number of views in memory (cider_pipeline.fuse.consistency.fuse_streamed,
and `cider fuse` through it): views dropped and read again give the same cloud, to the bit, as
every view in memory."""
import numpy as np
import pytest

from cider_pipeline import fuse
from cider_pipeline.fuse import consistency, fuse_views
from cider_pipeline.io.ply import read_ply

from fuse_scenes import ring_cameras, sphere_hits
from test_fuse_main import make_workspace


def ring_scene(n=12):
    """``n`` sphere views on a ring, each with its two neighbours on either side as sources (so
    that a few views in memory suffice), random colours, a mask and an unconfident region."""
    cams = ring_cameras(n)
    depths = [sphere_hits(c)[0] for c in cams]
    rng = np.random.default_rng(5)
    confs = [(d > 0).astype(np.float32) for d in depths]
    confs[4] = np.where(rng.random(confs[4].shape) < 0.3, 0.5, confs[4]).astype(np.float32)
    colors = [rng.integers(0, 256, d.shape + (3,), dtype=np.uint8) for d in depths]
    masks = [None] * n
    masks[7] = np.ones(depths[7].shape, bool)
    masks[7][:, :25] = False
    sources = [[(i + 1) % n, (i - 1) % n, (i + 2) % n, (i - 2) % n] for i in range(n)]
    return cams, depths, confs, colors, masks, sources


@pytest.mark.parametrize("kw", [{"dedup": True}, {"dedup": False}, {"max_normal_error": 10.0}, {"min_views": 2},
                                {"free_space_margin": 0.001, "free_space_views": 1}])
def test_views_dropped_and_read_again_give_the_same_cloud(kw):
    cams, depths, confs, colors, masks, sources = ring_scene()
    whole = fuse_views(depths, confs, cams, colors, sources, masks=masks, **kw)
    reads = []

    def load(i):
        reads.append(i)
        return consistency.ViewMaps(depths[i], confs[i], cams[i], colors[i], masks[i])

    part = consistency.fuse_streamed([d.shape for d in depths], load, sources, resident=1, **kw)
    assert whole.stats["num_points"] > 1000 and whole.loads == len(depths)
    assert part.loads == len(reads) > len(depths)  # at most 5 views in memory: some are read again
    assert part.stats == whole.stats
    for field in ("points", "colors", "normals", "num_views", "ref_views"):
        a, b = getattr(part, field), getattr(whole, field)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), field


def test_the_stage_writes_the_same_ply_with_few_views_in_memory(tmp_path, monkeypatch):
    root = tmp_path / "ws"
    make_workspace(root, n=12)
    fuse.main(root, "fast", progress=False)  # 5 sources a view
    whole = (root / "fused.ply").read_bytes()
    monkeypatch.setattr(fuse, "RESIDENT_PIXELS", 1)  # a reference and its sources only
    seen = []
    streamed = fuse.fuse_streamed

    def recording(*a, **k):
        seen.append(result := streamed(*a, **k))
        return result

    monkeypatch.setattr(fuse, "fuse_streamed", recording)
    fuse.main(root, "fast", progress=False, overwrite=True)
    assert seen[0].loads > 12 and (root / "fused.ply").read_bytes() == whole
    assert len(read_ply(root / "fused.ply")[0]) > 1000
