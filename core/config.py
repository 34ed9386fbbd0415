"""The one config schema (`scene.yaml`). Paths are relative to the YAML file. Unknown keys are
errors, so a misspelt key never silently falls back to a default."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic import Strict as StrictType

from core.errors import InputError


class Strict(BaseModel):
    """Unknown keys are errors, floats must be finite (a NaN would be saved as null and break
    every later read), and numbers are not coerced: `true`, `'12'` or `3.0` is not an int."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


Int = Annotated[int, StrictType()]
Float = Annotated[float, StrictType()]  # an int is a float, a bool or a string is not
Bool = Annotated[bool, StrictType()]
PosInt = Annotated[int, StrictType(), Field(gt=0)]
NonNegInt = Annotated[int, StrictType(), Field(ge=0)]
PosFloat = Annotated[float, StrictType(), Field(gt=0)]


class SceneCfg(Strict):
    colmap: Path = Field(description="COLMAP sparse model folder (cameras/images/points3D .bin or .txt)")
    images: Path = Field(description="folder with the images named in the COLMAP model")
    downscale: PosInt = Field(1, description="integer image downscale factor")
    test_every: NonNegInt = Field(
        8,
        description="hold out the images whose index in name order is a multiple of k "
        "(0, k, 2k, ...: the 3DGS / Mip-NeRF 360 convention); 0 = none; "
        "1 is refused (it would hold out every image)",
    )
    test_images: Optional[list[str]] = Field(
        None,
        description="hold out these images instead (names as in the COLMAP model, e.g. [DJI_0021.JPG]): "
        "a split chosen by hand, say views inside the flight rather than at a strip's end; test_every is then "
        "not used; [] = none",
    )
    masks: Optional[Path] = Field(
        None,
        description="optional folder of per-image masks (COLMAP: <name>.png, "
        "or nerfstudio: <stem>.png; black = leave the pixel out of every loss "
        "and of the mesh)",
    )
    gt_mesh: Optional[Path] = Field(
        None, description="optional ground-truth mesh (PLY/OBJ, the model's frame) for eval's mesh F-score"
    )
    distorted: Literal["undistort", "reject"] = Field(
        "undistort",
        description="cameras with lens distortion (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV): undistort = "
        "to pinhole; reject = an error naming the camera",
    )
    image_cache_mb: PosInt = Field(512, description="RAM budget for decoded images, per process")
    exposure: Literal["exif", "linear", "ignore"] = Field(
        "exif",
        description="exif = each photo's exposure (time x ISO / f-number^2, from its EXIF) over the "
        "survey's median moves the renders of its view, in training and when a held-out photo is scored, "
        "through the camera's tone response fitted on the SfM tracks of the training photos (highlights move "
        "less than shadows), so the scene is learned at one exposure; linear = the exposure ratio multiplies the renders; photos without "
        "EXIF exposure: no change; ignore = never (YAML's off / false mean the same)",
    )
    background: Union[Literal["photos", "ground", "black"], tuple[Float, Float, Float]] = Field(
        "photos",
        description="what renders show where no Gaussian covers a pixel (held-out views, eval, "
        "previews; training composites over a random colour instead): photos = the training photos' mean "
        "colour; ground = the photos projected on "
        "the ground plane, gaps filled from around with the texture's grain mirrored in, where the merged model shows past the survey's edge "
        "(block previews and the PLY header keep the mean colour); black; or [r, g, b] in 0-1",
    )

    georef: Literal["auto", "gps", "gcp", "off"] = Field(
        "auto",
        description="put the outputs on the map, in east-north-up metres at an origin (RUN/plan/georef.json): "
        "gps = from the photos' EXIF GPS positions (a robust similarity; where GPS heights disagree with the "
        "photos the scene's up axis is kept, with a warning); gcp = from scene.gcps; auto = gcp when scene.gcps "
        "is set, else gps when 3 or more photos record a position, else off; off = the SfM model's frame "
        "(YAML's off / false mean the same). With a georeference, lengths given in the config (partition.v0, "
        "partition.min_voxel, merge.voxel, merge.max_depth) are metres",
    )
    gcps: Optional[Path] = Field(
        None,
        description="ground control points: a gcp_list.txt in OpenDroneMap's format (first line the CRS, "
        "e.g. EPSG:32615; then geo_x geo_y geo_z im_x im_y image_name [gcp_name], pixels in the photo as stored)",
    )

    @field_validator("georef", mode="before")
    @classmethod
    def _georef_switch(cls, v):
        return {False: "off", True: "auto"}.get(v, v) if isinstance(v, bool) else v

    @field_validator("background")
    @classmethod
    def _colour_in_range(cls, v):
        if isinstance(v, tuple) and not all(0.0 <= x <= 1.0 for x in v):
            raise ValueError("an [r, g, b] background takes values in 0-1")
        return v

    @field_validator("exposure", mode="before")
    @classmethod
    def _exposure_switch(cls, v):
        # YAML 1.1 reads `off` / `no` as false and `on` / `yes` as true
        return {False: "ignore", True: "exif"}.get(v, v) if isinstance(v, bool) else v

    @field_validator("test_images")
    @classmethod
    def _names_once(cls, v):
        if v is not None and len(set(v)) != len(v):
            dup = sorted({n for n in v if v.count(n) > 1})
            raise ValueError(f"names {', '.join(dup)} more than once")
        return v

    @field_validator("test_every")
    @classmethod
    def _not_all_test(cls, v: int) -> int:
        if v == 1:
            raise ValueError("1 holds out every image and leaves nothing to train on; use 0 (none) or k >= 2")
        return v


