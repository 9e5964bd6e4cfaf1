"""Versioned, atomic artifacts: the base every stage task derives from.

An artifact lives at ``<artifact_root>/<scene>/<Stage>/<version>/``. The version is a short hash
of the stage name, its significant parameters, the resolved component config, a per-stage code
version and the versions of everything it requires. A task builds into a temporary directory and
renames it into place as its last step, so a crash never leaves a directory that looks complete;
``latest`` is a symlink to the newest complete version, replaced atomically.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import datetime as dt
import fcntl
import functools
import gc
import hashlib
import json
import logging
import os
import platform
import shutil
import socket
import subprocess
import threading
import time
import uuid
from importlib import metadata
from pathlib import Path

import luigi
import torch

from data_contracts import ContractError, read_manifest, validate_manifest
from nacr_core import work
from nacr_core.presets import KEYED_WHEN_SET, PRESETS

log = logging.getLogger("nacr")
if not log.handlers:  # progress lines of long stages reach the terminal under luigi
    _h = logging.StreamHandler()
    _h.setFormatter(logging.Formatter("%(asctime)s nacr: %(message)s", "%H:%M:%S"))
    log.addHandler(_h)
    log.setLevel(logging.INFO)
    log.propagate = False

PACKAGES = ("torch", "numpy", "pyarrow", "luigi", "pycolmap", "opencv-python-headless")


class nacr(luigi.Config):  # noqa: N801 - the section name in luigi.cfg is [nacr]
    data_root = luigi.Parameter(default="data", description="folder of scenes (NACR_DATA_ROOT)")
    artifact_root = luigi.Parameter(
        default="artifacts", description="where artifacts go (NACR_ARTIFACT_ROOT)"
    )
    preset = luigi.Parameter(default="cpu", description="preset name (NACR_PRESET)")
    threads = luigi.IntParameter(
        default=0,
        description="torch CPU threads per task, 0: torch's default (every core) (NACR_THREADS)",
    )


def settings() -> dict[str, str]:
    """[nacr] from luigi.cfg, overridden by NACR_DATA_ROOT / NACR_ARTIFACT_ROOT / NACR_PRESET /
    NACR_THREADS; a bad preset or thread count raises an error naming where it was set."""
    cfg = nacr()
    out, source = {}, {}
    for key in ("data_root", "artifact_root", "preset", "threads"):
        env = f"NACR_{key.upper()}"
        out[key] = os.environ.get(env, str(getattr(cfg, key)))
        source[key] = env if env in os.environ else f"luigi.cfg [nacr] {key}"
    if out["preset"] not in PRESETS:
        raise ValueError(
            f"{source['preset']}: unknown preset {out['preset']!r}; known: "
            f"{', '.join(sorted(PRESETS))}"
        )
    if not out["threads"].isdigit():
        raise ValueError(
            f"{source['threads']}: {out['threads']!r} is not a thread count (an "
            "integer >= 0; 0: every core)"
        )
    return out


def check_scene_name(name: str) -> str:
    """A scene name is one folder name under the data and artifact roots: not empty, no path
    separator, not `.` or `..` (so it cannot escape the artifact root); spaces are fine."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"scene name {name!r}: must be one folder name (no '/', not '.' or '..')")
    return name


