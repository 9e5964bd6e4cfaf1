"""Scene readers (ACE layout, COLMAP, NeRF transforms.json, LLFF, Middlebury) and ingest.

Every reader converts on the way in to one canonical form: OpenCV camera axes, world_from_cam
(R, centre), pinhole K plus optional OpenCV distortion (k1, k2, p1, p2[, k3]) that ingest removes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import audit, work
from . import geometry as geo

log = logging.getLogger("nacr")

# Every format OpenCV reads, matched case-insensitively; other files in an image folder are
# listed (Scene.ignored, a warning), never dropped silently.
IMAGE_SUFFIXES = frozenset(
    ".bmp .dib .jpeg .jpg .jpe .jp2 .png .webp .avif .pbm .pgm .ppm .pxm .pnm .sr .ras "
    ".tiff .tif .exr .hdr .pic".split()
)
MIN_MAPPING_FRAMES = 4
"""The fewest mapping frames NaCR maps: the regressor is conditioned on 3 reference views
(distinct mapping frames) and the NeRF and the orientation audit need overlapping views."""
LAYOUTS = (
    "ACE layout ({train,test}/{rgb,poses,calibration})",
    "COLMAP (sparse/0 or sparse/)",
    "NeRF transforms.json",
    "LLFF poses_bounds.npy",
    "Middlebury *_par.txt",
)
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])


class SceneError(ValueError):
    """A scene on disk is missing, malformed or inconsistent; the message names the file."""


@dataclass
class Frame:
    frame_id: str
    split: str
    image_path: Path
    K_33: np.ndarray
    R_world_from_cam_33: np.ndarray
    centre_3: np.ndarray
    width: int
    height: int
    distortion: np.ndarray | None = None
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) or None for a pinhole image."""
    rotated_180: bool = False
    """The stored image is turned by 180 degrees relative to its calibration (found by
    `fix_orientation`); `load_image` turns it back."""


@dataclass
class Scene:
    name: str
    root: Path
    layout: str
    frames: list[Frame] = field(default_factory=list)
    metric: bool = False
    """Whether scene units are metres (enables the cm recall thresholds)."""
    ignored: list[str] = field(default_factory=list)
    """Files in the scene's image folders that are not images (relative paths)."""

    def split(self, name: str) -> list[Frame]:
        return [f for f in self.frames if f.split == name]


@dataclass(frozen=True)
class IngestConfig:
    long_side: int = 224
    """Working resolution: the longer image side after resizing, in pixels."""
    nerf_long_side: int = 0
    """The longer side of a second copy of each image, for the NeRF and NPR (0, or not above
    the working resolution: none; never above the source image). NPR's accuracy is bounded by
    the pixels it matches: at `cpu` on fox, NPR from the same CRR poses went from 0.100 deg /
    0.31% of scale with 192 px images to 0.056 deg / 0.15% with 384 px ones."""
    query_every: int = 8
    """Without a dataset split, frame i (file order) is a query when i % query_every == 0."""
    orientation_audit: audit.AuditConfig | None = field(default_factory=audit.AuditConfig)
    """Check every posed image against its pose and turn back the ones stored upside down
    (`audit.audit_orientation`; on temple_ring: 16 of 47); None: off."""


# ----------------------------------------------------------------------------- scene lookup
def resolve_scene_dir(data_root: Path, scene: str) -> Path:
    """`Bears` finds <root>/Bears, also <root>/wayspots_bears or 7scenes_bears, any case."""
    data_root = Path(data_root)
    if not data_root.is_dir():
        raise SceneError(f"{data_root}: data root does not exist")
    want = scene.lower()
    candidates = {p.name.lower(): p for p in data_root.iterdir() if p.is_dir()}
    if want in candidates:
        return candidates[want]
    for name, p in candidates.items():
        if re.sub(r"^(wayspots|7scenes|cambridge|12scenes)_", "", name) == want:
            return p
    raise SceneError(
        f"{data_root / scene}: no such scene; scenes here: "
        f"{sorted(p.name for p in candidates.values()) or 'none'}"
    )


def source_files(scene_dir: Path) -> list[Path]:
    return sorted(p for p in Path(scene_dir).rglob("*") if p.is_file())


def fingerprint(scene_dir: Path) -> dict:
    """Relative path, size and content hash (BLAKE2b) of every source file: changed content
    re-keys the artifacts; a fresh copy of the same data (new mtimes) does not."""
    scene_dir = Path(scene_dir)
    out = {}
    for p in source_files(scene_dir):
        with open(p, "rb") as f:
            digest = hashlib.file_digest(f, "blake2b").hexdigest()[:32]
        out[str(p.relative_to(scene_dir))] = [p.stat().st_size, digest]
    return out


