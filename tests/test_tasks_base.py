"""The versioned-artifact base: atomic commit, version keys, no-op reruns."""

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import luigi
import pytest

import pipeline
from nacr_core import presets, regressor, work
from tasks import base
from tasks.base import ArtifactTask, key_digest

CALLS: list[str] = []


class Source(ArtifactTask):
    size = luigi.IntParameter(default=3)
    workers_hint = luigi.IntParameter(default=1, significant=False)

    def requires(self):
        return None

    def build(self, out_dir: Path) -> dict:
        CALLS.append("Source")
        (out_dir / "data.txt").write_text("x" * self.size)
        return {"size": self.size}


class Derived(ArtifactTask):
    size = luigi.IntParameter(default=3)
    fail = luigi.BoolParameter(default=False, significant=False)

    def requires(self):
        return Source(scene=self.scene, size=self.size)

    def build(self, out_dir: Path) -> dict:
        CALLS.append("Derived")
        (out_dir / "half.txt").write_text("partial")
        if self.fail:
            raise RuntimeError("boom half-way")
        text = (self.upstream_dir("Source") / "data.txt").read_text()
        (out_dir / "half.txt").write_text(text.upper())
        return {}


def run(task) -> bool:
    return luigi.build([task], local_scheduler=True, log_level="WARNING")


def test_failure_leaves_nothing_complete_and_rerun_succeeds(roots):
    CALLS.clear()
    t = Derived(scene="s", fail=True)
    assert not run(t)
    stage = t.stage_dir
    assert not t.complete()
    assert [p.name for p in stage.iterdir() if p.name != ".lock"] == []  # no temp, version, latest
    luigi.task_register.Register.clear_instance_cache()
    t2 = Derived(scene="s")
    assert t2.version() == t.version()  # fail is operational
    assert run(t2) and t2.complete()
    assert (t2.artifact_dir / "half.txt").read_text() == "XXX"
    assert (stage / "latest").resolve() == t2.artifact_dir.resolve()
    assert CALLS == ["Source", "Derived", "Derived"]


def test_versions_follow_significant_params_and_upstream(roots):
    a = Source(scene="s")
    assert Source(scene="s", workers_hint=4).version() == a.version()
    assert Source(scene="s", size=4).version() != a.version()
    assert Source(scene="t").version() != a.version()
    # an upstream change re-keys the downstream stage
    assert Derived(scene="s", size=4).version() != Derived(scene="s").version()


def test_second_run_runs_nothing(roots):
    CALLS.clear()
    assert run(Derived(scene="s"))
    luigi.task_register.Register.clear_instance_cache()
    assert run(Derived(scene="s"))
    assert CALLS == ["Source", "Derived"]


def test_manifest_records_everything(roots):
    from data_contracts import read_manifest

    t = Source(scene="s", size=5)
    assert run(t)
    m = read_manifest(t.artifact_dir / "manifest.json")
    assert m["figures"] == {"size": 5}
    assert m["parameters"]["size"] == "5" and m["parameters"]["preset"] == "tiny"
    assert m["files"]["data.txt"]["bytes"] == 5
    assert m["duration_s"] >= 0 and m["packages"]["torch"].startswith("2.13")


def test_corrupted_artifact_is_rebuilt(roots):
    CALLS.clear()
    t = Source(scene="s")
    assert run(t)
    (t.artifact_dir / "data.txt").write_text("tampered")
    assert not t.complete()
    luigi.task_register.Register.clear_instance_cache()
    assert run(Source(scene="s"))
    assert (t.artifact_dir / "data.txt").read_text() == "xxx"
    assert CALLS == ["Source", "Source"]


@pytest.mark.parametrize("name", ["NACR_PRESET"])
def test_env_overrides_config(roots, monkeypatch, name):
    from tasks.base import settings

    monkeypatch.setenv(name, "paper")
    assert settings()["preset"] == "paper"


def test_unwritable_artifact_root_fails_clearly(roots, monkeypatch, tmp_path):
    ro = tmp_path / "readonly"
    ro.mkdir()
    (ro / "s").write_text("a file where the scene folder should be")
    monkeypatch.setenv("NACR_ARTIFACT_ROOT", str(ro))
    t = Source(scene="s")
    with pytest.raises(OSError, match="cannot create the artifact directory"):
        t.run()
    assert not t.complete()


