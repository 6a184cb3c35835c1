"""Checkpoint round trip and clear errors for bad files."""

import ast
import os
from pathlib import Path

import pytest
import torch

import cider_pipeline.model as model_pkg
from cider_pipeline.model import CIDER, PRESETS
from cider_pipeline.model.checkpoint import (FORMAT_NAME, FORMAT_VERSION, CheckpointError, load_checkpoint,
                                             save_checkpoint)


def _inputs():
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, 2, 3, 16, 16, generator=g)
    K = torch.tensor([[16.0, 0.0, 8.0], [0.0, 16.0, 8.0], [0.0, 0.0, 1.0]]).expand(1, 2, 3, 3).clone()
    R = torch.eye(3).expand(1, 2, 3, 3).clone()
    t = torch.tensor([[[0.0, 0.0, 0.0], [-0.2, 0.0, 0.0]]])
    return images, K, R, t, torch.tensor([1.0]), torch.tensor([4.0]), 6


def _trained_like(preset):
    torch.manual_seed(1)
    m = CIDER(PRESETS[preset])
    # make BN buffers non-default so that they must be saved too
    m.train()
    with torch.no_grad():
        m(*_inputs())
    return m.eval()


def _assert_one_line_naming(err, path):
    msg = str(err.value)
    assert str(path) in msg
    assert "\n" not in msg


def test_round_trip_gives_identical_outputs(tmp_path):
    model = _trained_like("cider")
    path = tmp_path / "ckpt.pt"
    extra = {"epoch": 3, "lr": 1e-3, "note": "x", "hist": (1.0, 2.0), "nested": {"a": [1, None, True]}}
    save_checkpoint(path, model, model.config, extra)
    assert sorted(os.listdir(tmp_path)) == ["ckpt.pt"]          # no temporary file left behind
    loaded, meta = load_checkpoint(path)
    assert not loaded.training
    assert meta["config"] == model.config
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["extra"] == {"epoch": 3, "lr": 1e-3, "note": "x", "hist": [1.0, 2.0],
                             "nested": {"a": [1, None, True]}}
    with torch.no_grad():
        a = model(*_inputs())
        b = loaded(*_inputs())
    for key in ("depth", "confidence", "ordinal", "prob"):
        assert torch.equal(a[key], b[key]), key
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k


def test_save_overwrites_atomically_and_rejects_non_plain_extra(tmp_path):
    model = _trained_like("agc")
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, model.config, {"step": 1})
    before = path.read_bytes()
    with pytest.raises(TypeError):
        save_checkpoint(path, model, model.config, {"t": torch.zeros(1)})
    assert path.read_bytes() == before                        # old file untouched
    assert sorted(os.listdir(tmp_path)) == ["m.pt"]
    with pytest.raises(ValueError):
        save_checkpoint(path, model, PRESETS["cider"], {})     # config does not describe the model
    save_checkpoint(path, model, model.config, {"step": 2})
    assert load_checkpoint(path)[1]["extra"] == {"step": 2}


def test_missing_file(tmp_path):
    path = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="not found") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)


def test_truncated_file(tmp_path):
    model = _trained_like("cider")
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, model.config, {})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a torch checkpoint file .*truncated") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)


def test_random_bytes_file(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match="not a torch checkpoint file") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)


def test_torch_file_of_another_format(tmp_path):
    path = tmp_path / "plain.pt"
    torch.save({"state_dict": CIDER().state_dict()}, path)
    with pytest.raises(CheckpointError, match="not a CIDER checkpoint") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)
    torch.save(torch.nn.Linear(2, 2), path)                   # a pickled module: refused by weights_only
    with pytest.raises(CheckpointError, match="weights_only=True") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)
    torch.save({"format": FORMAT_NAME, "format_version": 99, "config": {}, "state_dict": {}, "extra": {}}, path)
    with pytest.raises(CheckpointError, match="format_version"):
        load_checkpoint(path)


def _fake(path, config_preset, weights_preset):
    torch.save({"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                "config": PRESETS[config_preset].to_dict(),
                "state_dict": CIDER(PRESETS[weights_preset]).state_dict(), "extra": {}}, path)


def test_state_dict_of_another_variant(tmp_path):
    path = tmp_path / "mixed.pt"
    # single-U-Net weights under the cascade config: missing keys of U-Net 2 / head 3
    _fake(path, "cider", "agc-idr")
    with pytest.raises(CheckpointError, match="missing keys: .*unets.1") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)
    # cascade weights under a single config: unexpected keys
    _fake(path, "agc-idr", "cider")
    with pytest.raises(CheckpointError, match="unexpected keys") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)
    # variance (32-channel cost volume) weights under an agc config: shape mismatch of layer 9
    _fake(path, "agc", "base")
    with pytest.raises(CheckpointError, match=r"shape mismatch: regularization\.res\.conv9") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)


def test_invalid_config_in_file(tmp_path):
    path = tmp_path / "badcfg.pt"
    torch.save({"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                "config": {"similarity": "ncc"}, "state_dict": {}, "extra": {}}, path)
    with pytest.raises(CheckpointError, match="invalid model config") as err:
        load_checkpoint(path)
    _assert_one_line_naming(err, path)


def test_checkpoint_error_is_a_value_error(tmp_path):
    """A bad checkpoint is refused with a CheckpointError that code handling bad input as a
    ValueError catches too (one line naming the file)."""
    for path, content in ((tmp_path / "missing.pt", None), (tmp_path / "junk.pt", b"not a checkpoint")):
        if content is not None:
            path.write_bytes(content)
        try:
            load_checkpoint(path)
        except ValueError as e:         # caught as the ValueError it is
            assert type(e) is CheckpointError
            assert str(path) in str(e) and "\n" not in str(e)
        else:
            pytest.fail(f"{path.name}: no error")


def test_every_torch_load_passes_weights_only_true():
    pkg_dir = Path(model_pkg.__file__).parent
    calls = 0
    for py in pkg_dir.rglob("*.py"):
        for node in ast.walk(ast.parse(py.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load" \
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch":
                calls += 1
                kw = {k.arg: k.value for k in node.keywords}
                assert "weights_only" in kw and isinstance(kw["weights_only"], ast.Constant) \
                    and kw["weights_only"].value is True, f"{py}:{node.lineno}"
    assert calls >= 1