def load_scene(scene_dir: Path, query_every: int = 8) -> Scene:
    """Detect the layout of `scene_dir` and read it."""
    d = Path(scene_dir)
    if not d.is_dir():
        raise SceneError(f"{d}: scene folder does not exist")
    if (d / "train").is_dir() and (d / "train" / "rgb").is_dir():
        scene = read_ace(d)
    elif (d / "sparse").is_dir():
        scene = read_colmap(d, query_every)
    elif (d / "transforms.json").is_file():
        scene = read_transforms(d, query_every)
    elif (d / "poses_bounds.npy").is_file():
        scene = read_llff(d, query_every)
    elif list(d.glob("*_par.txt")):
        scene = read_middlebury(d, query_every)
    else:
        raise SceneError(f"{d}: no known scene layout; looked for: {'; '.join(LAYOUTS)}")
    _check_scene(scene)
    return scene


def _check_scene(scene: Scene) -> None:
    if not scene.frames:
        raise SceneError(f"{scene.root}: scene has no frames")
    for f in scene.frames:
        src = f.image_path
        if not src.is_file():
            raise SceneError(f"{src}: image is missing")
        if src.stat().st_size == 0:
            raise SceneError(f"{src}: image file is empty (0 bytes)")
        if not (
            np.all(np.isfinite(f.K_33))
            and np.all(np.isfinite(f.R_world_from_cam_33))
            and np.all(np.isfinite(f.centre_3))
        ):
            raise SceneError(f"{src}: pose or intrinsics contain NaN or infinity")
        if f.K_33[0, 0] <= 0 or f.K_33[1, 1] <= 0:
            raise SceneError(
                f"{src}: focal length must be positive, got fx={f.K_33[0, 0]}, fy={f.K_33[1, 1]}"
            )
        if not geo.is_rotation(f.R_world_from_cam_33, tol=1e-3):
            raise SceneError(f"{src}: rotation is not orthonormal with det 1")
        check_intrinsics(src, f.K_33, f.width, f.height)
    if not scene.split("train"):
        raise SceneError(f"{scene.root}: scene has no mapping (train) frames")


def check_mappable(scene: Scene, long_side: int) -> None:
    """What ingest requires of a scene beyond readable frames: at least MIN_MAPPING_FRAMES
    mapping frames, cameras that do not all sit at one point, and every frame of one working
    size at `long_side` (the regressor trains on batches of equal images)."""
    train = scene.split("train")
    if len(train) < MIN_MAPPING_FRAMES:
        raise SceneError(
            f"{scene.root}: {len(train)} mapping (train) frames; NaCR maps scenes of at least "
            f"{MIN_MAPPING_FRAMES} (3 reference views and overlapping views for the NeRF)"
        )
    centres = np.stack([f.centre_3 for f in train])
    if geo.scene_scale(centres) <= 1e-9 * max(1.0, float(np.abs(centres).max())):
        raise SceneError(
            f"{scene.root}: every mapping camera sits at one point ({centres[0]}); the poses "
            "give no baseline, so the scene has no scale"
        )
    sizes = [working_size(f.width, f.height, long_side) for f in scene.frames]
    values, counts = np.unique(np.array(sizes), axis=0, return_counts=True)
    if len(values) > 1:
        common = tuple(int(v) for v in values[counts.argmax()])
        odd = [
            f"{f.image_path.name} ({f.width}x{f.height})"
            for f, s in zip(scene.frames, sizes)
            if s != common
        ]
        raise SceneError(
            f"{scene.root}: images of more than one aspect ratio; most come to "
            f"{common[0]}x{common[1]} at the working resolution, these do not: {listing(odd)}"
        )


def listing(names, n: int = 20) -> str:
    """The first n names, comma-separated, with ' ...' where more follow."""
    names = [str(x) for x in names]
    return ", ".join(names[:n]) + (" ..." if len(names) > n else "")


