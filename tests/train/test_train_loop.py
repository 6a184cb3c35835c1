"""`cider train`: a short run lowers the loss, resumes, and exports loadable weights; mixed-in
self-supervised batches, best.pt chosen by real keypoints, and the moving average of the weights."""
import json

import numpy as np
import pytest
import torch

from cider_pipeline.io.images import write_image
from cider_pipeline.model import CIDER, cider_loss
from cider_pipeline.model.checkpoint import load_checkpoint
from cider_pipeline.sfm.workspace_writer import write_workspace_from_cameras
from cider_pipeline.train import loop
from cider_pipeline.train.dataset import MVSDataset
from cider_pipeline.train.realdata import DEFAULTS as REAL_DATA_DEFAULTS
from cider_pipeline.train.realdata import AdaptData
from cider_pipeline.train.synthetic import SceneConfig, generate_scene, sparse_points, write_scene_mvsnet
from cider_pipeline.utils import CiderError


def _loss_on_training_views(ckpt, data_dir, num_depths):
    model, _ = load_checkpoint(ckpt)
    model.train()  # the loss of all heads, with batch statistics as in training
    ds = MVSDataset(data_dir, num_views=3, num_depths=num_depths, crop=(64, 64), augment=False)
    total = 0.0
    with torch.no_grad():
        for i in range(len(ds)):
            b = ds[i]
            out = model(b["images"][None], b["K"][None], b["R"][None], b["t"][None],
                        b["depth_min"][None], b["depth_max"][None], num_depths)
            scale = float(b["depth_max"] - b["depth_min"])
            loss, _ = cider_loss([d / scale for d in out["depths"]], b["depth_gt"][None] / scale, b["mask"][None])
            total += float(loss)
    return total / len(ds)


def test_short_run_lowers_the_loss_resumes_and_exports(tmp_path):
    torch.manual_seed(0)
    run = tmp_path / "run"
    s1 = loop.main(run, "tiny", iterations=1, num_scenes=1, progress=False)
    assert s1["iterations"] == 1
    loop.export_last(run, tmp_path / "start.pt")
    s2 = loop.main(run, "tiny", iterations=40, num_scenes=1, resume=True, progress=False)
    assert s2["iterations"] == 40
    e = loop.export_last(run, tmp_path / "end.pt")
    assert e["iteration"] == 40
    data = run / "data" / "train"
    before = _loss_on_training_views(tmp_path / "start.pt", data, 16)
    after = _loss_on_training_views(tmp_path / "end.pt", data, 16)
    assert after < 0.8 * before, (before, after)
    log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    assert any("val" in r for r in log) and max(r["iter"] for r in log) == 40
    assert (run / "best.pt").exists()


def test_existing_run_needs_resume(tmp_path):
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=1, num_scenes=1, progress=False)
    with pytest.raises(CiderError, match="--resume"):
        loop.main(run, "tiny", iterations=2, num_scenes=1, progress=False)


def test_the_same_seed_gives_the_same_run(tmp_path):
    out = []
    for k in range(2):
        run = tmp_path / f"run{k}"
        loop.main(run, "tiny", iterations=3, num_scenes=1, seed=7, progress=False)
        loop.export_last(run, tmp_path / f"w{k}.pt")
        out.append(load_checkpoint(tmp_path / f"w{k}.pt")[0].state_dict())
    for name, t in out[0].items():
        assert torch.equal(t, out[1][name]), name


def test_self_supervised_batches_from_a_real_workspace_are_mixed_in(tmp_path):
    scene = generate_scene(5, SceneConfig(num_views=3, width=96, height=64, rig="ring"))
    real = write_scene_mvsnet(scene, tmp_path / "real")  # stands for a `cider sfm` workspace
    weights = []
    for k, mix in enumerate((None, [real], [real])):
        run = tmp_path / f"run{k}"
        loop.main(run, "tiny", iterations=5, num_scenes=1, seed=3, progress=False,
                  self_supervised=mix, self_every=5, self_weight=1.0)
        loop.export_last(run, tmp_path / f"w{k}.pt")
        weights.append(load_checkpoint(tmp_path / f"w{k}.pt")[0].state_dict())
        if mix:
            log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
            ss = [r["self_supervised"] for r in log if "self_supervised" in r]
            assert ss and all(r["photometric"] > 0 for r in ss)  # iteration 5 is logged and mixed
    name = "feature.layers.0.0.weight"
    assert not torch.equal(weights[0][name], weights[1][name])   # the real batches changed the run
    for n, t in weights[1].items():                               # and it is still deterministic
        assert torch.equal(t, weights[2][n]), n


