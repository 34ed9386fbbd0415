"""The one scene model: pinhole cameras (world-to-camera pose, intrinsics, image size, image
path), sparse points with colours and tracks, and a bounded lazy image cache. Cameras with lens
distortion are undistorted to pinhole here (images and intrinsics), never silently treated as
pinhole."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from core.errors import InputError


class SceneError(InputError):
    """Unusable scene input; the message names the file and the problem."""


# COLMAP model -> (OpenCV distortion coefficients from params, fx, fy, cx, cy)
def _colmap_to_opencv(model: str, p: np.ndarray):
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2], None
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3], None
    if model == "SIMPLE_RADIAL":
        return p[0], p[0], p[1], p[2], np.array([p[3], 0, 0, 0], float)
    if model == "RADIAL":
        return p[0], p[0], p[1], p[2], np.array([p[3], p[4], 0, 0], float)
    if model == "OPENCV":
        return p[0], p[1], p[2], p[3], np.array(p[4:8], float)
    if model == "FULL_OPENCV":
        return p[0], p[1], p[2], p[3], np.array(p[4:12], float)
    raise SceneError(
        f"camera model {model} is not supported (fisheye/FOV models need a different undistortion); "
        "undistort the images with COLMAP's image_undistorter and point scene.colmap at its output"
    )


@dataclass
class Undistortion:
    """OpenCV remap from the distorted input image to the pinhole image."""

    K_in: np.ndarray
    dist: np.ndarray
    K_out: np.ndarray
    size: tuple[int, int]  # (w, h) of the output, before downscale
    _maps: dict = field(default_factory=dict, repr=False)

    def maps(self, reduce: int = 1):
        """Remap tables for a source decoded at 1/`reduce` of its size (JPEG's reduced decoding),
        to the pinhole image at the same reduced size: tables of 1/reduce^2 the full ones."""
        import cv2

        if reduce not in self._maps:
            w, h = self.size
            size = (-(-w // reduce), -(-h // reduce))
            sx, sy = size[0] / w, size[1] / h
            S = np.diag([sx, sy, 1.0])
            self._maps[reduce] = cv2.initUndistortRectifyMap(
                S @ self.K_in, self.dist, None, S @ self.K_out, size, cv2.CV_32FC1
            )
        return self._maps[reduce]

    def points(self, xy: np.ndarray) -> np.ndarray:
        import cv2

        if len(xy) == 0:
            return xy.reshape(0, 2)
        out = cv2.undistortPoints(xy.reshape(-1, 1, 2).astype(np.float64), self.K_in, self.dist, P=self.K_out)
        return out.reshape(-1, 2)


@dataclass
class Camera:
    """A pinhole camera. `R`, `t` map world to camera (x right, y down, z forward, as COLMAP)."""

    name: str
    K: np.ndarray  # 3x3
    R: np.ndarray  # 3x3
    t: np.ndarray  # 3
    width: int
    height: int
    image_path: Path
    undistort: Optional[Undistortion] = None
    downscale: int = 1
    source_size: Optional[tuple[int, int]] = None  # (w, h) of the stored photo, as COLMAP says
    mask_path: Optional[Path] = None  # pixels to leave out (0 = masked), if any

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def viewmat(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m

    @property
    def forward(self) -> np.ndarray:
        return self.R[2]

    def project(self, X: np.ndarray):
        """World points [N,3] -> pixel coords [N,2] and camera depth [N]."""
        Xc = X @ self.R.T + self.t
        z = Xc[:, 2]
        uv = (Xc @ self.K.T)[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
        return uv, z


@dataclass
class Scene:
    cameras: list[Camera]  # sorted by image name
    points: np.ndarray  # [P,3] float64, world frame
    colors: np.ndarray  # [P,3] uint8
    track_offsets: np.ndarray  # [P+1] CSR offsets into track_cams / track_xy
    track_cams: np.ndarray  # camera indices (into `cameras`)
    track_xy: np.ndarray  # [T,2] observations in the pinhole (undistorted, downscaled) images
    camera_models: list[str]
    cache: "ImageCache" = field(repr=False, default=None)
    use_exposure: bool = True  # scene.exposure: photos' EXIF exposures (`gain`)

    def camera_index(self, name: str) -> int:
        return self._name_to_idx()[name]

    def _name_to_idx(self) -> dict:
        if not hasattr(self, "_n2i"):
            self._n2i = {c.name: i for i, c in enumerate(self.cameras)}
        return self._n2i

    def image_u8(self, i: int) -> np.ndarray:
        """RGB uint8 [H,W,3] of camera i (undistorted, downscaled), via the cache. Training moves
        this to its device and converts it there (`worker.device.image_to`)."""
        return self.cache.get(self.cameras[i])

    def mask_u8(self, i: int) -> Optional[np.ndarray]:
        """uint8 [H,W] of camera i, 1 where its pixels count (losses, TSDF), 0 where masked out;
        None when the camera has no mask (every pixel counts)."""
        c = self.cameras[i]
        return None if c.mask_path is None else self.cache.get(c, mask=True)

    def image(self, i: int) -> np.ndarray:
        """RGB float32 [H,W,3] in [0,1] of camera i: a new array (the cache keeps uint8)."""
        return self.image_u8(i).astype(np.float32) / 255.0

    def gain(self, i: int) -> float:
        """Camera i's photo exposure over the survey's median (`core.exposure`): what a render of
        its view is multiplied by to be compared with its photo; 1 without EXIF exposures or with
        `scene.exposure: ignore`. Read once, on first use, for every camera (0.3 ms a photo)."""
        if not hasattr(self, "_gains"):
            from .exposure import relative_exposures

            self._gains = (
                relative_exposures([c.image_path for c in self.cameras])
                if self.use_exposure
                else np.ones(len(self.cameras))
            )
        return float(self._gains[i])

    def training_indices(self, sc) -> list[int]:
        """The images trained on: every registered image that `held_out(sc)` leaves in."""
        test = set(self.held_out(sc))
        return [i for i in range(len(self.cameras)) if i not in test]

    def held_out(self, sc) -> list[int]:
        """The held-out images of the config's scene section `sc` (a `core.config.SceneCfg`):
        `test_images` by name where given, else every `test_every`-th (`test_indices`). A name the
        model lacks, or a list that leaves nothing to train on, is an input error naming the key."""
        if sc.test_images is None:
            return self.test_indices(sc.test_every)
        idx = self._name_to_idx()
        missing = [n for n in sc.test_images if n not in idx]
        if missing:
            near = sorted(idx)[:3]
            raise SceneError(
                f"scene.test_images: {', '.join(map(repr, missing))} not in the COLMAP model "
                f"({len(idx)} registered images, names such as {', '.join(near)})"
            )
        if len(sc.test_images) >= len(self.cameras):
            raise SceneError("scene.test_images holds out every image and leaves nothing to train on")
        return sorted(idx[n] for n in sc.test_images)

    def test_indices(self, every: int) -> list[int]:
        """Held-out images: index % every == 0 in name order, the 3DGS / Mip-NeRF 360 convention
        that published numbers use (the first image is always a test view)."""
        if every <= 0:
            return []
        return [i for i in range(len(self.cameras)) if i % every == 0]

    def bbox(self):
        allp = (
            np.concatenate([self.points, np.stack([c.center for c in self.cameras])])
            if len(self.points)
            else np.stack([c.center for c in self.cameras])
        )
        return allp.min(0), allp.max(0)

    def summary(self) -> dict:
        lo, hi = (self.points.min(0), self.points.max(0)) if len(self.points) else (np.zeros(3), np.zeros(3))
        return {
            "images": self._num_images,
            "registered_images": len(self.cameras),
            "points": int(len(self.points)),
            "bbox": {"min": [float(x) for x in lo], "max": [float(x) for x in hi]},
            "camera_models": sorted(set(self.camera_models)),
            "exposure": self.exposure_summary(),
        }

    def exposure_summary(self) -> str:
        """One line on the photos' EXIF exposures (what `gain` multiplies renders by)."""
        if not self.use_exposure:
            return "not used (scene.exposure: ignore)"
        g = np.array([self.gain(i) for i in range(len(self.cameras))])
        if np.all(g == 1.0):
            return "none recorded (EXIF): renders are not adjusted per photo"
        return f"EXIF, {g.min():.2f}-{g.max():.2f}x the median"


def background_colour(setting, scene: "Scene", indices, max_photos: int = 32, response=None) -> Optional[np.ndarray]:
    """RGB float32 [3] that renders show where nothing covers a pixel (`scene.background`), or
    None for black. 'photos' (and 'ground', whose backdrop shows it where a ray misses the ground):
    the mean colour of the photos `indices` (masked pixels left out),
    over at most `max_photos` of them evenly spaced: where no photo taught the model anything
    (the ground past a survey's edge, sky), the photos' average is the constant that errs least,
    and 32 photos pin it to well under 1 % whatever the survey's size. At the survey's exposure
    (through the camera's `response`, `core.exposure.at_median`): renders move it to their
    photo's, with the model."""
    from .exposure import at_median

    if setting == "black":
        return None
    if setting not in ("photos", "ground"):
        return np.asarray(setting, dtype=np.float32)
    indices = list(indices)
    if not indices:
        return None
    pick = [
        indices[k]
        for k in np.unique(np.linspace(0, len(indices) - 1, min(max_photos, len(indices))).round().astype(int))
    ]
    sums, count = np.zeros(3), 0
    for i in pick:
        img, m = scene.image_u8(i), scene.mask_u8(i)
        px = img.reshape(-1, 3) if m is None else img[m > 0]
        g = scene.gain(i)
        sums += (
            px.sum(0, dtype=np.float64) / g
            if response is None
            # at the survey's exposure
            else 255.0 * at_median(px / 255.0, g, response).sum(0)
        )
        count += len(px)
    return (sums / max(count, 1) / 255.0).astype(np.float32) if count else None


class ImageCache:
    """Decoded uint8 images, least recently used evicted beyond a byte budget (the arrays' own
    bytes, 1 per channel). Thread-safe. Counts hits and misses for benchmarks."""

    def __init__(self, budget_mb: int = 512):
        self.budget = budget_mb * 2**20
        self._d: "OrderedDict[str, np.ndarray]" = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._d)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, cam: Camera, mask: bool = False) -> np.ndarray:
        """The camera's decoded image (or, with `mask`, its mask)."""
        key = ("mask:" + str(cam.mask_path)) if mask else str(cam.image_path)
        with self._lock:
            if key in self._d:
                self.hits += 1
                self._d.move_to_end(key)
                return self._d[key]
            self.misses += 1
        img = load_mask(cam) if mask else load_image(cam)
        if img.nbytes > self.budget:  # larger than the whole budget: used, not kept
            return img
        with self._lock:
            if key not in self._d:
                self._d[key] = img
                self._bytes += img.nbytes
            while self._bytes > self.budget:
                _, old = self._d.popitem(last=False)
                self._bytes -= old.nbytes
        return img