def is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def list_images(folder: Path, ignored: list[str], root: Path, keep=()) -> list[Path]:
    """The image files in `folder`, sorted; every other file (except the names in `keep`) is
    appended to `ignored` as a path relative to `root` and logged."""
    if not folder.is_dir():
        raise SceneError(f"{folder}: image folder does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file())
    other = [p for p in files if not is_image(p) and p.name not in keep]
    if other:
        log.warning(
            "%s: %d files are not images (suffixes OpenCV reads: %s) and are ignored: %s",
            folder,
            len(other),
            " ".join(sorted(IMAGE_SUFFIXES)),
            listing(p.name for p in other),
        )
        ignored += [str(p.relative_to(root)) for p in other]
    return [p for p in files if is_image(p)]


def exif_orientation(path: Path) -> int:
    """The EXIF orientation flag of an image file (1, the stored pixels as they are, where it
    has none)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1))
    except Exception:  # not a format PIL reads, or no EXIF block: nothing to apply
        return 1


def check_intrinsics(path, K_33: np.ndarray, width: int, height: int) -> None:
    """The principal point inside the image and a focal length whose field of view lies
    between 1 and 170 degrees (anything else is a unit or convention mix-up)."""
    fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
    if not (0 < cx < width and 0 < cy < height):
        raise SceneError(
            f"{path}: principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image"
        )
    for f, side, name in ((fx, width, "fx"), (fy, height, "fy")):
        fov = np.rad2deg(2 * np.arctan(side / (2 * f))) if f > 0 else 180.0
        if not 1.0 <= fov <= 170.0:
            raise SceneError(
                f"{path}: {name}={f:g} px gives a {fov:.2f} deg field of view over {side} px; "
                "expected 1-170 deg (is the focal length in pixels of this image?)"
            )


def _every_nth_split(n: int, query_every: int) -> list[str]:
    return ["test" if i % query_every == 0 else "train" for i in range(n)]


def _image_size(path: Path) -> tuple[int, int]:
    if not path.is_file():
        raise SceneError(f"{path}: image is missing")
    if path.stat().st_size == 0:
        raise SceneError(f"{path}: image file is empty (0 bytes)")
    img = _decode(path)
    return img.shape[1], img.shape[0]


def _decode(path: Path) -> np.ndarray:
    """The stored pixels of an image file as OpenCV decodes them, EXIF orientation ignored.
    A JPEG cut short (an interrupted copy) is refused first, by its markers: one whose last
    scan has no end-of-image marker after it. The file is read once, and its bytes decoded."""
    work.count(work.IMAGES_READ)
    data = path.read_bytes()
    # a scan's entropy-coded data stuffs each 0xFF byte (0xFF00): no marker occurs inside it
    if data[:2] == b"\xff\xd8" and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        raise SceneError(
            f"{path}: the JPEG is cut short (no end-of-image marker after its last scan); "
            "copy the file again"
        )
    flags = cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise SceneError(f"{path}: image cannot be decoded")
    return img


def read_source_rgb(path: Path) -> np.ndarray:
    """A source image as RGB uint8, by one rule: the stored pixels, EXIF orientation ignored
    (poses from SfM belong to the stored pixels; `exif_orientation` finds the flags ingest
    warns about); grayscale to three equal channels; 16-bit to 8-bit (v / 257, so 65535 is
    255); floating point (EXR, HDR) clipped to [0, 1]; an alpha channel composited over
    white."""
    img = _decode(Path(path))
    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:  # the common case
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.dtype == np.uint16:
        img = np.round(img / 257.0)
    elif img.dtype.kind == "f":
        img = np.clip(img, 0, 1) * 255.0
    elif img.dtype != np.uint8:
        raise SceneError(f"{path}: {img.dtype} pixels; expected 8- or 16-bit or floating point")
    img = img.astype(np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif img.shape[2] == 4:
        a = img[..., 3:] / 255.0
        img = img[..., :3] * a + 255.0 * (1 - a)
    elif img.shape[2] != 3:
        raise SceneError(f"{path}: {img.shape[2]} channels; expected 1, 3 or 4")
    return cv2.cvtColor(np.round(img).astype(np.uint8), cv2.COLOR_BGR2RGB)


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        M = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise SceneError(f"{path}: cannot parse numbers ({e})") from e
    if M.shape != shape:
        raise SceneError(
            f"{path}: has {M.shape[0]} rows x {M.shape[1]} columns, "
            f"expected {shape[0]} x {shape[1]}"
        )
    return M


# ----------------------------------------------------------------------------- ACE
def _frame_key(path: Path) -> str:
    """ACE names one frame's files alike up to the first dot (`frame-000000.color.png`,
    `frame-000000.pose.txt`, `frame-000000.calibration.txt`)."""
    return path.name.split(".", 1)[0]


def read_ace(d: Path) -> Scene:
    scene = Scene(d.name, d, "ace", metric=True)
    for split in ("train", "test"):
        sd = d / split
        if not sd.is_dir():
            continue
        images = {_frame_key(p): p for p in list_images(sd / "rgb", scene.ignored, d)}
        poses = {_frame_key(p): p for p in sorted((sd / "poses").glob("*.txt"))}
        calibs = {_frame_key(p): p for p in sorted((sd / "calibration").glob("*.txt"))}
        unpaired = sorted(
            f"{kind}/{files[k].name}"
            for kind, files in (("rgb", images), ("poses", poses), ("calibration", calibs))
            for k in files
            if not (k in images and k in poses and k in calibs)
        )
        if unpaired:
            raise SceneError(
                f"{sd}: files pair by name up to the first dot, one image, pose and "
                f"calibration each; these have no partner: {listing(unpaired)}"
            )
        for key in sorted(images):
            img, pose, cal = images[key], poses[key], calibs[key]
            T = _read_matrix(pose, (4, 4))
            w, h = _image_size(img)
            try:
                c = np.loadtxt(cal, ndmin=2)
            except ValueError as e:
                raise SceneError(f"{cal}: cannot parse numbers ({e})") from e
            if c.size == 1:
                K = geo.intrinsics_matrix(float(c.ravel()[0]), float(c.ravel()[0]), w / 2, h / 2)
            elif c.shape == (3, 3):
                K = c
            else:
                raise SceneError(
                    f"{cal}: calibration must be one focal length or a 3x3 K, got shape {c.shape}"
                )
            scene.frames.append(
                Frame(
                    f"{split}/{img.stem}",
                    "test" if split == "test" else "train",
                    img,
                    K,
                    T[:3, :3],
                    T[:3, 3],
                    w,
                    h,
                )
            )
    return scene


# ----------------------------------------------------------------------------- COLMAP
_COLMAP_MODELS = {
    # model name -> (fx, fy, cx, cy, distortion) from params
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], None),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], None),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], np.array([p[3], 0, 0, 0])),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], np.array([p[3], p[4], 0, 0])),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], np.array(p[4:8])),
    "FULL_OPENCV": lambda p: (p[0], p[1], p[2], p[3], np.array([*p[4:8], p[8]])),
}


def read_colmap(d: Path, query_every: int) -> Scene:
    import pycolmap

    model_dir = d / "sparse" / "0" if (d / "sparse" / "0").is_dir() else d / "sparse"
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises its own error types
        raise SceneError(f"{model_dir}: cannot read COLMAP model ({e})") from e
    scene = Scene(d.name, d, "colmap")
    images = sorted(rec.images.values(), key=lambda im: im.name)
    splits = _every_nth_split(len(images), query_every)
    for im, split in zip(images, splits):
        cam = rec.cameras[im.camera_id]
        name = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        if name not in _COLMAP_MODELS:
            raise SceneError(
                f"{model_dir}: camera {im.camera_id} has model {name}; supported: "
                f"{sorted(_COLMAP_MODELS)}"
            )
        fx, fy, cx, cy, dist = _COLMAP_MODELS[name](list(cam.params))
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        R_cw = np.asarray(cfw.rotation.matrix())
        t_cw = np.asarray(cfw.translation)
        R, c = geo.invert_rt(R_cw, t_cw)
        path = d / "images" / im.name
        scene.frames.append(
            Frame(
                Path(im.name).stem,
                split,
                path,
                geo.intrinsics_matrix(fx, fy, cx, cy),
                R,
                c,
                int(cam.width),
                int(cam.height),
                dist,
            )
        )
    return scene


# ----------------------------------------------------------------------------- transforms.json
def read_transforms(d: Path, query_every: int) -> Scene:
    path = d / "transforms.json"
    try:
        meta = json.loads(path.read_text())
        frames = meta["frames"]
    except (json.JSONDecodeError, KeyError) as e:
        raise SceneError(f"{path}: malformed transforms.json ({e})") from e
    scene = Scene(d.name, d, "transforms")
    if not isinstance(frames, list):
        raise SceneError(f"{path}: 'frames' must be a list of frames")
    for i, fr in enumerate(frames):
        missing = [k for k in ("file_path", "transform_matrix") if k not in fr]
        if missing:
            raise SceneError(f"{path}: frame {i} has no {' or '.join(missing)}")
    frames = sorted(frames, key=lambda f: f["file_path"])
    splits = _every_nth_split(len(frames), query_every)
    for i, (fr, split) in enumerate(zip(frames, splits)):
        get = lambda k, fr=fr: fr.get(k, meta.get(k))  # noqa: E731 - per-frame over shared
        img = d / fr["file_path"]
        if not img.suffix and img.parent.is_dir():
            img = next((p for p in sorted(img.parent.glob(img.name + ".*")) if is_image(p)), img)
        try:
            w, h = int(get("w")), int(get("h"))
            fx = float(get("fl_x"))
            fy = float(get("fl_y") or fx)
            cx, cy = float(get("cx")), float(get("cy"))
        except (TypeError, ValueError) as e:
            raise SceneError(
                f"{path}: frame {i} ({fr['file_path']}) lacks intrinsics (w, h, fl_x, cx, cy): {e}"
            ) from e
        dist = np.array([float(get(k) or 0.0) for k in ("k1", "k2", "p1", "p2")])
        try:
            T = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise SceneError(f"{path}: frame {i} transform_matrix is not numeric ({e})") from e
        if T.shape != (4, 4):
            raise SceneError(
                f"{path}: frame {i} transform_matrix has shape {T.shape}, expected 4 x 4"
            )
        R = T[:3, :3] @ OPENGL_FROM_OPENCV  # OpenGL camera axes -> OpenCV
        scene.frames.append(
            Frame(
                img.stem,
                split,
                img,
                geo.intrinsics_matrix(fx, fy, cx, cy),
                R,
                T[:3, 3],
                w,
                h,
                dist if np.any(dist) else None,
            )
        )
    return scene


# ----------------------------------------------------------------------------- LLFF
def read_llff(d: Path, query_every: int) -> Scene:
    path = d / "poses_bounds.npy"
    arr = np.load(path)
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise SceneError(f"{path}: shape {arr.shape}, expected (N, 17)")
    scene = Scene(d.name, d, "llff")
    images = list_images(d / "images", scene.ignored, d)
    if len(images) != len(arr):
        raise SceneError(f"{path}: {len(arr)} poses but {len(images)} images in {d / 'images'}")
    for img, row, split in zip(images, arr, _every_nth_split(len(arr), query_every)):
        M = row[:15].reshape(3, 5)
        _, w, f = M[:, 4]  # (height, width, focal) at full resolution
        # LLFF columns are (down, right, back); OpenCV is (right, down, forward).
        R = np.stack([M[:, 1], M[:, 0], -M[:, 2]], axis=1)
        wi, hi = _image_size(img)
        s = wi / w  # poses_bounds holds the full-resolution size; images may be downscaled
        K = geo.intrinsics_matrix(f * s, f * s, wi / 2, hi / 2)
        scene.frames.append(Frame(img.stem, split, img, K, R, M[:, 3], wi, hi))
    return scene


# ----------------------------------------------------------------------------- Middlebury
def read_middlebury(d: Path, query_every: int) -> Scene:
    path = sorted(d.glob("*_par.txt"))[0]
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        n = int(lines[0][0])
    except (IndexError, ValueError) as e:
        raise SceneError(f"{path}: first line must be the image count") from e
    rows = lines[1:]
    if len(rows) != n:
        raise SceneError(f"{path}: header says {n} images but {len(rows)} lines follow")
    scene = Scene(d.name, d, "middlebury", metric=True)
    rows = sorted(rows, key=lambda r: r[0])
    for i, (r, split) in enumerate(zip(rows, _every_nth_split(n, query_every))):
        if len(r) != 22:
            raise SceneError(f"{path}: line {i + 2} has {len(r)} fields, expected 22")
        try:
            vals = np.array(r[1:], dtype=np.float64)
        except ValueError as e:
            raise SceneError(f"{path}: line {i + 2} ({r[0]}): a field is not a number ({e})") from e
        K, R_cw, t_cw = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:]
        R, c = geo.invert_rt(R_cw, t_cw)
        img = d / r[0]
        w, h = _image_size(img)
        scene.frames.append(Frame(img.stem, split, img, K, R, c, w, h))
    return scene


# ----------------------------------------------------------------------------- ingest
def working_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    s = long_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def pinhole_K(frame: Frame) -> np.ndarray:
    """The intrinsics of a frame's image as `load_image` gives it: the frame's own for a
    pinhole camera; for a distorted one, those of its undistorted image, chosen so that every
    pixel of it shows the photograph (OpenCV's optimal new camera matrix at alpha 0, the
    same size). Undistorted at the same K, a border of pixels would map outside the
    photograph and show black, which the NeRF would fit and the held-out figures count as
    the scene."""
    if frame.distortion is None:
        return frame.K_33
    dist = np.asarray(frame.distortion, dtype=np.float64)
    size = (frame.width, frame.height)
    return cv2.getOptimalNewCameraMatrix(frame.K_33, dist, size, 0, size)[0]


def load_image(frame: Frame) -> np.ndarray:
    """RGB uint8 image of a frame (`read_source_rgb`), undistorted to `pinhole_K` when it
    has distortion."""
    rgb = read_source_rgb(frame.image_path)
    if rgb.shape[1] != frame.width or rgb.shape[0] != frame.height:
        raise SceneError(
            f"{frame.image_path}: image is {rgb.shape[1]}x{rgb.shape[0]}, but the "
            f"calibration says {frame.width}x{frame.height}"
        )
    if frame.rotated_180:
        rgb = np.ascontiguousarray(rgb[::-1, ::-1])
    if frame.distortion is not None:
        dist = np.asarray(frame.distortion, dtype=np.float64)
        size = (frame.width, frame.height)
        maps = cv2.initUndistortRectifyMap(
            frame.K_33, dist, None, pinhole_K(frame), size, cv2.CV_32FC1
        )
        # alpha 0 leaves at most a fraction of a pixel of the border sampled from outside
        # the photograph: its edge pixels stand in there
        rgb = cv2.remap(rgb, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return rgb


def working_image(f: Frame, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    """A frame's undistorted RGB at the working resolution and its intrinsics there."""
    rgb = load_image(f)
    w, h = working_size(f.width, f.height, long_side)
    K = pinhole_K(f).astype(np.float64).copy()
    K[0] *= w / f.width  # pixel centres at +0.5: scaling maps edge to edge, so cx' = cx * s
    K[1] *= h / f.height
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA), K