class PartitionCfg(Strict):
    cells: tuple[PosInt, PosInt] = Field(
        (2, 2), description="m x n cells on the ground plane, with equal camera counts: one block each"
    )
    up: Optional[tuple[Float, Float, Float]] = Field(
        None, description="override the up axis (world frame); default: found from the data"
    )
    levels: Optional[PosInt] = Field(None, description="LOD levels K; default from the scene")
    v0: Optional[PosFloat] = Field(None, description="coarsest anchor voxel size; default from the scene")
    fork: Annotated[int, StrictType(), Field(ge=2)] = Field(2, description="voxel ratio between two anchor levels")
    base_layer: Annotated[int, StrictType(), Field(ge=0)] = Field(
        7,
        description="GigaGS's base layer: the coarsest anchor voxel is at most the scene extent over fork^base_layer",
    )
    anchor_px: Optional[PosFloat] = Field(
        1.8,
        description="without partition.v0: refine base_layer's v0 in fork steps until the finest anchor voxel is "
        "this many pixels of the nearest training photos (never below the SfM points' spacing, nor past "
        "partition.cell_anchors); null: base_layer's v0",
    )
    cell_anchors: PosInt = Field(
        64_000,
        description="the most anchors one cell may plan when anchor_px refines v0 (training grows up to 4x "
        "more; the 640x480 demo city plans 48k a cell); raise it where the workers have the memory (GPUs)",
    )
    min_voxel: Optional[PosFloat] = Field(None, description="finest voxel size allowed (caps K)")
    depth_buffer: tuple[PosInt, PosInt] = Field((160, 120), description="visibility buffer size (w, h)")

    @field_validator("up")
    @classmethod
    def _up_is_a_direction(cls, v):
        if v is not None and not (all(math.isfinite(x) for x in v) and math.hypot(*v) > 1e-9):
            raise ValueError("must be a finite non-zero direction such as [0, 0, 1]")
        return v


