"""Operations: remapping, concurrency, SIGKILL resume, retention, luigid, inspection."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import imageio.v3 as imageio
import luigi
import pyarrow as pa
import pyarrow.parquet as pq

import pipeline
from nacr_core import demo
from pipeline import gc as retention
from pipeline import inspect as inspection
from pipeline.artifacts import latest, versions

REPO = Path(__file__).resolve().parents[1]
TINY_DEMO = demo.DemoConfig(width=64, height=48, frames_per_sequence=10, query_frames=4)


def manifests(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in root.rglob("manifest.json")}


def luigi_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "luigi", "--module", "pipeline", *args]


def env_for(data: Path, art: Path, **extra) -> dict:
    return {
        **os.environ,
        "NACR_DATA_ROOT": str(data),
        "NACR_ARTIFACT_ROOT": str(art),
        "NACR_PRESET": "tiny",
        "PYTHONUNBUFFERED": "1",
        **extra,
    }


def change_one_pixel(path):
    img = imageio.imread(path)
    img[0, 0] = 255 - img[0, 0]
    imageio.imwrite(path, img)


def test_remap_runs_nothing_when_unchanged_and_only_the_changed_scene(roots):
    data, art = roots
    demo.generate(data / "a", TINY_DEMO)
    demo.generate(data / "b", TINY_DEMO)
    assert luigi.build([pipeline.RemapScenes()], local_scheduler=True, log_level="WARNING")
    first = manifests(art)
    assert len(first) == 2 * len(pipeline.STAGES)
    luigi.task_register.Register.clear_instance_cache()
    assert luigi.build([pipeline.RemapScenes()], local_scheduler=True, log_level="WARNING")
    assert manifests(art) == first  # no task ran
    img = sorted((data / "b" / "train" / "rgb").iterdir())[0]
    os.utime(img, ns=(time.time_ns(), time.time_ns()))  # a fresh copy of the same data
    luigi.task_register.Register.clear_instance_cache()
    assert luigi.build([pipeline.RemapScenes()], local_scheduler=True, log_level="WARNING")
    assert manifests(art) == first  # content, not mtimes, keys the artifacts
    change_one_pixel(img)
    luigi.task_register.Register.clear_instance_cache()
    assert luigi.build([pipeline.RemapScenes()], local_scheduler=True, log_level="WARNING")
    after = manifests(art)
    assert {p: t for p, t in after.items() if p in first} == first  # old versions untouched
    new = [p for p in after if p not in first]
    assert len(new) == len(pipeline.STAGES) and all(p.parts[-4] == "b" for p in new)
    assert len(versions(art / "b", "IngestScene")) == 2  # the old version stays readable


def test_two_concurrent_runs_build_each_stage_once(roots):
    data, art = roots
    env = env_for(data, art)
    procs = [
        subprocess.Popen(
            luigi_cmd(task, "--scene", "demo"),
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for task in ("EvaluateScene", "MapScene")
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    for stage_dir in (art / "demo").iterdir():
        vs = versions(art / "demo", stage_dir.name)
        assert [v.status for v in vs] == ["complete"], (stage_dir, vs)
        assert not [p for p in stage_dir.iterdir() if p.name.startswith(".tmp")]


def test_a_failed_run_exits_with_the_configured_code_from_any_folder(roots, tmp_path):
    """Luigi reads luigi.cfg from the working folder or from LUIGI_CONFIG_PATH (README,
    Configuration); its [retcode] makes a failed stage exit 30 wherever cron starts it."""
    data, art = roots
    demo.generate(data / "demo", TINY_DEMO)
    img = sorted((data / "demo" / "train" / "rgb").iterdir())[2]
    img.write_bytes(b"")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for cwd, extra in ((REPO, {}), (elsewhere, {"LUIGI_CONFIG_PATH": str(REPO / "luigi.cfg")})):
        r = subprocess.run(
            luigi_cmd("IngestScene", "--scene", "demo"),
            cwd=cwd,
            env=env_for(data, art, **extra),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 30, r.stdout + r.stderr
        assert f"{img}: image file is empty (0 bytes)" in r.stdout + r.stderr
    assert latest(art / "demo", "IngestScene") is None


def test_sigkill_mid_stage_then_resume(roots):
    data, art = roots
    env = env_for(data, art)
    p = subprocess.Popen(
        luigi_cmd("EvaluateScene", "--scene", "demo"),
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 300
    stage = art / "demo" / "TrainStage1"
    while time.time() < deadline and not (
        stage.is_dir() and any(q.name.startswith(".tmp") for q in stage.iterdir())
    ):
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    before = manifests(art)
    done = {q.parts[-3] for q in before}
    assert "FitNerf" in done and "TrainStage1" not in done
    assert [v.status for v in versions(art / "demo", "TrainStage1")] == ["failed"]
    r = subprocess.run(
        luigi_cmd("EvaluateScene", "--scene", "demo"),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    after = manifests(art)
    assert {q: t for q, t in after.items() if q in before} == before  # not redone
    assert len(after) == len(pipeline.STAGES)
    # the resumed chain has the versions an uninterrupted run computes
    luigi.task_register.Register.clear_instance_cache()
    assert latest(art / "demo", "EvaluateScene") == pipeline.EvaluateScene(scene="demo").version()


def test_retention_keeps_exactly_what_latest_needs(roots):
    data, art = roots
    demo.generate(data / "demo", TINY_DEMO)
    t1 = pipeline.TrainStage1(scene="demo")
    assert luigi.build([t1], local_scheduler=True, log_level="WARNING")
    old = {t.artifact_dir for t in _chain(t1)}
    img = sorted((data / "demo" / "train" / "rgb").iterdir())[0]
    change_one_pixel(img)  # new data: every stage re-keys
    luigi.task_register.Register.clear_instance_cache()
    t2 = pipeline.TrainStage1(scene="demo")
    assert luigi.build([t2], local_scheduler=True, log_level="WARNING")
    (art / "demo" / "FitNerf" / ".tmp-deadbeef0000-1234").mkdir()  # an abandoned build
    plan = retention.plan(art, keep=1)
    new = {t.artifact_dir for t in _chain(t2)}
    assert set(plan) - {art / "demo" / "FitNerf" / ".tmp-deadbeef0000-1234"} == old
    assert retention.main(["--keep", "1", "--artifact-root", str(art), "--dry-run"]) == 0
    assert all(p.exists() for p in plan)
    retention.main(["--keep", "1", "--artifact-root", str(art)])
    assert all(not p.exists() for p in plan) and all(p.exists() for p in new)
    luigi.task_register.Register.clear_instance_cache()
    assert pipeline.TrainStage1(scene="demo").complete()


def _chain(task):
    out, todo = [], [task]
    while todo:
        t = todo.pop()
        out.append(t)
        todo += list(t.upstream().values())
    return out


def test_inspect_finished_and_half_finished(roots):
    data, art = roots
    assert luigi.build([pipeline.FitNerf(scene="demo")], local_scheduler=True, log_level="WARNING")
    (art / "demo" / "RenderViews" / ".tmp-0123456789ab-ffff").mkdir(parents=True)
    buf = io.StringIO()
    inspection.describe(art / "demo", None, out=buf)
    text = buf.getvalue()
    assert "FitNerf" in text and "IngestScene" in text and "complete" in text
    assert "heldout_psnr=" in text
    assert "RenderViews" in text and "failed" in text  # abandoned build, nobody holds the lock
    buf = io.StringIO()
    inspection.describe(art / "demo", "IngestScene", out=buf)  # one stage: its list figures too
    assert "    rotated_180: (none)" in buf.getvalue()
    buf = io.StringIO()
    assert inspection.show_table(art / "demo", "IngestScene", "frames", 3, out=buf) == 0
    assert "frame_id: string" in buf.getvalue() and "train/seq1-frame-000000" in buf.getvalue()
    assert "contract 'frames': valid" in buf.getvalue()
    # a table edited by hand so that it breaks its contract is reported as broken
    ver = art / "demo" / "IngestScene" / "latest"
    t = pq.read_table(ver / "frames.parquet")
    pq.write_table(
        t.set_column(
            t.schema.get_field_index("split"), "split", pa.array(["nowhere"] * t.num_rows)
        ),
        ver / "frames.parquet",
    )
    buf = io.StringIO()
    assert inspection.show_table(art / "demo", "IngestScene", "frames", 3, out=buf) == 1
    assert "contract 'frames' broken" in buf.getvalue() and "'nowhere'" in buf.getvalue()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def luigid(tmp_path: Path, data: Path, art: Path):
    """A central scheduler on a free local port; yields (port, the environment of a worker
    that uses it, with its own copy of luigi.cfg)."""
    port = _free_port()
    cfg = tmp_path / "central.cfg"
    cfg.write_text(
        (REPO / "luigi.cfg")
        .read_text()
        .replace("local_scheduler = true", "local_scheduler = false")
    )
    env = env_for(data, art, LUIGI_CONFIG_PATH=str(cfg))
    server = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("luigid")),
            "--port",
            str(port),
            "--address",
            "127.0.0.1",
            "--state-path",
            str(tmp_path / "state.pickle"),
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(100):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        yield port, env
    finally:
        server.terminate()
        server.wait(timeout=30)


def remap_cmd(port: int, workers: int) -> list[str]:
    return luigi_cmd(
        "RemapScenes",
        "--workers",
        str(workers),
        "--scheduler-host",
        "127.0.0.1",
        "--scheduler-port",
        str(port),
    )


def test_central_scheduler_with_two_workers(roots, tmp_path):
    data, art = roots
    demo.generate(data / "a", TINY_DEMO)
    demo.generate(data / "b", TINY_DEMO)
    with luigid(tmp_path, data, art) as (port, env):
        r = subprocess.run(
            remap_cmd(port, 2), cwd=REPO, env=env, capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, r.stdout + r.stderr
        # the central scheduler saw the tasks of both scenes through
        url = f"http://127.0.0.1:{port}/api/task_list?data=" + urllib.parse.quote(
            json.dumps({"status": "DONE", "upstream_status": "", "search": "EvaluateScene"})
        )
        done = json.loads(urllib.request.urlopen(url, timeout=10).read())["response"]
        assert sorted(t["params"]["scene"] for t in done.values()) == ["a", "b"]
        for scene in ("a", "b"):
            assert latest(art / scene, "EvaluateScene") is not None


def test_two_worker_hosts_share_one_scheduler_and_artifact_root(roots, tmp_path):
    """Two worker processes started as two hosts would start them (each in its own working
    folder with its own copy of the config) against one luigid and one artifact root, over
    four scenes: every stage of every scene is built once, by one of them, and no two
    `gpu` tasks (FitNerf, the anchor index, the training stages) ever run at once."""
    data, art = roots
    scenes = ["a", "b", "c", "d"]
    for scene in scenes:
        demo.generate(data / scene, TINY_DEMO)
    with luigid(tmp_path, data, art) as (port, env):
        env = {**env, "NACR_THREADS": "1"}
        hosts = []
        for name in ("host1", "host2"):
            (tmp_path / name).mkdir()
            hosts.append(  # each host's own pid lock, as on its own disk
                subprocess.Popen(
                    [
                        *remap_cmd(port, 1),
                        "--lock-pid-dir",
                        str(tmp_path / name),
                        "--worker-keep-alive",
                    ],
                    cwd=tmp_path / name,
                    env=env,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
            )
        logs = [h.communicate(timeout=900)[0] for h in hosts]
        # a host that finds tasks another host ran or runs exits with already_running (10)
        # or not_run (25), luigi.cfg's [retcode]; failures would be 30 and above
        assert {h.returncode for h in hosts} <= {0, 10, 25}, "\n".join(logs)
    built = re.findall(r"nacr: (\w+)\[(\w+)\] \w+: building into", "\n".join(logs))
    stages = pipeline.STAGES
    assert sorted(built) == sorted((st, sc) for st in stages for sc in scenes)
    assert all(re.search(r": building into", log) for log in logs), "one host built nothing"
    runs = []
    for scene in scenes:
        for st in stages:
            done = [d for d in (art / scene / st).iterdir() if not d.name.startswith(".")]
            assert [d.name for d in done if d.name != "latest"] == [latest(art / scene, st)]
            if getattr(pipeline, st).resources.get("gpu"):
                m = json.loads((art / scene / st / "latest" / "manifest.json").read_text())
                runs.append((m["started"], m["finished"], f"{st}[{scene}]"))
    runs.sort()
    gpu = [st for st in stages if getattr(pipeline, st).resources.get("gpu")]
    assert len(gpu) >= 3 and len(runs) == len(gpu) * len(scenes)
    for (_, end, a), (start, _, b) in zip(runs, runs[1:]):
        assert end <= start, f"{a} and {b} held the gpu resource at once"