def test_truncated_table_is_detected_and_rebuilt(roots):
    import data_contracts as dc

    class Table(ArtifactTask):
        def requires(self):
            return None

        def build(self, out_dir):
            cols = {"step": [1], "seconds": [0.5], "metric": ["loss"], "value": [0.25]}
            dc.write_table(cols, dc.TRAIN_LOG, out_dir / "train_log.parquet")
            return {}

    t = Table(scene="s")
    assert run(t)
    path = t.artifact_dir / "train_log.parquet"
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(dc.ContractError, match="not a readable Parquet"):
        dc.read_table(path, dc.TRAIN_LOG)
    assert not t.complete()  # checksum mismatch: moved aside
    assert any(p.name.startswith(".broken-") for p in t.stage_dir.iterdir())
    luigi.task_register.Register.clear_instance_cache()
    assert run(Table(scene="s"))
    assert dc.read_table(path, dc.TRAIN_LOG).column("value").to_pylist() == [0.25]


def test_threads_setting_caps_torch_threads(roots, monkeypatch):
    import torch

    seen = []

    class Threads(ArtifactTask):
        def build(self, out_dir):
            seen.append(torch.get_num_threads())
            return {}

    before = torch.get_num_threads()
    monkeypatch.setenv("NACR_THREADS", "1")
    try:
        assert run(Threads(scene="t"))
    finally:
        torch.set_num_threads(before)
    assert seen == [1]


@pytest.mark.parametrize(
    "name,value,message",
    [
        ("NACR_THREADS", "-1", "NACR_THREADS: '-1' is not a thread count"),
        ("NACR_THREADS", "two", "NACR_THREADS: 'two' is not a thread count"),
        ("NACR_PRESET", "fast", "NACR_PRESET: unknown preset 'fast'"),
    ],
)
def test_bad_setting_names_its_variable(roots, monkeypatch, name, value, message):
    monkeypatch.setenv(name, value)
    with pytest.raises(ValueError, match=message):
        run_task = Source(scene="s")
        run_task.run()


def test_zero_threads_means_every_core(roots, monkeypatch):
    from tasks.base import settings

    monkeypatch.setenv("NACR_THREADS", "0")
    assert settings()["threads"] == "0"


def test_unknown_preset_in_luigi_cfg_names_the_key(roots, monkeypatch):
    from tasks.base import settings

    monkeypatch.delenv("NACR_PRESET")
    luigi.configuration.get_config().set("nacr", "preset", "fast")
    try:
        with pytest.raises(ValueError, match=r"luigi.cfg \[nacr\] preset: unknown preset 'fast'"):
            settings()
    finally:
        luigi.configuration.get_config().remove_option("nacr", "preset")


@pytest.mark.parametrize("name", ["../escape", "/abs", "a/b", "..", ".", ""])
def test_scene_names_that_leave_the_artifact_root_are_refused(roots, name):
    with pytest.raises(ValueError, match="must be one folder name"):
        Source(scene=name)


def test_scene_name_with_a_space_works(roots):
    t = Source(scene="my scene")
    assert run(t) and (t.artifact_dir / "data.txt").read_text() == "xxx"
    assert t.artifact_dir.parent.parent.name == "my scene"


def test_quarantine_that_cannot_move_fails_loudly(roots, monkeypatch):
    import tasks.base as base

    t = Source(scene="s")
    assert run(t)
    (t.artifact_dir / "data.txt").write_text("tampered")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(base.os, "rename", refuse)
    with pytest.raises(OSError, match="could not be moved aside"):
        t.complete()


def test_disk_full_names_the_path_and_leaves_nothing_complete(roots):
    import errno

    class Full(ArtifactTask):
        def build(self, out_dir):
            (out_dir / "part.bin").write_bytes(b"x")
            raise OSError(errno.ENOSPC, "No space left on device")

    t = Full(scene="s")
    with pytest.raises(OSError, match=r"\.tmp-.*writing the artifact failed.*No space left") as e:
        t.run()
    assert e.value.errno == errno.ENOSPC
    assert not t.complete()
    assert [p.name for p in t.stage_dir.iterdir()] == [".lock"]


def test_latest_catches_up_after_a_kill_between_commit_and_latest(roots, monkeypatch):
    import tasks.base as base

    old = Source(scene="s", size=3)
    assert run(old)
    luigi.task_register.Register.clear_instance_cache()
    new = Source(scene="s", size=4)

    def killed(stage_dir, version):
        raise KeyboardInterrupt  # the process dies after the rename, before `latest` moves

    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(base, "set_latest", killed)
        new.run()
    assert (new.stage_dir / "latest").resolve() == old.artifact_dir.resolve()  # stale
    luigi.task_register.Register.clear_instance_cache()
    CALLS.clear()
    assert run(Source(scene="s", size=4))
    assert CALLS == []  # complete: nothing rebuilt
    assert (new.stage_dir / "latest").resolve() == new.artifact_dir.resolve()
    # asking for the older version again leaves `latest` at the newest
    luigi.task_register.Register.clear_instance_cache()
    assert run(Source(scene="s", size=3))
    assert (new.stage_dir / "latest").resolve() == new.artifact_dir.resolve()