class TrainCfg(Strict):
    iterations: PosInt = Field(
        3000, description="optimisation steps per block; raising it later continues every block from its checkpoint"
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto",
        description="auto = a GPU per block actor when the cluster has GPUs, else CPU; "
        "cuda = GPUs or a clear error before any work starts",
    )
    feat_dim: PosInt = Field(32, description="length of each anchor's feature vector, the MLP decoders' input")
    n_offsets: PosInt = Field(10, description="Gaussians decoded per anchor (Scaffold-GS's k)")
    appearance_dim: NonNegInt = Field(
        32, description="length of the per-photo appearance embedding (exposure, white balance); 0 = off"
    )
    lambda_app_ssim: Float = Field(
        0.25,
        ge=0,
        description="weight of 1 - SSIM beside the L1 loss (3DGS's "
        "0.2 / 0.8 ratio); SSIM is taken before the appearance gain, L1 after it",
    )
    lambda_appearance_drift: Float = Field(
        1.0,
        ge=0,
        description="weight that keeps the photos' mean "
        "appearance gain at 1, so that renders without appearance "
        "match their average exposure (0 = free)",
    )
    lambda_flatten: Float = Field(
        100.0,
        description="weight of the flatten loss: each Gaussian's smallest scale over the scene distance, "
        "so Gaussians become planes with a normal (PGSR)",
    )
    lambda_needle: Float = Field(
        0.5,
        ge=0,
        description="weight of the needle loss: Gaussians longer "
        "than needle_ratio times their width (spikes in new views)",
    )
    needle_ratio: Float = Field(3.0, gt=1, description="largest over middle scale that is free")
    drop_rate: Float = Field(
        0.1,
        ge=0,
        lt=1,
        description="Gaussian dropout: the fraction of the decoded "
        "Gaussians left out of each training render, ramping from 0 to this over the run "
        "(the rest are made more opaque to match), so that few photos of a place cannot "
        "be fitted by Gaussians that only work together; 0 = off",
    )
    flatten_from: Float = Field(
        0.1, description="fraction of iterations where the flatten loss starts (then ramps over as long again)"
    )
    lambda_normal_prior: Float = Field(
        0.05,
        description="weight of the SfM surface-normal prior on the "
        "Gaussians' flat axis (fades to 0 at normal_prior_until); 0 = off",
    )
    normal_prior_until: Float = Field(0.5, gt=0, le=1, description="fraction of iterations where the prior ends")
    lambda_local: Float = Field(
        0.1,
        description="weight of the local depth-normal consistency loss: the normal "
        "from the rendered depth against the rendered planar normal, weighted by the photo's edges",
    )
    local_from: Float = Field(0.1, description="fraction of iterations where the local loss starts")
    lambda_ncc: Float = Field(
        0.15, description="weight of the multi-view photometric term: NCC of 7x7 patches warped by the plane"
    )
    lambda_geo: Float = Field(
        0.03, description="weight of the multi-view geometric term: forward-backward reprojection error"
    )
    multiview_from: Float = Field(
        0.1,
        description="fraction of iterations where the multi-view losses start (before them the "
        "photos alone leave the ground to sink below the truth)",
    )
    multiview_every: PosInt = Field(2, description="multi-view losses every k-th iteration")
    multiview_pixels: PosInt = Field(2048, description="reference pixels sampled for the multi-view losses")
    coverage: Bool = Field(
        True,
        description="seed anchors where the sparse model leaves pixels of training "
        "views unexplained (forest, water, grass: few SfM points)",
    )
    coverage_sweep: Bool = Field(
        True,
        description="place seeded anchors at the depth where the training "
        "photo agrees best with its neighbours (plane sweep), not at the filled-in "
        "depth of the anchors around (a canopy stands above the ground around it)",
    )
    coverage_renders: Bool = Field(
        False,
        description="also seed, during the first half of densification, "
        "where a training render stays transparent (more anchors, "
        "slower training)",
    )
    coverage_cell: Optional[PosInt] = Field(
        None,
        description="image cell (training pixels) that must hold an anchor before training; render "
        "seeding uses half of it; default: 1/25 of the training image's long side",
    )
    skip_far_field: Bool = Field(
        False,
        description="oblique and kite flights: leave out of every loss, like "
        "masked pixels, the pixels whose ray misses the ground plane or meets it past 10 "
        "camera heights with no anchor near (clear sky, distant fields: nothing there for "
        "anchors to explain); renders show scene.background there (ground: the photos' "
        "sky by direction). Off by default: meant for oblique flights, not nadir surveys",
    )
    random_background: Bool = Field(
        True,
        description="composite training renders over a random colour (from "
        "`random_background_from` on) so that surfaces become opaque (the photos have no holes): "
        "sharper texture (on the demo +2.1 dB at the photos' exposure); from the start it also "
        "leaves layers under the visible surface that make the mesh noisier",
    )
    random_background_from: Float = Field(
        0.5,
        description="fraction of iterations where the random background starts: before it the "
        "surfaces take their place and depth (the mesh), after it they become opaque (the texture)",
    )
    densify_from: Float = Field(0.05, description="fraction of iterations where anchor growth and pruning start")
    densify_until: Float = Field(0.8, description="fraction of iterations where anchor growth and pruning end")
    densify_every: PosInt = Field(100, description="iterations between two growth-and-prune steps")
    max_anchors: Optional[PosInt] = Field(
        None,
        description="cap on a block's anchors: growth stops there, "
        "keeping the largest gradients (default: 4 x the block's planned anchors)",
    )
    grad_threshold: PosFloat = Field(
        0.0002,
        description="mean screen-space gradient of an offset above which it grows an anchor "
        "(twice this grows one a level finer)",
    )
    densify_min_views: PosFloat = Field(
        1.5,
        description="an offset may grow an anchor (an anchor may be "
        "pruned) once it was rendered more often in a densification window "
        "than this many training photos are (at most Scaffold-GS's 40 % of the "
        "window): a survey sees each place in only a few photos",
    )
    prune_opacity: PosFloat = Field(
        0.005, description="an anchor whose mean decoded opacity stays below this is pruned"
    )
    checkpoint_every: PosInt = Field(500, description="iterations between two block checkpoints (and at the end)")
    log_every: PosInt = Field(50, description="iterations between two progress lines (the loop's only host read-back)")
    threads: NonNegInt = Field(0, description="torch threads; 0 = the worker's CPU share")
    guard: Bool = Field(
        True,
        description="watch every log point for divergence (a non-finite loss or parameter, the loss or the "
        "training PSNR running away); on a trip the block goes back to a state from before the trouble and "
        "trains on with lower learning rates",
    )
    guard_loss_ratio: PosFloat = Field(
        10.0, description="the loss guard trips when the loss stays above this many times its running minimum"
    )
    guard_psnr_drop: PosFloat = Field(
        8.0,
        description="the PSNR guard trips when the median training PSNR of the last 5 logs stays this many dB "
        "below its best",
    )
    guard_patience: PosInt = Field(2, description="logs in a row a guard waits before it trips")
    guard_lr_factor: Annotated[float, StrictType(), Field(gt=0, lt=1)] = Field(
        0.5, description="learning rates are multiplied by this after each recovery"
    )
    guard_max_recoveries: NonNegInt = Field(
        3, description="recoveries a block may make; one more trip fails the block with one line naming the guard"
    )


