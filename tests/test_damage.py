"""Finished outputs damaged on disk are found: the next run of their stage makes them again, and a
stage that reads them names the file and the stage to rerun (docs/RELIABILITY.md)."""
import pytest

from cider_pipeline import workspace as ws

from conftest import one_line_error, run

DEPTH = ("--method", "planesweep", "--max-size", 64, "--num-depths", 8)


def _damage(target, other, how):
    data = target.read_bytes()
    if how == "truncated":
        target.write_bytes(data[: len(data) // 2])
    elif how == "zeroed":
        target.write_bytes(bytes(len(data)))
    elif how == "deleted":
        target.unlink()
    else:  # replaced by another file of the same kind
        target.write_bytes(other.read_bytes())


@pytest.fixture
def fused(tiny_workspace):
    assert run("depth", tiny_workspace, *DEPTH)[0] == 0
    assert run("fuse", tiny_workspace, "--min-views", 2)[0] == 0
    return tiny_workspace


@pytest.mark.parametrize("how", ["truncated", "zeroed", "deleted", "replaced"])
def test_a_damaged_fused_cloud_is_fused_again_to_the_same_bytes(fused, tmp_path, how):
    ply = fused / ws.FUSED
    original = ply.read_bytes()
    other = tmp_path / "other.ply"
    other.write_bytes(original[:200] + bytes(len(original) - 200))
    _damage(ply, other, how)
    code, out = run("check", fused)
    assert code == 1 and "fused.ply" in out
    code, out = run("fuse", fused, "--min-views", 2)
    assert code == 0 and "up to date" not in out
    assert ply.read_bytes() == original
    assert run("check", fused)[0] == 0
    assert "up to date" in run("fuse", fused, "--min-views", 2)[1]  # and intact again: kept


@pytest.mark.parametrize("kind", ["depth", "conf", "cam", "color"])
def test_fuse_names_a_damaged_map_and_the_stage_to_rerun(fused, kind):
    target = ws.depth_paths(fused, 2)[kind]
    target.write_bytes(target.read_bytes()[:10])
    before = (fused / ws.FUSED).read_bytes()
    code, out = run("fuse", fused, "--min-views", 2, "--overwrite")
    assert code == 1
    line = one_line_error(out)
    assert target.name in line and "truncated" in line and f"rerun 'cider depth {fused}'" in line
    assert (fused / ws.FUSED).read_bytes() == before  # the earlier cloud is kept
    assert run("depth", fused, *DEPTH)[0] == 0        # the rerun it names repairs it
    assert run("fuse", fused, "--min-views", 2)[0] == 0


@pytest.mark.parametrize("stage", ["depth", "fuse"])
@pytest.mark.parametrize("how", ["truncated", "zeroed", "deleted"])
def test_a_damaged_record_redoes_its_stage(fused, stage, how):
    record = ws.record_path(fused, stage)
    ply = (fused / ws.FUSED).read_bytes()
    depth0 = ws.depth_paths(fused, 0)["depth"].read_bytes()
    _damage(record, None, how)
    code, out = run(stage, fused, *(DEPTH if stage == "depth" else ("--min-views", 2)))
    assert code == 0 and "up to date" not in out.replace("0 up to date", "")
    assert ws.depth_paths(fused, 0)["depth"].read_bytes() == depth0 and (fused / ws.FUSED).read_bytes() == ply
    assert ws.read_record(fused, stage) is not None


@pytest.mark.parametrize("how", ["truncated", "zeroed", "deleted", "replaced"])
def test_a_damaged_sfm_output_is_found_and_the_workspace_written_again(tmp_path, how):
    from cider_pipeline import sfm
    from cider_pipeline.io import mvsnet

    from conftest import ring_scene, write_pinhole_model

    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", progress=False)["skipped"] is False
    target, other = out / "cams" / mvsnet.cam_filename(2), out / "cams" / mvsnet.cam_filename(3)
    original = target.read_bytes()
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", progress=False)["skipped"] is True
    _damage(target, other, how)
    code, text = run("check", out)
    assert code == 1 and f"cams/{target.name}" in text
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", progress=False)["skipped"] is False
    assert target.read_bytes() == original and run("check", out)[0] == 0


def test_mesh_names_a_damaged_cloud_and_the_stage_to_rerun(fused):
    ply = fused / ws.FUSED
    ply.write_bytes(ply.read_bytes()[:-12])
    code, out = run("mesh", fused)
    assert code == 1
    line = one_line_error(out)
    assert "fused.ply" in line and "truncated" in line and f"rerun 'cider fuse {fused}'" in line