def fix_orientation(scene: Scene, config: audit.AuditConfig) -> dict:
    """Audit every frame's image against its pose and mark those stored turned by 180 degrees
    (`Frame.rotated_180`), so that everything read from them is the right way up. Returns
    what the manifest records: the frames turned and the count no pair could verify."""
    views = [working_image(f, min(config.long_side, max(f.width, f.height))) for f in scene.frames]
    res = audit.audit_orientation(
        [im for im, _ in views],
        np.stack([K for _, K in views]),
        np.stack([f.R_world_from_cam_33 for f in scene.frames]),
        np.stack([f.centre_3 for f in scene.frames]),
        config,
    )
    turned = [f.frame_id for f, r in zip(scene.frames, res.rotate_180_N) if r]
    for f, r in zip(scene.frames, res.rotate_180_N):
        f.rotated_180 = bool(r)
    if turned:
        log.warning(
            "%s: %d images agree with their poses only turned by 180 degrees; ingest turns "
            "them back: %s",
            scene.name,
            len(turned),
            ", ".join(turned),
        )
    unverified = [f.frame_id for f, v in zip(scene.frames, res.verified_N) if not v]
    if unverified:
        log.warning(
            "%s: the orientation audit could verify %d images against no neighbour (too few "
            "matches); their orientation is taken as stored: %s",
            scene.name,
            len(unverified),
            listing(unverified),
        )
    return {
        "rotated_180": turned,
        "orientation_unverified": int((~res.verified_N).sum()),
        "orientation_pairs": res.pairs,
    }