def test_retention_keeps_broken_copies_unless_asked_and_reports_failures(
    roots, monkeypatch, capsys
):
    from pipeline import gc

    _, art = roots
    old, new = Source(scene="s", size=3), Source(scene="s", size=4)
    assert run(old) and run(new)
    broken = new.stage_dir / ".broken-0123456789ab-abcdef"
    broken.mkdir()
    with monkeypatch.context() as m:
        m.setattr(gc.shutil, "rmtree", lambda p: (_ for _ in ()).throw(PermissionError(13, "no")))
        assert gc.main(["--keep", "1", "--artifact-root", str(art)]) == 1
    assert f"could not remove {old.artifact_dir}" in capsys.readouterr().out
    assert old.artifact_dir.exists()
    assert gc.main(["--keep", "1", "--artifact-root", str(art)]) == 0
    assert not old.artifact_dir.exists() and broken.exists() and new.complete()
    assert gc.main(["--keep", "1", "--artifact-root", str(art), "--remove-broken"]) == 0
    assert not broken.exists() and new.complete()


def test_killed_training_stages_resume_to_the_same_weights(tmp_path, monkeypatch):
    """FitNerf and TrainStage1 killed right after a checkpoint, run again: they resume from it
    and commit the weights an uninterrupted run commits."""
    import torch

    import pipeline
    from nacr_core import checkpoint as ckpt

    def at(name):
        monkeypatch.setenv("NACR_DATA_ROOT", str(tmp_path / name / "data"))
        monkeypatch.setenv("NACR_ARTIFACT_ROOT", str(tmp_path / name / "artifacts"))
        monkeypatch.setenv("NACR_PRESET", "tiny")
        luigi.task_register.Register.clear_instance_cache()

    def weights(task, name):
        blob = torch.load(task.artifact_dir / name, weights_only=True)
        return blob.get("state", blob)

    at("whole")
    whole = pipeline.TrainStage1(scene="demo")
    assert run(whole)
    want = {
        "FitNerf": weights(pipeline.FitNerf(scene="demo"), "nerf.pt"),
        "TrainStage1": weights(whole, "regressor.pt"),
    }
    at("killed")
    t1 = pipeline.TrainStage1(scene="demo")
    assert run(pipeline.IngestScene(scene="demo"))
    real_save, resumed = ckpt.save, []

    def save_then_die(path, step, *loop, **state):
        real_save(path, step, *loop, **state)
        raise RuntimeError(f"killed after step {step}")

    real_load = ckpt.load
    for stage, name in (("FitNerf", "nerf.pt"), ("TrainStage1", "regressor.pt")):
        task = getattr(pipeline, stage)(scene="demo")
        if stage == "TrainStage1":
            assert run(pipeline.FilterViews(scene="demo"))
            assert run(pipeline.SelectReferenceViews(scene="demo"))
        with monkeypatch.context() as m:
            m.setattr(ckpt, "save", save_then_die)
            with pytest.raises(RuntimeError, match="killed after step"):
                task.run()
        assert task.checkpoint_path.is_file() and not task.complete()
        with monkeypatch.context() as m:
            m.setattr(ckpt, "load", lambda p: resumed.append(real_load(p)) or resumed[-1])
            task.run()
        cfg = task.config()
        steps = cfg["train"].steps if stage == "TrainStage1" else cfg.steps
        assert resumed[-1]["step"] == ckpt.interval(steps)  # from the first checkpoint
        assert not task.checkpoint_path.parent.exists()  # removed once committed
        got = weights(task, name)
        assert got.keys() == want[stage].keys()
        assert all(torch.equal(got[k], want[stage][k]) for k in got), stage
    assert t1.complete()


def test_progress_lines_give_the_time_left_at_the_rate_so_far(monkeypatch):
    monkeypatch.setattr(work, "time", SimpleNamespace(time=lambda: 130.0))
    assert work.elapsed(100.0, 3, 12) == "(30 s, about 90 s left)"
    assert work.elapsed(100.0, 12, 12) == "(30 s)"  # done: nothing left to estimate
    assert work.elapsed(100.0, 0, 12) == "(30 s)"  # no rate yet