def _workspace_with_keypoints(tmp_path):
    """A `cider sfm`-like workspace (images, cams, pair, a sparse model) of a rendered scene."""
    scene = generate_scene(5, SceneConfig(num_views=4, width=128, height=96, rig="ring"))
    photos = tmp_path / "photos"
    photos.mkdir()
    paths = []
    for i, img in enumerate(scene.images):
        paths.append(photos / f"{i:03d}.png")
        write_image(paths[-1], img)
    P, vis = sparse_points(scene.depths, scene.cameras, stride=4)
    write_workspace_from_cameras(tmp_path / "real", paths, scene.cameras, P, vis)
    return tmp_path / "real"


def test_real_val_keypoints_choose_best_pt(tmp_path, monkeypatch):
    real = _workspace_with_keypoints(tmp_path)
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=3, num_scenes=1, progress=False, real_val=[real])
    log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    rv = [r for r in log if "real_val" in r]
    assert rv and rv[-1]["iter"] == 3
    r = rv[-1]["real_val"][str(real)]
    assert r["keypoints"] > 50 and 0.0 <= r["keypoint_within_1"] <= 1.0
    assert rv[-1]["real_val_within_1"] == r["keypoint_within_1"]
    # best.pt is chosen by the real keypoints, not by the synthetic validation
    monkeypatch.setitem(loop.confs, "tiny", {**loop.confs["tiny"], "val_every": 2})
    shares = iter([0.2, 0.6, 0.3, 0.3])  # iterations 2, 4, 6 and the final validation (6)
    monkeypatch.setattr(loop, "validate", lambda *a, **k: {"keypoint_within_1": next(shares), "keypoints": 10})
    run2 = tmp_path / "run2"
    loop.main(run2, "tiny", iterations=6, num_scenes=1, progress=False, real_val=[real])
    _, meta = load_checkpoint(run2 / "best.pt")
    assert meta["extra"]["iteration"] == 4 and meta["extra"]["real_val_within_1"] == 0.6


def test_resuming_with_real_val_chooses_best_pt_afresh(tmp_path, monkeypatch):
    real = _workspace_with_keypoints(tmp_path)
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=2, num_scenes=1, progress=False)
    state = torch.load(run / "last.pt", weights_only=True)
    state["best_val"] = 0.99  # a synthetic best no real-keypoint share of this run would beat
    torch.save(state, run / "last.pt")
    monkeypatch.setattr(loop, "validate", lambda *a, **k: {"keypoint_within_1": 0.1, "keypoints": 10})
    loop.main(run, "tiny", iterations=4, num_scenes=1, progress=False, resume=True, real_val=[real])
    _, meta = load_checkpoint(run / "best.pt")
    assert meta["extra"]["iteration"] == 4 and meta["extra"]["real_val_within_1"] == 0.1


def test_self_supervised_batches_leave_batch_norm_statistics_alone(tmp_path):
    real = _workspace_with_keypoints(tmp_path)
    data = AdaptData(real, dict(REAL_DATA_DEFAULTS, crop=[64, 64], num_views=3))
    model = CIDER()
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    loss, _ = loop._self_supervised_loss(model, [data], 0, 3, 16, "cpu")
    loss.backward()
    assert all(m.training for m in model.modules())  # back in training mode
    for k, v in model.state_dict().items():
        if "running" in k:
            assert torch.equal(v, before[k]), k
    assert model.feature.layers[0][0].weight.grad is not None  # and it still trains the weights


def test_ema_averages_weights_and_statistics_over_the_steps_and_resumes(tmp_path, monkeypatch):
    # ema = d: a_k = d a_(k-1) + (1 - d) s_k over the network's state s_k after each step (weights
    # after the step, batch norm's running statistics after that step's forward), a_0 the start;
    # integer buffers are copied; the average survives --resume and is what --export writes
    nets, states = [], []

    class Recorded(CIDER):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            nets.append(self)
            self.start = {n: t.detach().clone() for n, t in self.state_dict().items()}

    class Recording(torch.optim.Adam):
        def step(self, *a, **k):
            out = super().step(*a, **k)
            states.append({n: t.detach().clone() for n, t in nets[-1].state_dict().items()})
            return out

    monkeypatch.setattr(loop, "CIDER", Recorded)
    monkeypatch.setattr(torch.optim, "Adam", Recording)
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=2, num_scenes=1, ema=0.5, progress=False)
    loop.main(run, "tiny", iterations=4, num_scenes=1, ema=0.5, resume=True, progress=False)
    assert len(states) == 4
    avg = dict(nets[0].start)
    for s in states:
        avg = {n: (0.5 * a + 0.5 * s[n]) if a.is_floating_point() else s[n] for n, a in avg.items()}
    st = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert st["settings"]["ema"] == 0.5
    for n, a in avg.items():
        assert torch.allclose(st["ema_model"][n], a, atol=1e-6), n
        assert torch.equal(st["model"][n], states[-1][n]), n
    moved = [n for n in avg if "running_mean" in n and not torch.allclose(st["ema_model"][n], st["model"][n])]
    assert moved  # the statistics are averaged too, not copied
    e = loop.export_last(run, tmp_path / "ema.pt")
    assert e["ema"]
    exported = load_checkpoint(tmp_path / "ema.pt")[0].state_dict()
    for n, a in avg.items():
        assert torch.allclose(exported[n], a, atol=1e-6), n
    with pytest.raises(CiderError, match="--ema"):
        loop.main(tmp_path / "bad", "tiny", iterations=1, num_scenes=1, ema=1.0, progress=False)


