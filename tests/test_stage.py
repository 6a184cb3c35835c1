"""The stage runner: presets with overrides, the re-entrant lock, records, and damaged outputs."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cider_pipeline import stage as st
from cider_pipeline.lock import LOCK_NAME
from cider_pipeline.utils import CiderError, content_fingerprint

CONFS = {"fast": {"a": 1, "b": 2}, "default": {"a": 10, "b": 20}}


def test_resolve_preset_applies_overrides_that_are_given_and_copies_the_preset():
    c = st.resolve_preset("demo", CONFS, "fast", {"a": 5, "b": None})
    assert c == {"a": 5, "b": 2}
    c["a"] = 99
    assert CONFS["fast"] == {"a": 1, "b": 2}  # the preset itself is untouched


def test_resolve_preset_names_the_stage_and_the_presets_for_an_unknown_one():
    with pytest.raises(CiderError, match=r"unknown demo preset 'slow' \(choose from fast, default\)"):
        st.resolve_preset("demo", CONFS, "slow")
    with pytest.raises(CiderError, match="unknown setting 'c'"):
        st.resolve_preset("demo", CONFS, "fast", {"c": 1})


def test_running_is_reentrant_in_one_process_and_refuses_another(tmp_path):
    code = ("import sys\nfrom cider_pipeline.stage import running\nfrom cider_pipeline.utils import CiderError\n"
            "try:\n    with running(sys.argv[1]):\n        pass\nexcept CiderError as e:\n    print(e)\n"
            "    sys.exit(3)\n")
    with st.running(tmp_path) as outer:
        with st.running(tmp_path) as inner:  # a pipeline calling a stage: no deadlock, same lock
            assert inner == outer == tmp_path / LOCK_NAME
        assert (tmp_path / LOCK_NAME).exists()  # the inner block did not release the outer lock
        other = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                               env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
        assert other.returncode == 3 and "in use by another cider run" in other.stdout
    assert not (tmp_path / LOCK_NAME).exists()


def test_running_without_create_leaves_a_missing_folder_alone(tmp_path):
    with st.running(tmp_path / "none", create=False) as lock:
        assert lock is None
    assert not (tmp_path / "none").exists()


def test_up_to_date_needs_same_settings_inputs_and_outputs_and_no_overwrite(tmp_path):
    out = tmp_path / "result.txt"
    out.write_text("x")
    s = st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"})
    assert s.up_to_date(outputs=[out]) is None  # no record yet
    s.write_record(settings=s.settings, inputs=s.inputs, summary={"n": 3})
    rec = json.loads((tmp_path / "records" / "demo.json").read_text())
    assert rec["stage"] == "demo" and rec["version"] and rec["summary"] == {"n": 3}
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"}).up_to_date(outputs=[out])["summary"] == {"n": 3}
    assert st.Stage(tmp_path, "demo", {"a": 2}, {"in": "f1"}).up_to_date(outputs=[out]) is None
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f2"}).up_to_date(outputs=[out]) is None
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"}, overwrite=True).up_to_date(outputs=[out]) is None
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"}).up_to_date(outputs=[tmp_path / "gone"]) is None
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"}).up_to_date(check=lambda r: False) is None
    (tmp_path / "records" / "demo.json").write_text("{torn")  # an unreadable record: not up to date
    assert st.Stage(tmp_path, "demo", {"a": 1}, {"in": "f1"}).up_to_date(outputs=[out]) is None


def test_items_are_done_only_with_their_key_and_outputs(tmp_path):
    f = tmp_path / "v1.pfm"
    f.write_text("1")
    s = st.Stage(tmp_path, "demo")
    s.write_record(items={"1": "k1"})
    done = st.Stage(tmp_path, "demo").items()
    assert done == {"1": "k1"}
    assert s.item_up_to_date(done, 1, "k1", [f])
    assert not s.item_up_to_date(done, 1, "k2", [f])
    assert not s.item_up_to_date(done, 2, "k1", [f])
    assert not s.item_up_to_date(done, 1, "k1", [tmp_path / "v2.pfm"])
    assert not st.Stage(tmp_path, "demo", overwrite=True).item_up_to_date(done, 1, "k1", [f])


@pytest.mark.parametrize("damage,why", [
    (lambda p, other: p.write_bytes(p.read_bytes()[:-5]), "truncated"),
    (lambda p, other: p.write_bytes(bytes(p.stat().st_size)), "changed"),      # zeroed, same size
    (lambda p, other: p.unlink(), "missing"),
    (lambda p, other: p.write_bytes(other.read_bytes()), "changed"),            # another view's file
    (lambda p, other: p.write_bytes(p.read_bytes() + b"!"), "grown"),
])
def test_damaged_finds_each_kind_of_damage_and_names_the_file(tmp_path, damage, why, caplog):
    a, b = tmp_path / "depth" / "a.pfm", tmp_path / "depth" / "b.pfm"
    a.parent.mkdir()
    a.write_bytes(b"PF\n4 1\n-1\n" + bytes(range(16)))
    b.write_bytes(b"PF\n4 1\n-1\n" + bytes(range(16, 32)))
    s = st.Stage(tmp_path, "depth")
    fp = s.fingerprints([a, b])
    assert set(fp) == {"depth/a.pfm", "depth/b.pfm"} and fp["depth/a.pfm"] == content_fingerprint(a)
    assert s.damaged(fp) == []
    damage(a, b)
    with caplog.at_level("WARNING", logger="cider"):
        assert s.damaged(fp) == [f"depth/a.pfm ({why})"]
    assert "depth/a.pfm" in caplog.text
    assert s.damaged(None) == [] and s.damaged({}) == []  # a record without fingerprints is trusted


def test_damaged_outputs_lists_damage_per_stage_without_changing_anything(tmp_path):
    f = tmp_path / "fused.ply"
    f.write_bytes(b"ply\n" + bytes(100))
    s = st.Stage(tmp_path, "fuse")
    s.write_record(outputs=s.fingerprints([f]))
    d = st.Stage(tmp_path, "depth")
    g = tmp_path / "depth" / "00000000_depth.pfm"
    g.parent.mkdir()
    g.write_bytes(b"PF" + bytes(10))
    d.write_record(views={"0": "k"}, outputs={"0": d.fingerprints([g])})
    r = st.damaged_outputs(tmp_path)
    assert r["damaged"] == 0 and r["stages"]["fuse"] == {"files": 1, "damaged": []}
    assert r["stages"]["depth"]["files"] == 1
    f.write_bytes(b"ply\n")
    before = f.read_bytes()
    r = st.damaged_outputs(tmp_path)
    assert r["damaged"] == 1 and r["stages"]["fuse"]["damaged"] == ["fused.ply (truncated)"]
    assert f.read_bytes() == before
    (tmp_path / "records" / "depth.json").write_text("")
    r = st.damaged_outputs(tmp_path)
    assert r["unreadable"] == ["records/depth.json"] and r["damaged"] == 2


def test_damaged_outputs_of_a_folder_without_records_is_a_one_line_error(tmp_path):
    with pytest.raises(CiderError, match="no stage records"):
        st.damaged_outputs(tmp_path)
    with pytest.raises(CiderError, match="does not exist"):
        st.damaged_outputs(tmp_path / "none")


# --- the run's time and peak memory (stage.Meter) ----------------------------------------------

MIB = 1 << 20


def _touched(mib: int):
    """A block of ``mib`` MiB whose pages are all written (resident)."""
    block = bytearray(mib * MIB)
    block[::4096] = b"\1" * len(block[::4096])
    return block


def test_a_record_written_while_running_keeps_the_time_and_peak_memory_of_the_run(tmp_path):
    with st.running(tmp_path):
        stage = st.Stage(tmp_path, "demo", {"a": 1})
        block = _touched(200)
        stage.write_record(settings=stage.settings, step=1)  # the block is resident now
        first = st.ws.read_record(tmp_path, "demo")["run"]
        del block
        stage.write_record(settings=stage.settings, step=2)
        second = st.ws.read_record(tmp_path, "demo")["run"]
    assert first["peak_rss_mib"] >= first["start_rss_mib"] + 190
    assert second["peak_rss_mib"] >= first["peak_rss_mib"]  # freed since: the peak stays
    assert second["time_s"] >= first["time_s"] > 0
    st.Stage(tmp_path, "other").write_record(step=1)  # outside a running block: nothing measured
    assert "run" not in st.ws.read_record(tmp_path, "other")


def test_the_sampler_sees_a_peak_between_two_records(tmp_path):
    with st.running(tmp_path):
        meter = st._METERS[st._key(tmp_path)][-1]
        block = _touched(200)
        deadline = time.time() + 30  # (a deadline for a busy machine, not a timing)
        while meter._peak < meter.start_rss + 190 * MIB and time.time() < deadline:
            time.sleep(0.01)
        del block
        st.Stage(tmp_path, "demo").write_record(step=1)
    run = st.ws.read_record(tmp_path, "demo")["run"]
    assert run["peak_rss_mib"] >= run["start_rss_mib"] + 190


def test_each_nested_running_block_measures_its_own_run(tmp_path):
    with st.running(tmp_path):  # a pipeline holding the workspace; its stages inside
        block = _touched(150)
        outer = st.measured(tmp_path)
        with st.running(tmp_path):
            inner = st.measured(tmp_path)
            st.Stage(tmp_path, "demo").write_record(step=1)
        assert st.measured(tmp_path)["start_rss_mib"] == outer["start_rss_mib"]  # the outer one again
        del block
    assert st.measured(tmp_path) is None
    run = st.ws.read_record(tmp_path, "demo")["run"]
    assert run["start_rss_mib"] == inner["start_rss_mib"] >= outer["start_rss_mib"] + 140


def test_the_meter_thread_never_takes_an_interrupt(tmp_path):
    with st.running(tmp_path):
        meter = st._METERS[st._key(tmp_path)][-1]
        status = open(f"/proc/self/task/{meter._thread.native_id}/status").read()
    blocked = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigBlk")), 16)
    assert blocked & (1 << (signal.SIGINT - 1)) and blocked & (1 << (signal.SIGTERM - 1))
    assert not meter._thread.is_alive()  # stopped with its block


def test_the_run_decides_nothing_and_a_rerun_that_changes_nothing_keeps_it(tmp_path):
    with st.running(tmp_path):
        st.Stage(tmp_path, "demo", {"a": 1}, {"x": "1"}).write_record(settings={"a": 1}, inputs={"x": "1"})
    record = st.ws.read_record(tmp_path, "demo")
    record["run"] = {"time_s": 1234.0, "peak_rss_mib": 1.0, "start_rss_mib": 1.0}  # another run's figures
    st.ws.write_record(tmp_path, "demo", record)
    with st.running(tmp_path):
        stage = st.Stage(tmp_path, "demo", {"a": 1}, {"x": "1"})
        assert stage.up_to_date() == record
        stage.write_record(settings={"a": 1}, inputs={"x": "1"})  # says nothing new: not rewritten
    assert st.ws.read_record(tmp_path, "demo") == record
    assert st.without_run(record) == {k: v for k, v in record.items() if k != "run"}
    with pytest.raises(ValueError, match="decides nothing"):
        st.Stage(tmp_path, "demo").up_to_date(run=record["run"])
