"""`cider adapt`: self-supervised fine-tuning on a workspace's own photos, with guard rails."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cider_pipeline import adapt
from cider_pipeline import depth as depth_stage
from cider_pipeline import workspace as ws
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io.pfm import read_pfm
from cider_pipeline.model.checkpoint import load_checkpoint, save_checkpoint
from cider_pipeline.train import textures as tx
from cider_pipeline.train.realdata import AdaptData, split_views
from cider_pipeline.train.synthetic import (Renderer, Scene, SceneObject, depth_range_of, quad, select_pairs,
                                            write_scene_mvsnet)
from cider_pipeline.weights import PACKAGED as PACKAGED_CHECKPOINT

W, H = 128, 96


def textured_scene(seed: int = 0, n: int = 5) -> Scene:
    """A box on a floor before a wall, all with strong noise textures, seen by a half ring."""
    rng = np.random.default_rng(seed)
    objs = []
    for corner, e1, e2 in (((-4, -4, 0), (8, 0, 0), (0, 8, 0)),     # floor
                           ((-4, 3, 0), (8, 0, 0), (0, 0, 6)),      # wall
                           ((-0.6, -0.6, 1.2), (1.2, 0, 0), (0, 1.2, 0)),  # box top
                           ((-0.6, -0.6, 0), (1.2, 0, 0), (0, 0, 1.2)),    # box front
                           ((-0.6, -0.6, 0), (0, 1.2, 0), (0, 0, 1.2)),    # box left
                           ((0.6, -0.6, 0), (0, 1.2, 0), (0, 0, 1.2))):   # box right
        V, T = quad(corner, e1, e2)
        objs.append(SceneObject(V, T, tx.NoiseTexture(rng), to_texture=np.diag([0.5, 0.5, 0.5, 1.0])))
    renderer = Renderer(objs)
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    cams, images, depths = [], [], []
    for i in range(n):
        a = -np.pi / 2 + (i - (n - 1) / 2) * 0.12
        C = np.array([4.5 * np.cos(a), 4.5 * np.sin(a), 2.5])
        R, t = look_at(C, np.array([0.0, 0.0, 0.6]))
        cam = Camera(K, R, t, W, H)
        rgb, d = renderer.render(cam, {"position": np.array([0.0, -3.0, 5.0]), "ambient": 0.4, "diffuse": 0.6},
                                 shadows=False)
        cams.append(cam)
        images.append((np.clip(rgb, 0, 1) * 255).astype(np.uint8) if rgb.dtype != np.uint8 else rgb)
        depths.append(d)
    ranges = [depth_range_of(d, (0.0, 100.0), (0.9, 1.1)) for d in depths]
    cams = [Camera(c.K, c.R, c.t, W, H, depth_range=r) for c, r in zip(cams, ranges)]
    return Scene(images, depths, cams, ranges, select_pairs(depths, cams, 4), {})


@pytest.fixture(scope="module")
def scene():
    return textured_scene()


@pytest.fixture
def scene_ws(tmp_path, scene):
    return write_scene_mvsnet(scene, tmp_path / "ws"), scene


def _within(root, scene, rel=0.02) -> float:
    shares = []
    for v in ws.load_views(root):
        d = read_pfm(ws.depth_paths(root, v.index)["depth"])
        gt = scene.depths[v.index][::4, ::4][: d.shape[0], : d.shape[1]]
        m = gt > 0
        shares.append(np.mean(np.abs(d[m] - gt[m]) / gt[m] < rel))
    return float(np.mean(shares))


def _depth(root, checkpoint=None, use_adapted=True):
    return depth_stage.main(root, num_depths=32, max_size=W, num_views=3, checkpoint=checkpoint,
                            resolution="quarter", overwrite=True, progress=False, use_adapted=use_adapted)


def _quick(**kw):
    base = dict(iterations=24, crop=(96, 64), num_depths=32, lr=1e-3, progress=False)
    base.update(kw)
    return base


@pytest.fixture(scope="module")
def wrong_checkpoint(tmp_path_factory):
    """The packaged network with its output heads' weights negated: it picks the worst match."""
    model, _ = load_checkpoint(PACKAGED_CHECKPOINT)
    with torch.no_grad():
        for h in model.regularization.heads:
            h.weight.mul_(-1)
    path = tmp_path_factory.mktemp("ck") / "wrong.pt"
    save_checkpoint(path, model, model.config)
    return path


def test_split_views_holds_out_every_kth_view():
    train, val = split_views(list(range(10)), 0.2)
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == list(range(10))
    assert split_views([3], 0.2) == ([3], [3])