def test_without_ema_nothing_changes_in_the_state(tmp_path):
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=1, num_scenes=1, progress=False)
    st = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert "ema_model" not in st and "ema" not in st["settings"]
    assert not loop.export_last(run, tmp_path / "w.pt")["ema"]


def test_confidence_loss_is_logged_and_validation_scores_confident_pixels(tmp_path):
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=10, num_scenes=1, conf_weight=0.5, progress=False)
    log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    steps = [r for r in log if "confidence" in r]
    assert steps and all(0 <= r["confidence"]["target_share"] <= 1 and r["confidence"]["loss"] > 0
                         for r in steps)
    val = [r["val"] for r in log if "val" in r][-1]
    assert 0 <= val["confident"] <= 1
    assert "confident_wrong" in val or val["confident"] == 0
    plain = tmp_path / "plain"
    loop.main(plain, "tiny", iterations=2, num_scenes=1, progress=False)
    assert not any("confidence" in json.loads(ln) for ln in (plain / "log.jsonl").read_text().splitlines())


def test_confidence_metrics_count_confident_pixels_that_are_far_off():
    gt = torch.full((1, 2, 5), 10.0)
    pred = torch.tensor([[[10.0, 10.4, 10.6, 9.0, 10.0], [10.0, 12.0, 10.0, 10.0, 10.0]]])
    conf = torch.tensor([[[0.9, 0.9, 0.9, 0.9, 0.1], [0.1, 0.1, 0.1, 0.1, 0.1]]])
    m = loop.confidence_metrics(pred, conf, gt, torch.ones_like(gt, dtype=torch.bool))
    assert m["confident"] == pytest.approx(0.4)            # 4 of 10 pixels
    assert m["confident_wrong"] == pytest.approx(0.5)      # 10.6 and 9.0 are >= 5 % off


def test_the_growing_cache_adds_the_seeded_scenes_and_each_epoch_reads_them(tmp_path):
    c = dict(loop.confs["tiny"], num_scenes=1, grow_scenes=3, data="synthetic")
    train = tmp_path / "run" / "data" / "train"
    proc = loop.start_growing(train, c, seed=5)
    proc.join(120)
    assert proc.exitcode == 0
    scenes = sorted(p.name for p in train.iterdir() if (p / "scene.json").is_file())
    assert scenes == ["scene_00000", "scene_00001", "scene_00002"]
    direct = generate_scene([5, 2], loop.scene_config(c))
    got = MVSDataset(train / "scene_00002", num_views=2, augment=False)
    assert len(got) == len(direct.images)
    from cider_pipeline.io.pfm import read_pfm
    assert (read_pfm(train / "scene_00002" / "depths" / "00000001.pfm") == direct.depths[1]).all()
    # a run that grows reads the whole cache every epoch, not only its first num_scenes
    loop.main(tmp_path / "run", "tiny", iterations=4, num_scenes=1, grow_scenes=3, seed=5, progress=False)
    log = [json.loads(ln) for ln in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["scenes"] for r in log if "scenes" in r][0] == 3
    assert loop.start_growing(train, dict(c, grow_scenes=0), seed=5) is None