def exif_rotated(frames: list[Frame]) -> list[str]:
    """Frames whose files carry an EXIF orientation other than 1, which ingest ignores
    (`read_source_rgb`); logged, since a photo app would show them turned."""
    flagged = [f for f in frames if exif_orientation(f.image_path) != 1]
    if flagged:
        log.warning(
            "%d images carry an EXIF orientation flag, which NaCR ignores: poses belong to "
            "the stored pixels (rotate the files themselves if the poses were made from the "
            "turned images): %s",
            len(flagged),
            listing(f.image_path for f in flagged),
        )
    return [f.frame_id for f in flagged]


def ingest(scene: Scene, out_dir: Path, config: IngestConfig) -> dict:
    """Write resized, undistorted images and the frames table columns (returned)."""
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True)
    cols: dict[str, list] = {
        k: []
        for k in (
            "frame_id",
            "split",
            "image_path",
            "nerf_image_path",
            "width",
            "height",
            "fx",
            "fy",
            "cx",
            "cy",
            "qw",
            "qx",
            "qy",
            "qz",
            "tx",
            "ty",
            "tz",
            "appearance_id",
            "appearance_code",
        )
    }
    train_index = 0
    for i, f in enumerate(scene.frames):
        _write_image(f, i, img_dir, config, cols)
        q = geo.quat_from_rotation(f.R_world_from_cam_33)
        cols["split"].append(f.split)
        for k, v in zip(("qw", "qx", "qy", "qz"), q):
            cols[k].append(float(v))
        for k, v in zip(("tx", "ty", "tz"), f.centre_3):
            cols[k].append(float(v))
        cols["appearance_id"].append(train_index if f.split == "train" else None)
        cols["appearance_code"].append(None)
        train_index += f.split == "train"
        if (i + 1) % 20 == 0 or i + 1 == len(scene.frames):
            log.info("ingest %s: %d/%d images", scene.name, i + 1, len(scene.frames))
    return cols