def test_sample_crops_sources_around_the_reference_crop(scene_ws):
    root, scene = scene_ws
    data = AdaptData(root, dict(adapt.confs["fast"], crop=[64, 48]))
    b = data.sample(0, np.random.default_rng(0))
    assert b["images"].shape == (1, 3, 3, 48, 64)
    # the reference crop's centre at its true depth lands near the centre of each source crop
    K0, R0, t0 = (b[k][0, 0].double().numpy() for k in ("K", "R", "t"))
    full = data.image(0)[1]
    x0, y0 = full.K[0, 2] - K0[0, 2], full.K[1, 2] - K0[1, 2]
    z = scene.depths[0][int(y0 + 24), int(x0 + 32)]
    X = Camera(K0, R0, t0, 64, 48).backproject(np.array([32.0, 24.0]), np.array(z))
    for j in (1, 2):
        cam = Camera(*(b[k][0, j].double().numpy() for k in ("K", "R", "t")), 64, 48)
        uv, _ = cam.project(X)
        assert np.all(np.abs(uv - [32, 24]) < 20)


@pytest.mark.slow
def test_adapt_repairs_a_deliberately_wrong_network(scene_ws, wrong_checkpoint):
    root, scene = scene_ws
    _depth(root, wrong_checkpoint)
    before = _within(root, scene)
    # no calibration term: it would tie the confidence to the wrong start's
    r = adapt.main(root, "fast", checkpoint=wrong_checkpoint, **_quick(iterations=40, calibration_weight=0.0))
    assert not r["kept_original"] and ws.adapted_weights_path(root).exists()
    assert r["val_after"]["photometric"] < r["val_before"]["photometric"]
    s = _depth(root)  # the adapted weights are used by default
    assert s["weights"] == "adapted"
    after = _within(root, scene)
    assert after > before + 0.2, (before, after)


def test_guard_rail_keeps_the_start_when_adaptation_makes_validation_worse(scene_ws):
    root, _ = scene_ws
    r = adapt.main(root, "fast", **_quick(iterations=6, lr=5.0))  # a step size that wrecks the weights
    assert r["kept_original"] and r["output"] is None
    assert r["val_after"] == r["val_before"]
    assert not ws.adapted_weights_path(root).exists()
    assert _depth(root)["weights"] == "packaged"
    rec = ws.read_record(root, "adapt")
    assert rec["done"] and rec["result"]["kept_original"]


def test_adapt_skips_when_done_and_reruns_when_settings_change(scene_ws):
    root, _ = scene_ws
    r1 = adapt.main(root, "fast", **_quick(iterations=4, lr=5.0))
    r2 = adapt.main(root, "fast", **_quick(iterations=4, lr=5.0))
    assert r2.get("skipped") and not r1.get("skipped")
    r3 = adapt.main(root, "fast", **_quick(iterations=2, lr=5.0))
    assert not r3.get("skipped") and r3["iterations"] == 2
    # ema off leaves the settings (and so the key) of the runs from before the option existed
    assert "ema" not in ws.read_record(root, "adapt")["settings"]
    r4 = adapt.main(root, "fast", **_quick(iterations=2, lr=5.0, ema=0.5))
    assert not r4.get("skipped") and ws.read_record(root, "adapt")["settings"]["ema"] == 0.5


def _interrupt_in_iteration_5(monkeypatch):
    """Make adapt's crop sampling raise KeyboardInterrupt in iteration 5 (2 validation crops come
    first, then one crop per iteration); returns the original ``AdaptData.sample``."""
    calls = {"n": 0}
    orig = AdaptData.sample

    def flaky(self, i, rng):
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt
        return orig(self, i, rng)

    monkeypatch.setattr(AdaptData, "sample", flaky)
    return orig