class SceneParameter(luigi.Parameter):
    """The scene name, checked wherever a task is made (command line or code)."""

    def normalize(self, x):
        return check_scene_name(str(x))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def key_digest(key: dict) -> str:
    """The 12 hex digits a version key hashes to (sha256 of its sorted JSON)."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]


def jsonable(value):
    """`value` as the JSON a version key or a manifest holds: a config dataclass as its
    fields, less the `presets.option` fields left at their defaults, which key nothing."""
    if dataclasses.is_dataclass(value):
        return {
            f.name: jsonable(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not (f.metadata.get(KEYED_WHEN_SET) and getattr(value, f.name) == f.default)
        }
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


class SceneParams:
    """The parameters every task of a scene takes: which scene, which preset, which device."""

    scene = SceneParameter(description="scene name under the data root")
    preset = luigi.Parameter(default="", description="preset name; empty: [nacr] preset")
    device = luigi.Parameter(
        default="",
        significant=False,
        description="torch device; empty: cuda when available, else cpu",
    )

    @property
    def preset_name(self) -> str:
        return self.preset or settings()["preset"]


class ArtifactTask(SceneParams, luigi.Task):
    """A stage that materialises one versioned artifact directory.

    Subclasses set CODE_VERSION (bump it when the stage's output changes for the same inputs),
    implement ``requires()`` and ``build(out_dir) -> figures``, and may override ``config()``
    (the resolved component config, part of the version) and ``fingerprint()``. A
    parameter named in a KEYED_ELSEWHERE of the class or its mixins keys the version only
    through config(), fingerprint() or an upstream task, not as a parameter of its own.
    """

    CODE_VERSION = 1
    resources = {}
    KEYED_ELSEWHERE: tuple[str, ...] = ()

    # ------------------------------------------------------------------ identity
    @property
    def torch_device(self) -> str:
        if self.device:
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def config(self):
        """The resolved component config this stage runs with (a dataclass), or None."""
        return None

    def fingerprint(self) -> dict:
        """Extra inputs that key the version (IngestScene: the source files)."""
        return {}

    def upstream(self) -> dict[str, ArtifactTask]:
        req = self.requires()
        if req is None:
            return {}
        if isinstance(req, dict):
            return dict(req)
        if isinstance(req, ArtifactTask):
            return {req.get_task_family(): req}
        return {t.get_task_family(): t for t in req}

    def significant_params(self) -> dict:
        """The parameters that key the version as themselves: the preset (resolved) and
        every significant one not keyed elsewhere."""
        skip = {n for c in type(self).__mro__ for n in getattr(c, "KEYED_ELSEWHERE", ())}
        out = {}
        for name, param in self.get_params():
            if param.significant and name != "preset" and name not in skip:
                out[name] = param.serialize(getattr(self, name))
        out["preset"] = self.preset_name
        return out

    def settings_key(self) -> dict:
        """What of the version key the code and settings give, without the data: the stage,
        its parameters, its resolved config and its code version. Any change to it, a config
        field added at its default included (unless declared with `presets.option`), re-keys
        this stage and every one after it."""
        return {
            "stage": self.get_task_family(),
            "params": self.significant_params(),
            "config": jsonable(self.config()),
            "code_version": self.CODE_VERSION,
        }

    def version(self) -> str:
        if getattr(self, "_version", None) is None:
            key = {
                **self.settings_key(),
                "upstream": {k: t.version() for k, t in sorted(self.upstream().items())},
                "fingerprint": self.fingerprint(),
            }
            self._version = key_digest(key)
        return self._version

    # ------------------------------------------------------------------ paths
    @property
    def stage_dir(self) -> Path:
        return Path(settings()["artifact_root"]) / self.scene / self.get_task_family()

    @property
    def artifact_dir(self) -> Path:
        return self.stage_dir / self.version()

    def output(self):
        return luigi.LocalTarget(str(self.artifact_dir / "manifest.json"))

    def upstream_dir(self, name: str) -> Path:
        return self.upstream()[name].artifact_dir

    @property
    def checkpoint_path(self) -> Path:
        """Where a long stage keeps its training checkpoint while it builds this version: a
        rerun after a crash resumes from it; a committed build removes it."""
        return self.stage_dir / f".ckpt-{self.version()}" / "checkpoint.pt"

    # ------------------------------------------------------------------ completeness
    def complete(self) -> bool:
        manifest_path = self.artifact_dir / "manifest.json"
        if not manifest_path.is_file():
            return False
        problem = verify_artifact(self.artifact_dir)
        if problem:
            log.warning("%s: %s; rebuilding", self.artifact_dir, problem)
            quarantine(self.artifact_dir)
            return False
        repair_latest(self.stage_dir, self.version())
        return True

    # ------------------------------------------------------------------ run
    def build(self, out_dir: Path) -> dict:
        raise NotImplementedError

    def run(self):
        threads = int(settings()["threads"])
        if threads > 0:  # several workers on one machine: each takes its share of the cores
            torch.set_num_threads(threads)
        try:
            self.stage_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OSError(
                f"{self.stage_dir}: cannot create the artifact directory ({e}); the artifact "
                "root is set by NACR_ARTIFACT_ROOT or luigi.cfg [nacr] artifact_root"
            ) from e
        # One builder per stage and scene at a time: a second run (cron firing again) waits
        # here, then finds the version complete instead of building it twice.
        with stage_lock(self.stage_dir):
            if (self.artifact_dir / "manifest.json").is_file() and not verify_artifact(
                self.artifact_dir
            ):
                log.info("%s: completed by another run meanwhile", self.artifact_dir)
                return
            self._build_and_commit()

    def _build_and_commit(self):
        tmp = self.stage_dir / f".tmp-{self.version()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.mkdir()
        except OSError as e:
            raise OSError(
                f"{tmp}: cannot write to the artifact root ({e}); it is set by "
                "NACR_ARTIFACT_ROOT or luigi.cfg [nacr] artifact_root"
            ) from e
        started, t0 = dt.datetime.now(dt.UTC), time.time()
        commit = source_commit()  # before the build: the code that runs it, not a later HEAD
        release_memory()  # the peak is this stage's, not the high-water mark of those before
        peak = PeakMemory()
        log.info(
            "%s[%s] %s: building into %s", self.get_task_family(), self.scene, self.version(), tmp
        )
        try:
            with peak, work.measure() as counts:
                try:
                    figures = self.build(tmp) or {}
                except OSError as e:  # disk full, quota, I/O error: say where it was writing
                    raise OSError(e.errno, f"{tmp}: writing the artifact failed: {e}") from e
            manifest = {
                "stage": self.get_task_family(),
                "scene": self.scene,
                "version": self.version(),
                "parameters": {**self.significant_params(), "config": jsonable(self.config())},
                "upstream": {k: t.version() for k, t in sorted(self.upstream().items())},
                "code_version": self.CODE_VERSION,
                "started": started.isoformat(),
                "finished": dt.datetime.now(dt.UTC).isoformat(),
                "duration_s": float(time.time() - t0),
                "peak_rss_mb": peak.peak_mb,
                "host": socket.gethostname(),
                "machine": machine(self.torch_device),
                "commit": commit,
                "packages": _package_versions(),
                "figures": jsonable(figures),
                "work": dict(sorted(counts.items())),
                "files": {
                    str(p.relative_to(tmp)): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
                    for p in sorted(tmp.rglob("*"))
                    if p.is_file()
                },
            }
            validate_manifest(manifest, tmp / "manifest.json")
            (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
            _fsync_dir(tmp)
            final = self.artifact_dir
            if final.exists():  # a concurrent run finished the same version first
                log.info("%s already complete; discarding this build", final)
                shutil.rmtree(tmp)
            else:
                os.rename(tmp, final)
            shutil.rmtree(self.checkpoint_path.parent, ignore_errors=True)  # no longer needed
            set_latest(self.stage_dir, self.version())
            log.info(
                "%s[%s] %s: done in %.1f s %s",
                self.get_task_family(),
                self.scene,
                self.version(),
                time.time() - t0,
                _short(figures),
            )
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def stage_lock(stage_dir: Path):
    """An exclusive advisory lock (flock) on <stage_dir>/.lock; released if the holder dies."""
    with open(stage_dir / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@functools.cache
def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return None


def release_memory() -> None:
    """Hand the memory that earlier work freed back to the system (glibc's `malloc_trim`).
    The allocator otherwise keeps it: a process that maps scene after scene (RemapScenes,
    bench.run) would hold the high-water mark of every stage before, and each later stage's
    peak would count it."""
    gc.collect()
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def _hwm_mb() -> float | None:
    """The kernel's high-water mark of this process's resident memory (VmHWM), or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class PeakMemory:
    """Peak resident memory of this process while the block runs. On Linux it is the
    kernel's own high-water mark, reset to the current size as the block starts
    (/proc/self/clear_refs): exact, however brief the peak, and blocks may nest (a reset
    first hands the mark so far to the blocks open around it). Elsewhere, or where the reset
    is refused, the resident size sampled every 50 ms."""

    _open: list[PeakMemory] = []  # blocks running now, outermost first

    def __init__(self):
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = None

    @staticmethod
    def rss_mb() -> float:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except OSError:  # not Linux: fall back to the process-lifetime peak
            import resource

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    @classmethod
    def _reset_mark(cls) -> bool:
        mark = _hwm_mb()
        if mark is None:
            return False
        for outer in cls._open:
            outer.peak_mb = max(outer.peak_mb, mark)
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            return False
        return True

    def _poll(self):
        while not self._stop.wait(0.05):
            self.peak_mb = max(self.peak_mb, self.rss_mb())

    def __enter__(self):
        self.peak_mb = self.rss_mb()
        if not self._reset_mark():
            self._thread = threading.Thread(target=self._poll, daemon=True)
            self._thread.start()
        PeakMemory._open.append(self)
        return self

    def __exit__(self, *exc):
        PeakMemory._open.remove(self)
        if self._thread is None:
            self.peak_mb = max(self.peak_mb, _hwm_mb() or 0.0)
        else:
            self._stop.set()
            self._thread.join()
        self.peak_mb = float(max(self.peak_mb, self.rss_mb()))


def repair_latest(stage_dir: Path, version: str) -> None:
    """Point `latest` at `version` (complete) where it names no complete version or one that
    finished earlier: a run killed between committing a version and moving `latest` leaves
    it behind, and the next run finds the version complete and builds nothing."""
    link = stage_dir / "latest"
    current = stage_dir / os.readlink(link) if link.is_symlink() else None
    if current is not None and current.name == version:
        return

    def finished(d: Path) -> str | None:
        try:
            return read_manifest(d / "manifest.json")["finished"]
        except (ContractError, KeyError):
            return None

    old = finished(current) if current is not None else None
    if old is None or old < (finished(stage_dir / version) or ""):
        set_latest(stage_dir, version)


def set_latest(stage_dir: Path, version: str) -> None:
    link = stage_dir / "latest"
    tmp = stage_dir / f".latest-{uuid.uuid4().hex[:8]}"
    os.symlink(version, tmp)
    os.replace(tmp, link)


def verify_artifact(artifact_dir: Path) -> str | None:
    """None when the artifact's files match its manifest; else what is wrong."""
    try:
        manifest = read_manifest(artifact_dir / "manifest.json")
    except ContractError as e:
        return str(e)
    for rel, info in manifest["files"].items():
        p = artifact_dir / rel
        if not p.is_file():
            return f"{rel} is missing"
        if p.stat().st_size != info["bytes"] or _sha256(p) != info["sha256"]:
            return f"{rel} does not match its recorded checksum"
    return None


def quarantine(artifact_dir: Path) -> None:
    """Move a broken artifact aside (never delete evidence) so that it is rebuilt. A move
    that fails raises: the broken directory must not stay where a rebuild would find it."""
    target = artifact_dir.with_name(f".broken-{artifact_dir.name}-{uuid.uuid4().hex[:6]}")
    try:
        os.rename(artifact_dir, target)
    except FileNotFoundError:  # another run moved it aside first
        pass
    except OSError as e:
        raise OSError(
            f"{artifact_dir}: broken artifact could not be moved aside to {target.name} ({e}); "
            "remove it by hand"
        ) from e


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@functools.cache
def machine(device: str = "cpu") -> str:
    """The CPU's model and core count (and the GPU's name when `device` is CUDA), as the
    results tables name a machine."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    out = f"{cpu}, {os.cpu_count()} cores"
    if device.startswith("cuda") and torch.cuda.is_available():
        out += f", {torch.cuda.get_device_name(torch.device(device))}"
    return out


@functools.cache
def source_commit() -> str:
    """The commit of the checkout this code runs from (suffixed "+changes" where tracked
    files differ from it), or "unknown" outside a git checkout; read once a process, when
    its first stage starts to build."""
    repo = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        run = subprocess.run(
            ["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=10, check=True
        )
        return run.stdout.strip()

    try:
        head = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


def _package_versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _short(figures: dict) -> str:
    items = [
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in figures.items()
        if isinstance(v, (int, float, str))
    ]
    return ", ".join(items[:8])
