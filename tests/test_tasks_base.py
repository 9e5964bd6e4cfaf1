"""The versioned-artifact base: atomic commit, version keys, no-op reruns."""

from pathlib import Path

import luigi
import pytest

from tasks.base import ArtifactTask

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