def incomplete_image(path: Path, data: bytes) -> Optional[str]:
    """Why a JPEG or PNG file is cut short, or None. OpenCV decodes a truncated JPEG with the
    missing rows grey and only a warning, so the data's end is checked: a JPEG's end marker after
    its last scan, a PNG's IEND chunk at its end."""
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        if not data.startswith(b"\xff\xd8"):
            return "not a JPEG (no start marker)"
        sos = data.rfind(b"\xff\xda")  # the main image's last scan (an EXIF thumbnail comes before it)
        if sos < 0 or data.find(b"\xff\xd9", sos) < 0:
            return "truncated JPEG (its data ends before the end marker)"
    elif suffix == ".png" and b"IEND" not in data[-12:]:
        return "truncated PNG (no IEND chunk at its end)"
    return None


def check_image(cam: Camera) -> None:
    """Raise SceneError unless the photo is complete and decodes at the size the model says. A
    JPEG is decoded at 1/8 (its whole entropy-coded stream is still read, so corruption shows the
    same way, in a fraction of the time); other formats as `load_image` reads them. Its mask, if
    it has one, must be readable and the photo's size."""
    import cv2

    if cam.mask_path is not None:
        load_mask(cam)
    if cam.image_path.suffix.lower() in (".jpg", ".jpeg"):
        try:
            data = cam.image_path.read_bytes()
        except OSError as e:
            raise SceneError(f"{cam.image_path}: cannot read the image ({e.strerror})") from None
        why = incomplete_image(cam.image_path, data)
        if why:
            raise SceneError(f"{cam.image_path}: {why}")
        w0, h0 = cam.source_size or (cam.width * cam.downscale, cam.height * cam.downscale)
        flags = cv2.IMREAD_REDUCED_COLOR_8 | cv2.IMREAD_IGNORE_ORIENTATION
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if raw is not None and (raw.shape[1], raw.shape[0]) == (-(-w0 // 8), -(-h0 // 8)):
            return
    load_image(cam)  # reads, checks and decodes it whole (and says what is wrong)


def load_image(cam: Camera) -> np.ndarray:
    """RGB uint8 [H,W,3]: undistorted, downscaled. Pixels are read as stored, EXIF orientation
    ignored, as COLMAP and every SfM tool read them."""
    import cv2

    w0, h0 = cam.source_size or (cam.width * cam.downscale, cam.height * cam.downscale)
    # JPEG decodes at 1/2, 1/4 or 1/8 of its size for a fraction of the time and memory: used
    # when the output is at least that much smaller
    # (with undistortion, at twice the output size: the remap then interpolates finer than it shows)
    margin = 2 if cam.undistort is not None else 1
    reduce = (
        next((r for r in (8, 4, 2) if w0 / cam.width >= r * margin and h0 / cam.height >= r * margin), 1)
        if cam.image_path.suffix.lower() in (".jpg", ".jpeg")
        else 1
    )
    try:  # read once: checked for completeness, then decoded from memory
        raw_bytes = cam.image_path.read_bytes()
    except OSError:
        raise SceneError(f"{cam.image_path}: image missing or unreadable") from None
    why = incomplete_image(cam.image_path, raw_bytes)
    if why:
        raise SceneError(f"{cam.image_path}: {why}")
    data = np.frombuffer(raw_bytes, np.uint8)
    raw = None
    if reduce > 1:
        flag = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
        raw = cv2.imdecode(data, flag | cv2.IMREAD_IGNORE_ORIENTATION)
        if raw is not None and (raw.shape[1], raw.shape[0]) != (-(-w0 // reduce), -(-h0 // reduce)):
            raw, reduce = None, 1  # not the size the model says: decode fully for the message
    if raw is None:
        reduce = 1
        raw = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if raw is None:
        raise SceneError(f"{cam.image_path}: image missing or unreadable")
    if reduce == 1 and (raw.shape[1] != w0 or raw.shape[0] != h0):
        hint = (
            " (rotated: is an EXIF orientation applied by another tool?)"
            if (raw.shape[1], raw.shape[0]) == (h0, w0)
            else ""
        )
        raise SceneError(
            f"{cam.image_path}: image is {raw.shape[1]}x{raw.shape[0]}, the COLMAP camera says {w0}x{h0}{hint}"
        )
    if cam.undistort is not None:
        m1, m2 = cam.undistort.maps(reduce)
        raw = cv2.remap(raw, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if raw.shape[1] != cam.width or raw.shape[0] != cam.height:
        raw = cv2.resize(raw, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(raw[:, :, ::-1])


def find_mask(masks: Path, name: str) -> Optional[Path]:
    """The mask of image `name` in a mask folder: COLMAP's layout (`<name>.png`, e.g.
    DJI_0018.JPG.png) or nerfstudio's (`<name without extension>.png`), same subfolders."""
    for p in (masks / f"{name}.png", masks / Path(name).with_suffix(".png")):
        if p.is_file():
            return p
    return None


def load_mask(cam: Camera) -> np.ndarray:
    """uint8 [H,W]: 1 where the pixel counts. The mask is a grey or colour image at the photo's
    stored size (COLMAP's rule: black = leave out); it goes through the same undistortion and
    downscale as the photo (nearest for the lens, then a training pixel counts when most of it
    does)."""
    import cv2

    w0, h0 = cam.source_size or (cam.width * cam.downscale, cam.height * cam.downscale)
    raw = cv2.imread(str(cam.mask_path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if raw is None:
        raise SceneError(f"{cam.mask_path}: mask unreadable")
    if (raw.shape[1], raw.shape[0]) != (w0, h0):
        raise SceneError(f"{cam.mask_path}: mask is {raw.shape[1]}x{raw.shape[0]}, its photo {cam.name} is {w0}x{h0}")
    m = np.where(raw > 0, 255, 0).astype(np.uint8)
    if cam.undistort is not None:
        m1, m2 = cam.undistort.maps(1)
        m = cv2.remap(m, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if m.shape[1] != cam.width or m.shape[0] != cam.height:
        m = cv2.resize(m, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return (m >= 128).astype(np.uint8)


def _read_model(folder: Path):
    """(cameras, images, points) of a COLMAP model as flat arrays (`core.colmap_bin`). A text
    model is converted by pycolmap into a temporary binary one first."""
    from .colmap_bin import ColmapFormatError, read_cameras, read_images, read_points3D

    if not folder.is_dir():
        raise SceneError(f"{folder}: COLMAP model folder not found")
    has_bin = all((folder / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))
    has_txt = all((folder / f"{n}.txt").is_file() for n in ("cameras", "images", "points3D"))
    if not (has_bin or has_txt):
        raise SceneError(f"{folder}: no COLMAP model here (need cameras, images and points3D as .bin or .txt)")
    kind = "bin" if has_bin else "txt"
    try:
        if has_bin:
            return (
                read_cameras(folder / "cameras.bin"),
                read_images(folder / "images.bin"),
                read_points3D(folder / "points3D.bin"),
            )
        import tempfile

        import pycolmap

        rec = pycolmap.Reconstruction(str(folder))
        with tempfile.TemporaryDirectory() as tmp:
            rec.write_binary(tmp)
            t = Path(tmp)
            return read_cameras(t / "cameras.bin"), read_images(t / "images.bin"), read_points3D(t / "points3D.bin")
    except SceneError:
        raise
    except ColmapFormatError as e:  # names the file and the record
        raise SceneError(f"{folder}: cannot read the COLMAP model: {e}") from None
    except Exception as e:  # pycolmap's RuntimeError on a broken text model
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise SceneError(
            f"{folder}: cannot read the COLMAP model ({kind} files corrupt or truncated?): {msg}"
        ) from None


def _registered(bims, colmap: Path, images: Path) -> list:
    """The registered images (a non-zero rotation) in name order; a name must stay inside the
    image folder (no ../, no /abs), though the file there may be a symlink to elsewhere."""
    for im in bims:  # NaN in a pose is a broken model, not an unregistered image
        if not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all()):
            raise SceneError(
                f"{colmap}: image {im.name!r} (id {im.image_id}) has a non-finite pose "
                f"(rotation {im.qvec.tolist()}, translation {im.tvec.tolist()})"
            )
    reg = [im for im in bims if np.linalg.norm(im.qvec) > 0]
    if len(reg) == 0:
        raise SceneError(f"{colmap}: the model has no registered images")
    reg.sort(key=lambda im: im.name)
    for im in reg:  # judged by the name alone: a symlinked photo (a NAS layout) may live anywhere
        p = Path(im.name)
        if p.is_absolute() or ".." in p.parts or not im.name.strip():
            raise SceneError(
                f"{colmap}: image {im.image_id} is named {im.name!r}, which points outside "
                f"scene.images ({images}); names must be paths inside that folder"
            )
    return reg


MAX_SIDE = 1 << 17  # pixels: no camera's image is wider


def _undistortion(c, distorted: str, colmap: Path) -> tuple[Optional[Undistortion], np.ndarray]:
    """A COLMAP camera's undistortion to pinhole (None without distortion) and its pinhole K."""
    if not np.isfinite(np.asarray(c.params, float)).all() or not (0 < c.width <= MAX_SIDE and 0 < c.height <= MAX_SIDE):
        raise SceneError(
            f"{colmap}: camera {c.camera_id} ({c.model}) has non-finite parameters or a size that is no image's: "
            f"{np.asarray(c.params).tolist()}, {c.width}x{c.height}"
        )
    fx, fy, cx, cy, dist = _colmap_to_opencv(c.model, np.asarray(c.params, float))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if dist is None or not np.any(dist != 0):
        return None, K
    if distorted == "reject":
        raise SceneError(
            f"{colmap}: camera {c.camera_id} is {c.model} with distortion {dist.tolist()}; scene.distorted is 'reject'"
        )
    import cv2

    Kn, _ = cv2.getOptimalNewCameraMatrix(K, dist, (c.width, c.height), 0.0, (c.width, c.height))
    return Undistortion(K, dist, Kn, (c.width, c.height)), Kn


def _camera(im, c, ud, K: np.ndarray, downscale: int, images: Path, masks) -> Camera:
    """One registered image as a pinhole camera at the training size. A downscale that does not
    divide the size rounds it, and the intrinsics follow the actual ratio per axis (as the 3DGS
    tools do)."""
    from .colmap_bin import qvec_to_rotmat

    w, h = max(1, round(c.width / downscale)), max(1, round(c.height / downscale))
    Ks = K.copy()
    Ks[0] *= w / c.width
    Ks[1] *= h / c.height
    return Camera(
        im.name,
        Ks,
        qvec_to_rotmat(im.qvec),
        np.asarray(im.tvec, float),
        w,
        h,
        images / im.name,
        ud,
        downscale,
        (c.width, c.height),
        find_mask(Path(masks), im.name) if masks else None,
    )


def _tracks(reg, bpts, undist: dict, cams: list[Camera]):
    """The observations of the points some registered image sees: (kept points, offsets, camera
    index and keypoint position per observation, in the pinhole, downscaled images), by lookup
    of (image id, keypoint index), one undistortion call per camera model."""
    ids = np.array([im.image_id for im in reg], np.int64)
    by_id = np.argsort(ids)  # image id -> registered index by search (an id may be any uint32)
    ti = bpts.track_image.astype(np.int64)
    at = np.clip(np.searchsorted(ids[by_id], ti), 0, len(ids) - 1)
    tc = np.where(ids[by_id][at] == ti, by_id[at], -1)
    kp_off = np.zeros(len(reg) + 1, np.int64)
    np.cumsum([len(im.xy) for im in reg], out=kp_off[1:])
    all_xy = np.concatenate([im.xy for im in reg]) if kp_off[-1] else np.zeros((0, 2))
    kp = bpts.track_point2D.astype(np.int64)
    ok = tc >= 0
    ok[ok] &= kp[ok] < (kp_off[tc[ok] + 1] - kp_off[tc[ok]])
    n_el = np.diff(bpts.track_offsets)
    owner = np.repeat(np.arange(len(n_el)), n_el)
    tc, kp, owner = tc[ok], kp[ok], owner[ok]
    cnt = np.bincount(owner, minlength=len(n_el))
    keep = cnt > 0  # points seen by at least one registered image
    offs = np.zeros(int(keep.sum()) + 1, np.int64)
    np.cumsum(cnt[keep], out=offs[1:])
    order = np.argsort(owner, kind="stable")  # elements grouped by point (already are)
    tc, kp = tc[order], kp[order]
    txy = all_xy[kp_off[tc] + kp].astype(float)
    cam_ids = np.array([im.camera_id for im in reg])
    for cid, (ud, _) in undist.items():
        sel = cam_ids[tc] == cid
        if not sel.any():
            continue
        if ud is not None:
            txy[sel] = ud.points(txy[sel])
        c0 = cams[int(np.nonzero(cam_ids == cid)[0][0])]
        txy[sel] *= np.array([c0.width, c0.height]) / np.array(c0.source_size)
    return keep, offs, tc, txy


def load_scene(
    colmap: str | Path,
    images: str | Path,
    downscale: int = 1,
    distorted: str = "undistort",
    cache_mb: int = 512,
    check_images: bool = True,
    tracks: bool = True,
    masks: str | Path | None = None,
) -> Scene:
    """Read a COLMAP model (binary or text) into the scene model. Vectorised: the cost is a
    pass over the files, not a Python call per observation (5M observations load in seconds).
    `tracks=False` (block actors: they train from the plan's anchors) keeps the points but not
    the observations, whose memory grows with the survey. `masks`: a folder of per-image masks
    (`find_mask`); an image without one counts every pixel, as in COLMAP."""
    colmap, images = Path(colmap), Path(images)
    bcams, bims, bpts = _read_model(colmap)
    if not images.is_dir():
        raise SceneError(f"{images}: image folder not found")
    if masks is not None and not Path(masks).is_dir():
        raise SceneError(f"{masks}: mask folder (scene.masks) not found")
    reg = _registered(bims, colmap, images)
    bad = ~np.isfinite(bpts.xyz).all(1)
    if bad.any():
        raise SceneError(
            f"{colmap}: point {int(bpts.ids[bad][0])} has non-finite coordinates {bpts.xyz[bad][0].tolist()} "
            f"({int(bad.sum())} such point(s) in points3D)"
        )
    undist: dict[int, tuple] = {}
    cams: list[Camera] = []
    for im in reg:
        if im.camera_id not in bcams:
            raise SceneError(f"{colmap}: image {im.name} uses camera {im.camera_id}, which the model lacks")
        c = bcams[im.camera_id]
        if c.camera_id not in undist:  # one undistortion (and its maps) per camera
            undist[c.camera_id] = _undistortion(c, distorted, colmap)
        cams.append(_camera(im, c, *undist[c.camera_id], downscale, images, masks))
    models = [bcams[im.camera_id].model for im in reg]
    missing = [str(c.image_path) for c in cams if check_images and not c.image_path.is_file()]
    if missing:
        more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        raise SceneError(
            f"{images}: {len(missing)} image(s) named in {colmap} are missing: {', '.join(missing[:5])}{more}"
        )
    if not tracks:
        seen = np.diff(bpts.track_offsets) > 0
        xyz, rgb = bpts.xyz[seen].astype(float), bpts.rgb[seen].astype(np.uint8)
        scene = Scene(
            cams, xyz, rgb, np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), models, ImageCache(cache_mb)
        )
        scene._num_images = len(bims)
        return scene
    keep, offs, tc, txy = _tracks(reg, bpts, undist, cams)
    xyz, rgb = bpts.xyz[keep].astype(float), bpts.rgb[keep].astype(np.uint8)
    scene = Scene(cams, xyz, rgb, offs, tc, txy, models, ImageCache(cache_mb))
    scene._num_images = len(bims)
    if len(scene.points) == 0:
        raise SceneError(f"{colmap}: the model has no 3D points")
    return scene


def scene_from_config(cfg, check_images: bool = True, tracks: bool = True) -> Scene:
    s = cfg.scene
    scene = load_scene(s.colmap, s.images, s.downscale, s.distorted, s.image_cache_mb, check_images, tracks, s.masks)
    scene.use_exposure = s.exposure != "ignore"
    scene.held_out(s)  # a scene.test_images name the model lacks fails here, before any work
    return scene