class MergeCfg(Strict):
    voxel: Optional[PosFloat] = Field(
        None,
        description="TSDF voxel size; default: merge.voxel_gsd ground sampling distances of the "
        "training images, no finer than merge.max_triangles allows",
    )
    voxel_gsd: PosFloat = Field(
        0.5,
        description="default TSDF voxel in nadir ground sampling distances of the training images "
        "(one voxel per half pixel: the mesh can then resolve what the photos do)",
    )
    max_triangles: PosInt = Field(
        3_000_000,
        description="the default voxel is coarsened until the mesh's estimated size (from the "
        "area the SfM points cover) stays under this many triangles: the merge writes the mesh a tile "
        "at a time, but eval's mesh metrics, the 3D Tiles export and viewers read mesh_clean.ply whole",
    )
    trunc_voxels: PosFloat = Field(
        10.0,
        description="TSDF truncation in voxels: a wider band fuses walls that depth renders place a little off",
    )
    max_depth: Optional[PosFloat] = Field(
        None, description="depth beyond which frames are not fused; default: 1.5 x the farthest camera distance"
    )
    min_weight: PosFloat = Field(
        2.0,
        description="the mesh keeps surface that at least this many depth frames "
        "saw (Open3D's default 3 drops a survey's edges)",
    )
    depth: Literal["median", "blended"] = Field(
        "median",
        description="the depth TSDF frames are fused from: median = the plane of the Gaussian where "
        "each ray's opacity crosses 0.5 (edges stay sharp: nothing of the surface behind is blended "
        "in); blended = the planar depth blended along the ray, as training renders it (smoother "
        "on flat ground, by a few hundredths of F-score at a quarter GSD)",
    )
    memory_budget_mb: PosInt = Field(
        1500,
        description="RAM for merging and TSDF fusion (the process, "
        "frames and grid); the fusion tiles the ground to stay within it",
    )
    frame_max_side: Optional[PosInt] = Field(
        640,
        description="TSDF depth frames are rendered so that one pixel covers one voxel at the median "
        "depth (coarser pixels fragment the fused surface), at most this many pixels on "
        "their long side (meshing time grows with it); null = no cap",
    )
    ray_tasks: bool = Field(
        True,
        description="under `run` / `submit` on a Ray cluster of two or more nodes, the PLY's blocks are "
        "fitted, the TSDF tiles fused and the held-out views rendered as Ray tasks on its CPU slots "
        "(cluster.cpus_per_worker each), the driver only schedules and joins; on one node, or false: "
        "all in the driver",
    )
    min_component_fraction: Float = Field(0.01, ge=0, le=1, description="cleaned mesh drops smaller components")
    sh_degree: Int = Field(
        3,
        ge=0,
        le=3,
        description="SH degree of merged/gaussians.ply: view-dependent colour "
        "fitted per Gaussian over the training cameras' directions (0 = one colour)",
    )
    lod: Literal["auto", "finest"] = Field(
        "auto",
        description="levels of detail in merged/gaussians.ply: auto = per place, the levels the "
        "training cameras render there; finest = every level (as the closest camera)",
    )
    min_block_psnr: Float = Field(
        5.0,
        description="a block whose final training PSNR is below this (dB) is not merged: the run stops "
        "before the merge naming it (`run --accept-diverged` merges it anyway)",
    )
    block_psnr_margin: PosFloat = Field(
        10.0,
        description="nor one whose final training PSNR is this many dB below the median of the other blocks'",
    )