# sha256 of each stage's `settings_key` under each preset on a device without native
# bfloat16; `cpu`: those of the maps of the README's results table
PRESET_SETTINGS = {
    "cpu": {
        "IngestScene": "3c6cf68468af",
        "FitNerf": "871efb50d950",
        "BuildAnchorIndex": "367600f60e05",
        "RenderViews": "9b9f8f048adf",
        "FilterViews": "11bddc8522aa",
        "SelectReferenceViews": "882142865a54",
        "TrainStage1": "5e68fb4b5f9a",
        "TrainStage2": "276db5d41487",
        "LocalizeQueries": "3f19a663e905",
        "RefinePoses": "4632d5ec1c4c",
        "EvaluateScene": "6aa23c432a5e",
    },
    "paper": {
        "IngestScene": "ab539b2791e2",
        "FitNerf": "4e9dbd9314fc",
        "BuildAnchorIndex": "8466aa9529fe",
        "RenderViews": "6f17fb66364a",
        "FilterViews": "0c77190bf9ab",
        "SelectReferenceViews": "e9b909f04ddd",
        "TrainStage1": "e99af8157042",
        "TrainStage2": "741cf330825e",
        "LocalizeQueries": "503432599fd1",
        "RefinePoses": "2cc313863779",
        "EvaluateScene": "9ab4a4ead738",
    },
    "tiny": {
        "IngestScene": "cd6d64549fa6",
        "FitNerf": "3066df9ebbbd",
        "BuildAnchorIndex": "8e71776ba26d",
        "RenderViews": "e57900b62e5b",
        "FilterViews": "941d7cd168d4",
        "SelectReferenceViews": "89b6ffddf6a7",
        "TrainStage1": "2ff4eeef60f0",
        "TrainStage2": "ce1dced2cf17",
        "LocalizeQueries": "dce31d6065aa",
        "RefinePoses": "5d880926ba42",
        "EvaluateScene": "f626c6bc4613",
    },
}


@pytest.mark.parametrize("preset", sorted(PRESET_SETTINGS))
def test_each_preset_keeps_every_stage_key(roots, monkeypatch, preset):
    """Maps keep their versions across releases unless a change means them to re-key: a
    new config field, even at a default that behaves as before, re-keys every map from its
    stage on and refits it at a new seed (the seed follows the version), unless it is
    declared with `presets.option`. A change that is meant to re-key updates its stage's
    entry here."""
    # `bf16: auto` resolves by the device into the training stages' keys
    monkeypatch.setattr(regressor, "native_bf16", lambda device: False)
    got = {
        name: key_digest(getattr(pipeline, name)(scene="demo", preset=preset).settings_key())
        for name in pipeline.STAGES
    }
    assert sorted(PRESET_SETTINGS) == sorted(presets.PRESETS)
    assert got == PRESET_SETTINGS[preset]


def test_an_option_enters_the_key_only_when_set():
    """A field declared with `presets.option` keys a config only away from its default, so
    adding one keeps every map's version; an ordinary field keys it at any value."""

    @dataclasses.dataclass(frozen=True)
    class Inner:
        x: int = 1

    @dataclasses.dataclass(frozen=True)
    class Before:
        a: float = 0.5
        inner: Inner = dataclasses.field(default_factory=Inner)

    @dataclasses.dataclass(frozen=True)
    class After(Before):
        b: float = presets.option(0.0)
        c: tuple = presets.option((1, 2))

    before = {"a": 0.5, "inner": {"x": 1}}
    assert base.jsonable(Before()) == before
    assert base.jsonable(After()) == before
    assert base.jsonable(After(b=0.25)) == {**before, "b": 0.25}
    assert base.jsonable(After(c=(1, 3))) == {**before, "c": [1, 3]}
    assert key_digest(base.jsonable(After(b=0.25))) != key_digest(before)


@pytest.mark.skipif(base._libc() is None, reason="malloc_trim needs glibc")
def test_memory_freed_by_earlier_work_goes_back_before_a_stage():
    """glibc keeps freed heap memory below a live block; `release_memory`, which runs
    before each stage, returns it, so a stage's peak is not an earlier stage's residue."""
    rss = base.PeakMemory.rss_mb
    before = rss()
    blocks = [bytearray(64 * 1024) for _ in range(3000)]  # ~190 MB from the heap
    keep = blocks[-1]  # a live block above the freed ones: free() cannot shrink the heap
    del blocks
    held = rss()
    base.release_memory()
    after = rss()
    assert held - before > 150  # what the allocator kept
    assert after - before < 40  # handed back
    assert len(keep) == 64 * 1024


def test_peak_memory_counts_a_brief_peak_and_nests():
    """A 200 MB block held for no time at all counts in the peak of the block around it and
    of the block around that, not in a block that starts after it is freed."""
    import numpy as np

    with base.PeakMemory() as outer:
        start = base.PeakMemory.rss_mb()
        with base.PeakMemory() as first:
            spike = np.ones(200 * 2**20 // 8)
            del spike
        with base.PeakMemory() as second:
            small = np.ones(2**20 // 8)
            del small
    assert first.peak_mb - start > 190
    assert outer.peak_mb - start > 190
    assert second.peak_mb - start < 50