def _write_image(f: Frame, i: int, img_dir: Path, config: IngestConfig, cols: dict) -> None:
    """Frame i's working image as images/<i>.png (and its NeRF-resolution copy as
    nerf_images/<i>.png, see `IngestConfig.nerf_long_side`) and its id, paths, size and
    intrinsics."""
    small, K = working_image(f, config.long_side)
    name = f"{i:05d}.png"
    cv2.imwrite(str(img_dir / name), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    nerf_path = None
    side = min(config.nerf_long_side, max(f.width, f.height))
    if side > max(small.shape[:2]):
        (img_dir.parent / "nerf_images").mkdir(exist_ok=True)
        nerf_path = f"nerf_images/{name}"
        big = working_image(f, side)[0]
        cv2.imwrite(str(img_dir.parent / nerf_path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    for k, v in (
        ("frame_id", f.frame_id),
        ("image_path", f"images/{name}"),
        ("nerf_image_path", nerf_path),
        ("width", small.shape[1]),
        ("height", small.shape[0]),
        ("fx", K[0, 0]),
        ("fy", K[1, 1]),
        ("cx", K[0, 2]),
        ("cy", K[1, 2]),
    ):
        cols[k].append(v)


# ----------------------------------------------------------------------------- query folders
QUERY_INTRINSICS = "intrinsics.txt"


def read_query_folder(d: Path) -> list[Frame]:
    """New query images: every image in folder `d`, with its camera from d/intrinsics.txt.

    One line per image, `name fx fy cx cy [k1 k2 p1 p2]` in that image's pixels (OpenCV
    distortion optional), or `*` in place of the name for every image not named; `#` starts a
    comment. Their poses are unknown (NaN): they are what localization is for."""
    d = Path(d)
    if not d.is_dir():
        raise SceneError(f"{d}: query folder does not exist")
    spec = d / QUERY_INTRINSICS
    if not spec.is_file():
        raise SceneError(f"{spec}: missing; it gives each query image's intrinsics")
    cams: dict[str, np.ndarray] = {}
    for n, line in enumerate(spec.read_text().splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        try:
            vals = np.array([float(v) for v in parts[1:]])
        except ValueError:
            vals = np.zeros(0)
        if len(vals) not in (4, 8) or not np.all(np.isfinite(vals)) or min(vals[:2]) <= 0:
            raise SceneError(
                f"{spec} line {n}: expected 'name fx fy cx cy [k1 k2 p1 p2]' with finite "
                f"values and positive focal lengths, got {line.strip()!r}"
            )
        if parts[0] in cams:
            raise SceneError(f"{spec} line {n}: {parts[0]} is given twice")
        cams[parts[0]] = vals
    images = list_images(d, [], d, keep=(QUERY_INTRINSICS,))
    if not images:
        raise SceneError(f"{d}: no query images (suffixes: {' '.join(sorted(IMAGE_SUFFIXES))})")
    unknown = sorted(set(cams) - {p.name for p in images} - {"*"})
    if unknown:
        raise SceneError(f"{spec}: intrinsics for images that are not in {d}: {unknown}")
    frames = []
    for p in images:
        vals = cams.get(p.name, cams.get("*"))
        if vals is None:
            raise SceneError(f"{p}: no intrinsics for this image in {spec} (and no '*' line)")
        w, h = _image_size(p)
        K = geo.intrinsics_matrix(*vals[:4])
        check_intrinsics(f"{p} (intrinsics from {spec})", K, w, h)
        dist = vals[4:] if len(vals) == 8 and np.any(vals[4:]) else None
        nan = np.full(3, np.nan)
        frames.append(Frame(p.stem, "query", p, K, np.full((3, 3), np.nan), nan, w, h, dist))
    return frames


def ingest_queries(frames: list[Frame], out_dir: Path, config: IngestConfig) -> dict:
    """Write the query images at the working (and NeRF) resolution and the queries table
    columns."""
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True)
    cols: dict[str, list] = {
        k: [] for k in ("frame_id", "image_path", "nerf_image_path", "width", "height")
    }
    cols.update({k: [] for k in ("fx", "fy", "cx", "cy")})
    for i, f in enumerate(frames):
        _write_image(f, i, img_dir, config, cols)
    return cols


# ----------------------------------------------------------------------------- frames table
@dataclass
class FrameSet:
    """An ingested (or rendered) frames table with its images, as arrays."""

    root: Path
    frame_ids: list[str]
    splits: np.ndarray
    image_paths: list[Path]
    K_N33: np.ndarray
    R_N33: np.ndarray
    centres_N3: np.ndarray
    sizes_N2: np.ndarray
    appearance_ids: np.ndarray
    nerf_image_paths: list[Path | None]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def select(self, split: str) -> list[int]:
        return [i for i, s in enumerate(self.splits) if s == split]

    def image(self, i: int) -> np.ndarray:
        return _read_rgb(self.image_paths[i])

    def nerf_view(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i at the NeRF resolution and its intrinsics there (the working image and K
        where ingest wrote no second copy). Resizing maps image edge to edge, so K scales by
        the size ratio exactly."""
        if self.nerf_image_paths[i] is None:
            return self.image(i), self.K_N33[i]
        rgb = _read_rgb(self.nerf_image_paths[i])
        (w, h), (h2, w2) = self.sizes_N2[i], rgb.shape[:2]
        return rgb, np.diag([w2 / w, h2 / h, 1.0]) @ self.K_N33[i]


def _read_rgb(path: Path) -> np.ndarray:
    work.count(work.IMAGES_READ)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SceneError(f"{path}: image cannot be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def frame_set(table, root: Path) -> FrameSet:
    """FrameSet from a validated frames table whose image paths are relative to `root`; a
    queries table (no poses) gives NaN poses and the split "query"."""
    col = lambda n: table.column(n).to_numpy(zero_copy_only=False)  # noqa: E731
    n = table.num_rows
    fx, fy, cx, cy = (col(k) for k in ("fx", "fy", "cx", "cy"))
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1
    if "qw" in table.column_names:
        R = geo.rotation_from_quat(np.stack([col(k) for k in ("qw", "qx", "qy", "qz")], 1))
        c = np.stack([col(k) for k in ("tx", "ty", "tz")], 1)
        splits = col("split")
        app = [-1 if a is None else a for a in table.column("appearance_id").to_pylist()]
    else:
        R, c = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
        splits, app = np.array(["query"] * n, dtype=object), [-1] * n
    nerf_paths = table.column("nerf_image_path").to_pylist()
    return FrameSet(
        Path(root),
        table.column("frame_id").to_pylist(),
        splits,
        [Path(root) / p for p in table.column("image_path").to_pylist()],
        K,
        R,
        c,
        np.stack([col("width"), col("height")], 1),
        np.array(app),
        [None if p is None else Path(root) / p for p in nerf_paths],
    )


def frames_columns(
    frame_ids,
    splits,
    image_paths,
    K_N33,
    R_N33,
    centres_N3,
    sizes_N2,
    appearance_ids=None,
    appearance_codes=None,
) -> dict:
    """Columns of a frames table from arrays (inverse of frame_set)."""
    n = len(frame_ids)
    q = geo.quat_from_rotation(np.asarray(R_N33)).reshape(n, 4)
    c = np.asarray(centres_N3).reshape(n, 3)
    K = np.asarray(K_N33).reshape(n, 3, 3)
    return {
        "frame_id": list(frame_ids),
        "split": list(splits),
        "image_path": list(image_paths),
        "nerf_image_path": [None] * n,
        "width": [int(s[0]) for s in sizes_N2],
        "height": [int(s[1]) for s in sizes_N2],
        "fx": K[:, 0, 0],
        "fy": K[:, 1, 1],
        "cx": K[:, 0, 2],
        "cy": K[:, 1, 2],
        "qw": q[:, 0],
        "qx": q[:, 1],
        "qy": q[:, 2],
        "qz": q[:, 3],
        "tx": c[:, 0],
        "ty": c[:, 1],
        "tz": c[:, 2],
        "appearance_id": list(appearance_ids) if appearance_ids is not None else [None] * n,
        "appearance_code": (
            [None if a is None else list(map(float, a)) for a in appearance_codes]
            if appearance_codes is not None
            else [None] * n
        ),
    }