class ClusterCfg(Strict):
    address: str = Field("", description="'' = start a local Ray cluster; 'auto' or host:port = join one")
    workers: Optional[PosInt] = Field(None, description="cap on the number of block actors")
    cpus_per_worker: PosInt = Field(
        1,
        description="CPUs each block actor reserves (on a single node with "
        "fewer blocks than slots, actors share all its CPUs)",
    )
    gpus_per_worker: Annotated[float, StrictType(), Field(gt=0, le=8)] = Field(
        1.0, description="GPUs each block actor reserves on a GPU cluster; 0.5 = two small blocks per GPU"
    )
    expect_gpus: NonNegInt = Field(
        0,
        description="GPUs the cluster should have (a KubeRay cluster whose GPU "
        "workers are still joining); 0 = use what is there at start",
    )
    wait_for_gpus_s: Annotated[float, StrictType(), Field(ge=0)] = Field(
        600.0,
        description="how long to wait for `expect_gpus` (or, with train.device: cuda, for any GPU) "
        "on a joined cluster before sizing the run",
    )
    max_retries: NonNegInt = Field(
        3, description="restarts of a block actor that dies (its block resumes from its checkpoint)"
    )


class Config(Strict):
    scene: SceneCfg = Field(description="the input: COLMAP model, images, held-out views, masks")
    partition: PartitionCfg = Field(PartitionCfg(), description="the plan: alignment, anchor levels, cells")
    train: TrainCfg = Field(TrainCfg(), description="training one block")
    merge: MergeCfg = Field(MergeCfg(), description="stitching the blocks, the PLY and the TSDF mesh")
    cluster: ClusterCfg = Field(ClusterCfg(), description="where and how many blocks train at once")
    output: Path = Field(Path("runs/scene"), description="the run folder (relative to the YAML)")
    seed: Int = Field(0, description="random seed of the plan and of training; same seed, same result")

    def resolved(self, base: Path) -> "Config":
        """Return a copy with every relative path made absolute against `base` (the YAML's folder)."""

        def fix(p: Optional[Path]) -> Optional[Path]:
            if p is None:
                return None
            return p if p.is_absolute() else (base / p).resolve()

        c = self.model_copy(deep=True)
        c.scene.colmap = fix(c.scene.colmap)
        c.scene.images = fix(c.scene.images)
        c.scene.gt_mesh = fix(c.scene.gt_mesh)
        c.scene.masks = fix(c.scene.masks)
        c.scene.gcps = fix(c.scene.gcps)
        c.output = fix(c.output)
        return c

    def flat(self) -> dict:
        """Every setting as {"section.key": value} (JSON values), for identities and diffs."""
        out = {}
        for k, v in json.loads(self.model_dump_json()).items():
            if isinstance(v, dict):
                out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
            else:
                out[k] = v
        return out