def test_a_resumed_run_keeps_the_final_validation_of_the_run_before_as_the_best_to_beat(tmp_path, monkeypatch):
    # `cider train --iterations 0` validates the initial weights; a resumed run's worse validations
    # must not replace that best.pt
    real = _workspace_with_keypoints(tmp_path)
    run = tmp_path / "run"
    monkeypatch.setitem(loop.confs, "tiny", {**loop.confs["tiny"], "val_every": 2})
    shares = iter([0.8, 0.5, 0.5, 0.5])  # the first run's final validation (iteration 0), then 2, 4, final 4
    monkeypatch.setattr(loop, "validate", lambda *a, **k: {"keypoint_within_1": next(shares), "keypoints": 10})
    loop.main(run, "tiny", iterations=0, num_scenes=1, progress=False, real_val=[real])
    assert torch.load(run / "last.pt", weights_only=True)["best_val"] == 0.8
    loop.main(run, "tiny", iterations=4, num_scenes=1, progress=False, resume=True, real_val=[real])
    _, meta = load_checkpoint(run / "best.pt")
    assert meta["extra"]["iteration"] == 0 and meta["extra"]["real_val_within_1"] == 0.8


def _workspace_with_depth(tmp_path):
    """A workspace whose depth stage has run: a rendered scene with its exact depth as the maps."""
    from cider_pipeline import workspace as ws
    from cider_pipeline.io import mvsnet
    from cider_pipeline.io.pfm import write_pfm

    scene = generate_scene(5, SceneConfig(num_views=4, width=128, height=96, rig="ring"))
    root = write_scene_mvsnet(scene, tmp_path / "real")
    for i, (img, depth, cam) in enumerate(zip(scene.images, scene.depths, scene.cameras)):
        p = ws.depth_paths(root, i)
        p["depth"].parent.mkdir(parents=True, exist_ok=True)
        write_image(p["color"], img)
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, *scene.depth_ranges[i])
        write_pfm(p["conf"], np.full(depth.shape, 0.9, np.float32))
        write_pfm(p["depth"], depth.astype(np.float32))
    return root


def test_pseudo_labelled_batches_from_a_workspace_are_mixed_in(tmp_path):
    real = _workspace_with_depth(tmp_path)
    weights = []
    for k, mix in enumerate((None, [real], [real])):
        run = tmp_path / f"run{k}"
        loop.main(run, "tiny", iterations=5, num_scenes=1, seed=3, progress=False,
                  pseudo_labels=mix, pseudo_every=5, pseudo_weight=1.0)
        loop.export_last(run, tmp_path / f"w{k}.pt")
        weights.append(load_checkpoint(tmp_path / f"w{k}.pt")[0].state_dict())
        if mix:
            scene = next((run / "data" / "pseudo").iterdir())
            info = json.loads((scene / "pseudo.json").read_text())
            assert min(info["labelled_share"].values()) > 0.2  # exact depth: the views agree where they overlap
            log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
            ps = [r["pseudo"] for r in log if "pseudo" in r]
            assert ps and all(r["loss"] > 0 for r in ps)  # iteration 5 is logged and mixed
    name = "feature.layers.0.0.weight"
    assert not torch.equal(weights[0][name], weights[1][name])   # the pseudo batches changed the run
    for n, t in weights[1].items():                               # and it is still deterministic
        assert torch.equal(t, weights[2][n]), n


def test_pseudo_labelled_batches_leave_batch_norm_statistics_alone(tmp_path):
    real = _workspace_with_depth(tmp_path)
    c = loop._settings("tiny", {}, variant="cider", seed=0, data="synthetic", ema=0.0, self_supervised=None,
                       self_every=4, self_weight=0.1, self_sparse_weight=1.0, real_val=None,
                       pseudo_labels=[real])
    pseudo = loop._pseudo_data(tmp_path / "run", c, 0)
    model = CIDER()
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    loss, terms = loop._pseudo_loss(model, pseudo, c, 0, 3, 16, "cpu")
    loss.backward()
    assert all(m.training for m in model.modules())
    for k, v in model.state_dict().items():
        if "running" in k:
            assert torch.equal(v, before[k]), k
    assert model.feature.layers[0][0].weight.grad is not None and terms["loss"] > 0


def test_a_workspace_cannot_be_pseudo_labelled_and_held_out(tmp_path):
    real = _workspace_with_depth(tmp_path)
    with pytest.raises(CiderError, match="both trained on"):
        loop.main(tmp_path / "run", "tiny", iterations=1, num_scenes=1, progress=False,
                  pseudo_labels=[real], real_val=[real])


def test_val_every_sets_the_validation_schedule(tmp_path):
    run = tmp_path / "run"
    loop.main(run, "tiny", iterations=4, num_scenes=1, progress=False, val_every=2)
    log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    assert {r["iter"] for r in log if "val" in r} == {2, 4}
    with pytest.raises(CiderError, match="--val-every"):
        loop.main(tmp_path / "run2", "tiny", iterations=1, num_scenes=1, progress=False, val_every=0)