def test_interrupted_adapt_resumes_to_the_same_weights(scene_ws, tmp_path, monkeypatch):
    root, scene = scene_ws
    other = write_scene_mvsnet(scene, tmp_path / "ws2")
    kw = _quick(iterations=6, lr=1e-4)
    conf = dict(adapt.confs["fast"], val_every=2, patience=100)
    monkeypatch.setitem(adapt.confs, "fast", conf)
    ref = adapt.main(other, "fast", **kw)  # uninterrupted
    orig = _interrupt_in_iteration_5(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        adapt.main(root, "fast", **kw)
    assert (root / "adapt" / "state.pt").exists()
    monkeypatch.setattr(AdaptData, "sample", orig)
    res = adapt.main(root, "fast", **kw)
    assert res["iterations"] == ref["iterations"] == 6
    assert not (root / "adapt" / "state.pt").exists()
    if ref["kept_original"]:
        assert res["kept_original"]
    else:
        a, _ = load_checkpoint(ws.adapted_weights_path(root))
        b, _ = load_checkpoint(ws.adapted_weights_path(other))
        for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
            assert torch.allclose(x, y, atol=1e-6), k


def test_ema_holds_the_moving_average_of_the_steps_and_resumes(scene_ws, monkeypatch):
    # ema = d: the validated (and written) weights are a_k = d a_(k-1) + (1 - d) p_k over the
    # weights p_k after each optimizer step, a_0 the start; the average survives an interruption
    root, _ = scene_ws
    conf = dict(adapt.confs["fast"], val_every=2, patience=100)
    monkeypatch.setitem(adapt.confs, "fast", conf)
    steps = []

    class Recording(torch.optim.Adam):
        def step(self, *a, **k):
            out = super().step(*a, **k)
            steps.append([p.detach().clone() for g in self.param_groups for p in g["params"]])
            return out

    monkeypatch.setattr(torch.optim, "Adam", Recording)
    # every validation better than the last: the weights of the final one are written
    scores = iter([{"photometric": 0.5 - 0.1 * k, "keypoint_rel_error": None} for k in range(5)])
    monkeypatch.setattr(adapt, "validate", lambda *a, **k: next(scores))
    orig = _interrupt_in_iteration_5(monkeypatch)
    kw = _quick(iterations=6, lr=1e-3, ema=0.5)
    with pytest.raises(KeyboardInterrupt):
        adapt.main(root, "fast", **kw)
    st = torch.load(root / "adapt" / "state.pt", map_location="cpu", weights_only=True)
    assert st["iteration"] == 4 and len(steps) == 4
    start, _ = load_checkpoint(PACKAGED_CHECKPOINT)
    names = [n for n, _ in start.named_parameters()]

    def average(ws_):
        avg = [p.detach().clone() for p in start.parameters()]
        for w in ws_:
            avg = [0.5 * a + 0.5 * p for a, p in zip(avg, w)]
        return avg

    for n, a, last in zip(names, average(steps), steps[-1]):
        assert torch.allclose(st["ema_model"][n], a, atol=1e-6), n
        assert torch.equal(st["model"][n], last), n
    assert any(not torch.allclose(st["ema_model"][n], st["model"][n]) for n in names)
    # resumed from the state, the average goes on over steps 5 and 6 and is what is written
    monkeypatch.setattr(AdaptData, "sample", orig)
    res = adapt.main(root, "fast", **kw)
    assert res["iterations"] == 6 and not res["kept_original"] and len(steps) == 6
    written, _ = load_checkpoint(ws.adapted_weights_path(root))
    for n, a in zip(names, average(steps)):
        assert torch.allclose(written.state_dict()[n], a, atol=1e-6), n
    with pytest.raises(Exception, match="--ema"):
        adapt.main(root, "fast", **_quick(ema=1.0))


def test_depth_uses_adapted_weights_unless_told_otherwise(scene_ws, wrong_checkpoint):
    root, _ = scene_ws
    out = ws.adapted_weights_path(root)
    out.parent.mkdir(parents=True)
    out.write_bytes(wrong_checkpoint.read_bytes())
    assert _depth(root)["weights"] == "adapted"
    assert _depth(root, use_adapted=False)["weights"] == "packaged"
    assert _depth(root, checkpoint=PACKAGED_CHECKPOINT)["weights"] == "given"


def test_adapt_refuses_a_workspace_without_overlapping_views(tmp_path, scene):
    one = Scene(scene.images[:1], scene.depths[:1], scene.cameras[:1], scene.depth_ranges[:1], [[]], {})
    root = write_scene_mvsnet(one, tmp_path / "one")
    with pytest.raises(Exception, match="at least 2 views"):
        adapt.main(root, "fast", **_quick())


def test_cli_adapt_reports_and_fails_cleanly(tmp_path, scene_ws):
    from cli.main import cli

    root, _ = scene_ws
    runner = CliRunner()
    r = runner.invoke(cli, ["adapt", str(tmp_path / "missing")])
    assert r.exit_code == 1 and "error:" in r.output and "Traceback" not in r.output
    r = runner.invoke(cli, ["adapt", str(root), "--preset", "fast", "--iterations", "3", "--crop", "96", "64",
                            "--num-depths", "32", "--lr", "5.0"])
    assert r.exit_code == 0, r.output
    assert "kept the starting weights" in r.output
    log = [json.loads(x) for x in (root / "adapt" / "log.jsonl").read_text().splitlines()]
    assert log[0]["start"] and "val" in log[0]


def test_guard_rail_keeps_the_start_when_held_out_keypoints_get_worse(scene_ws, monkeypatch):
    root, _ = scene_ws
    conf = dict(adapt.confs["fast"], val_every=1, patience=10)
    monkeypatch.setitem(adapt.confs, "fast", conf)
    scores = iter([{"photometric": 0.2, "keypoint_rel_error": 0.01}] +
                  [{"photometric": 0.1, "keypoint_rel_error": 0.02}] * 10)
    monkeypatch.setattr(adapt, "validate", lambda *a, **k: next(scores))
    r = adapt.main(root, "fast", **_quick(iterations=2))
    # the photometric loss alone would accept these weights
    assert r["kept_original"] and "keypoint" in r["stopped"] and r["val_after"] == r["val_before"]
    assert not ws.adapted_weights_path(root).exists()
    # an earlier validation that is better on both counts is what gets written
    scores = iter([{"photometric": 0.2, "keypoint_rel_error": 0.01}, {"photometric": 0.15, "keypoint_rel_error": 0.009},
                   {"photometric": 0.1, "keypoint_rel_error": 0.02}])
    r = adapt.main(root, "fast", overwrite=True, **_quick(iterations=2))
    assert not r["kept_original"] and r["val_after"]["photometric"] == 0.15 and "passed over" in r["stopped"]
    assert ws.adapted_weights_path(root).exists()


def test_calibration_term_ties_the_confidence_to_the_starting_network(scene_ws, monkeypatch):
    # Its effect is measured on real photos (docs/BENCHMARKS.md: without it adaptation doubled the
    # share of confident pixels on the temple); here: it is computed against a frozen copy of the
    # start, is zero before the first step, and is off at weight 0.
    root, _ = scene_ws
    conf = dict(adapt.confs["fast"], log_every=1)
    monkeypatch.setitem(adapt.confs, "fast", conf)
    adapt.main(root, "fast", **_quick(iterations=3, calibration_weight=1.0))
    log = [json.loads(x) for x in (root / "adapt" / "log.jsonl").read_text().splitlines()]
    cal = [r["calibration"] for r in log if "calibration" in r]
    assert len(cal) == 3 and cal[0] < 1e-6 and cal[-1] > cal[0]  # iteration 1 runs the start's weights
    adapt.main(root, "fast", overwrite=True, **_quick(iterations=3, calibration_weight=0.0))
    log = [json.loads(x) for x in (root / "adapt" / "log.jsonl").read_text().splitlines()]
    assert not any("calibration" in r for r in log[len(cal) + 2:])


def test_reconstruct_adapt_runs_adapt_between_sfm_and_depth(tmp_path, monkeypatch):
    from cli.main import cli
    from cider_pipeline import fuse, report, sfm

    calls = []
    monkeypatch.setattr(sfm, "main", lambda *a, **k: calls.append("sfm") or {"images": 3, "registered": 3})
    monkeypatch.setattr(adapt, "main", lambda out, preset, **k: calls.append(("adapt", preset)) or {
        "iterations": 1, "seconds": 0.0, "stopped": "iterations", "val_before": {"photometric": 0.2},
        "val_after": {"photometric": 0.1}, "val_views": 1, "kept_original": False, "output": "x"})
    monkeypatch.setattr(depth_stage, "main", lambda *a, **k: calls.append("depth") or {
        "computed": 3, "skipped": 0, "method": "cider", "device": "cpu", "num_depths": 8, "num_views": 3,
        "max_size": 64, "resolution": "full", "weights": "adapted"})
    monkeypatch.setattr(fuse, "main", lambda *a, **k: calls.append("fuse") or {"num_points": 1, "output": "p"})
    monkeypatch.setattr(report, "main", lambda *a, **k: calls.append("report") or {
        "output": "r", "bytes": 1, "views": 3, "warnings": 0})
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "p"), str(tmp_path / "o"), "--adapt",
                                 "--adapt-preset", "fast"])
    assert r.exit_code == 0, r.output
    assert calls == ["sfm", ("adapt", "fast"), "depth", "fuse", "report"]
    assert "adapted weights written" in r.output and "adapt" in r.output.splitlines()[-1]
    calls.clear()
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "p"), str(tmp_path / "o")])
    assert r.exit_code == 0 and calls == ["sfm", "depth", "fuse", "report"]