# What each stage's output depends on. A stage's identity hashes exactly these settings (and,
# for the plan, the content of its inputs), so a setting that changes no result never redoes
# work. Everything not listed changes no result: where and how fast it runs (train.device,
# threads, log and checkpoint intervals, the cluster, merge.memory_budget_mb, image_cache_mb),
# what it is compared with (scene.gt_mesh), where files are (scene.colmap, scene.images and
# scene.gcps enter by content, output; scene.masks enters by its path). `train.iterations` is handled
# apart: raising it continues.
STAGE_KEYS = {
    # the plan holds the camera's response, fitted on the training photos' tracks
    "plan": (
        "scene.downscale",
        "scene.distorted",
        "partition.",
        "seed",
        "scene.exposure",
        "scene.test_every",
        "scene.test_images",
        # the georeference (by its setting; the GCP file by content, `input_identity`) sets the up axis
        "scene.georef",
    ),
    "train": (
        "train.",
        "scene.test_every",
        "scene.test_images",
        "scene.downscale",
        "scene.distorted",
        "scene.masks",
        "scene.exposure",
        "seed",
    ),
    "merge": ("merge.", "scene.masks", "scene.background", "scene.exposure"),
}
NO_RESULT_KEYS = frozenset(
    {
        "train.device",
        "train.threads",
        "train.log_every",
        "train.checkpoint_every",
        "train.iterations",
        # the guards and the merge's check act only when something runs away: a healthy run's
        # results do not depend on them
        "train.guard",
        "train.guard_loss_ratio",
        "train.guard_psnr_drop",
        "train.guard_patience",
        "train.guard_lr_factor",
        "train.guard_max_recoveries",
        "merge.min_block_psnr",
        "merge.block_psnr_margin",
        "merge.memory_budget_mb",
        "merge.ray_tasks",
    }
)


def stage_settings(cfg: Config, stage: str) -> dict:
    """The settings that stage `stage` ('plan', 'train', 'merge') depends on."""
    pre = STAGE_KEYS[stage]
    return {
        k: v
        for k, v in cfg.flat().items()
        if k not in NO_RESULT_KEYS and any(k == p or (p.endswith(".") and k.startswith(p)) for p in pre)
    }


def stage_of(key: str) -> Optional[str]:
    """The earliest stage whose result a setting changes (None: it changes no result)."""
    if key == "train.iterations":
        return "iterations"
    for st in ("plan", "train", "merge"):
        if key not in NO_RESULT_KEYS and any(
            key == p or (p.endswith(".") and key.startswith(p)) for p in STAGE_KEYS[st]
        ):
            return st
    return None


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def plan_hash(cfg: Config, inputs: str) -> str:
    """Identity of a plan: its settings and the content identity of its inputs (`input_identity`)."""
    return _digest({"settings": stage_settings(cfg, "plan"), "inputs": inputs})


def train_hash(cfg: Config) -> str:
    """Identity of a block's training, without `train.iterations`: a checkpoint at iteration k
    continues under any iterations >= k (checkpoints and results carry it)."""
    return _digest(stage_settings(cfg, "train"))


def merge_hash(cfg: Config) -> str:
    """Identity of the merge settings; merge.json also records the plan and block results used."""
    return _digest(stage_settings(cfg, "merge"))


def input_identity(cfg: Config, image_names) -> str:
    """Content identity of the scene inputs: the bytes of the COLMAP model files and the image
    list (names and file sizes). Moving or copying the data folder keeps it; editing the model
    or adding, removing or replacing (by size) an image changes it."""
    h = hashlib.sha256()
    folder = Path(cfg.scene.colmap)
    for name in ("cameras", "images", "points3D", "rigs", "frames"):
        for ext in (".bin", ".txt"):
            p = folder / f"{name}{ext}"
            if p.is_file():
                h.update(p.name.encode())
                with open(p, "rb") as f:
                    for chunk in iter(lambda: f.read(1 << 22), b""):
                        h.update(chunk)
    if cfg.scene.gcps is not None and Path(cfg.scene.gcps).is_file():
        h.update(b"gcps:" + Path(cfg.scene.gcps).read_bytes())
    images = Path(cfg.scene.images)
    for n in sorted(image_names):
        p = images / n
        h.update(f"{n}:{p.stat().st_size if p.is_file() else -1}\n".encode())
    return h.hexdigest()[:16]


class ConfigError(InputError):
    """A config that cannot be used; the message names the file, the key path and the value."""


def _loc(loc) -> str:
    return ".".join(str(p) for p in loc) or "<root>"


def _field_of(loc) -> tuple[str, list]:
    """(the key a validation error is about, what follows it: an item index, a union's member)."""
    names: list[str] = []
    rest: list = []
    for p in loc:
        if not rest and isinstance(p, str) and p.isidentifier():
            names.append(p)
        else:
            rest.append(p)
    return ".".join(names) or "<root>", rest


def _error_lines(e: ValidationError, path: Path, set_keys: set) -> str:
    """One line per bad key, naming it (and `--set` when the value came from there)."""
    lines: dict[str, str] = {}
    for err in e.errors():
        key, rest = _field_of(err["loc"])
        if key in lines:
            continue
        shown = "" if err["type"] == "missing" else f" (got {err.get('input')!r})"
        if rest and isinstance(rest[-1], int):
            shown = f" (item {rest[-1] + 1})" + shown
        other = any(isinstance(p, str) for p in rest)  # a union: the first form it could take
        hint = "; or another form this key takes (docs/configuration.md)" if other else ""
        where = f"--set {key}" if any(key == k or key.startswith(k + ".") for k in set_keys) else f"{path}: {key}"
        lines[key] = f"{where}: {err['msg']}{hint}{shown}"
    return "\n".join(lines.values())


def parse_overrides(items) -> list[tuple[list[str], object]]:
    """`key.path=value` strings (nerfstudio-style `--set`); values are YAML (`4`, `[2, 2]`, `cuda`)."""
    out = []
    for it in items or ():
        key, eq, raw = it.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {it}: expected key.path=value")
        try:
            val = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {it}: value is not valid YAML: {e}") from None
        out.append((key.strip().split("."), val))
    return out


def _apply(data: dict, overrides) -> None:
    for keys, val in overrides:
        d = data
        for i, k in enumerate(keys[:-1]):
            nxt = d.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {'.'.join(keys)}: {'.'.join(keys[: i + 1])} is not a section")
            d = nxt
        d[keys[-1]] = val


# Keys a release dropped, with why. A run folder's config.yaml lists every key of the version that
# wrote it, so such a key is taken out with a warning instead of failing the load of an old run.
RETIRED_KEYS = {
    ("train", "lambda_dssim"): "it was never read; the SSIM weight is train.lambda_app_ssim",
}


def _drop_retired(data: dict, path: Path) -> None:
    import warnings

    for (section, key), why in RETIRED_KEYS.items():
        sec = data.get(section)
        if isinstance(sec, dict) and key in sec:
            sec.pop(key)
            warnings.warn(f"{path}: {section}.{key} is no longer a setting and was ignored ({why})", stacklevel=3)


def load_config(path: str | Path, overrides=()) -> Config:
    """Read, override (`--set` strings) and validate a scene YAML; paths resolved against it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    _drop_retired(data, path)
    ov = parse_overrides(overrides)
    _apply(data, ov)
    set_keys = {".".join(k) for k, _ in ov}
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_error_lines(e, path, set_keys)) from None
    return cfg.resolved(path.resolve().parent)


def save_config(cfg: Config, path: str | Path) -> Path:
    """The resolved config (absolute paths) as YAML, written atomically: RUN_DIR/config.yaml is
    what a run ran with, and what its actors, `train-block`, `eval` and `status` read."""
    from .atomic import atomic_path

    data = json.loads(cfg.model_dump_json())
    with atomic_path(Path(path)) as tmp:
        Path(tmp).write_text(
            "# resolved config this run ran with (written by giga-orchestrate)\n"
            + yaml.safe_dump(data, sort_keys=False)
        )
    return Path(path)
