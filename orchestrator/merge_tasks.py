"""The merge's work as Ray tasks: the stitched model goes into the object store once, each TSDF
tile is a task on one of the cluster's CPU slots that renders the frames that see the tile and
fuses them (`merger.tsdf.fuse_tile`), and the driver only schedules, keeps each finished tile
(`merger.tsdf.TileStore`) and writes the mesh from the tiles' shares, also tasks (`RayShares`);
the PLY's blocks (`RaySplats`) and the evaluation (`eval_views`) go out the same way. Workers
read the scene from the config's paths (which every node must see, as for training) once per
process."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)
_SCENES: dict = {}
_FRAMES: dict = {}  # this worker's frames of the fusion in progress (`_frame`)


def _scene(cfg):
    """The scene of `cfg` in this worker process, loaded once (cameras, points, masks; not the
    points' observations, which nothing after training reads)."""
    from core.scene import scene_from_config

    key = (str(cfg.scene.colmap), str(cfg.scene.images), cfg.scene.downscale)
    if key not in _SCENES:
        _SCENES.clear()
        _SCENES[key] = scene_from_config(cfg, check_images=False, tracks=False)
    return _SCENES[key]


def _frame(merged, cfg, plan, i: int, scale: float, token: str):
    """-> (frame i, rendered now?). This worker keeps its frames of the fusion `token` in a
    `merger.tsdf._FrameCache` (the driver's rule: all of them if they fit a quarter of
    `merge.memory_budget_mb`) for the tiles it fuses next: a node renders each frame it needs once."""
    from merger.mesh import render_frames
    from merger.tsdf import _FrameCache

    if _FRAMES.get("token") != token:
        make = lambda j: render_frames(  # noqa: E731
            merged, _scene(cfg), plan, [j], cfg.merge.frame_max_side, scale, cfg.merge.depth
        )[0]
        _FRAMES.clear()
        _FRAMES.update(token=token, cache=_FrameCache(make, cfg.merge.memory_budget_mb))
    cache = _FRAMES["cache"]
    new = i not in cache.kept
    return cache(i), new


def _extent(merged, cfg, plan, idx: list[int], bs: float, scale: float, token: str, threads: int):
    """The fusion's first pass over frames `idx` (`merger.tsdf.frames_extent`), the frames kept here."""
    import ray
    import torch

    from merger.tsdf import frames_extent

    torch.set_num_threads(threads)
    boxes, keys = frames_extent(lambda i: _frame(merged, cfg, plan, i, scale, token)[0], idx, bs)
    return idx, boxes, keys, ray.get_runtime_context().get_node_id()


def _fuse(merged, cfg, plan, job: dict, token: str, threads: int):
    import ray
    import torch

    from merger.tsdf import fuse_tile

    torch.set_num_threads(threads)
    rendered = [0]

    def frames():
        for i in job["near"]:
            f, new = _frame(merged, cfg, plan, i, job["scale"], token)
            rendered[0] += new
            yield f

    part, _ = fuse_tile(
        frames(), job["a"], job["b"], job["voxel"], job["trunc"], job["blocks"], job["depth_max"], job["min_weight"]
    )
    return job["k"], part, ray.get_runtime_context().get_node_id(), rendered[0]


class RayTiles:
    """A `pool` for `merger.tsdf.fuse_stream` on the cluster's CPU slots: `extent` spreads the
    first pass over the nodes in runs of consecutive frames (each node keeps what it rendered),
    and each tile then goes to the node that holds most of its frames (no node more than its
    share of the tiles), so frames are rendered about once, as the driver alone would."""

    def __init__(self, merged, cfg, plan, scale: float):
        import uuid

        import ray

        self.cfg, self.plan, self.scale = cfg, plan, scale
        self.per = max(1, int(cfg.cluster.cpus_per_worker))
        self.ref = ray.put(merged.to("cpu"))
        self.token = uuid.uuid4().hex
        self.nodes = _nodes(self.per)
        self.held: dict[int, str] = {}  # frame -> the node that rendered it in the first pass

    def extent(self, n: int, bs: float, progress=None):
        import numpy as np
        import ray

        task = ray.remote(**_resources(self.cfg))(_extent)
        slots = max(1, len(self.nodes))
        runs = [list(range(n))[j * n // (2 * slots) : (j + 1) * n // (2 * slots)] for j in range(2 * slots)]
        pending = [
            task.options(scheduling_strategy=_affinity(self.nodes, j * slots // len(runs))).remote(
                self.ref, self.cfg, self.plan, r, bs, self.scale, self.token, self.per
            )
            for j, r in enumerate(runs)
            if r
        ]
        boxes, keys, done = np.full((n, 4), np.nan), [np.zeros((0, 3), np.int64)], 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            idx, b, k, node = ray.get(ready[0])
            boxes[idx] = b
            keys.append(k)
            self.held.update({i: node for i in idx})
            done += len(idx)
            if progress:
                progress(done, n, "meshing: surface extent")
        return boxes, np.unique(np.concatenate(keys), axis=0)

    def __call__(self, jobs: list[dict]) -> Iterator[tuple[int, object, str, int]]:
        import ray

        task = ray.remote(**_resources(self.cfg))(_fuse)
        share = -(-len(jobs) // max(1, len(self.nodes)))
        load: dict[str, int] = {}
        pending = []
        for j in jobs:
            votes = {nd: 0 for nd in self.nodes if load.get(nd, 0) < share}
            for i in j["near"]:
                if self.held.get(i) in votes:
                    votes[self.held[i]] += 1
            node = max(votes, key=lambda nd: (votes[nd], -load.get(nd, 0))) if votes else None
            load[node] = load.get(node, 0) + 1
            strategy = _affinity(self.nodes, self.nodes.index(node)) if node else "DEFAULT"
            pending.append(
                task.options(scheduling_strategy=strategy).remote(
                    self.ref, self.cfg, self.plan, {**j, "scale": self.scale}, self.token, self.per
                )
            )
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])


def _share(folder: str, k: int, box, voxel: float, transform, dest: str):
    """Pass 1 of the mesh writer for tile k of the `TileStore` in `folder` (`merger.meshfile.tile_share`)."""
    import ray

    from merger.meshfile import tile_share
    from merger.tsdf import stored_part

    keys = tile_share(stored_part(Path(folder), k), box, voxel, transform, Path(dest))
    return k, keys, ray.get_runtime_context().get_node_id()


class RayShares:
    """A `pool` for `merger.meshfile.write_tile_mesh`: each tile's share of the mesh (its vertices
    welded, moved to the outputs' frame, its normals and components: two thirds of the writer's
    time) as a task that reads the tile from the merge's `TileStore` and leaves its share in the
    writer's scratch folder, both in the run folder every node sees; the driver keeps the
    border vertices' keys and writes the files. Needs the tiles in a store (`stage_merge` always
    fuses into one)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.nodes: dict[str, int] = {}  # node -> tiles done there

    def __call__(self, parts, transform, jobs) -> Iterator:
        import ray

        task = ray.remote(**_resources(self.cfg))(_share)
        place = _placer(max(1, int(self.cfg.cluster.cpus_per_worker)))
        folder = str(parts.store.folder)
        pending = [
            task.options(scheduling_strategy=place(k)).remote(folder, k, parts.boxes[k], parts.voxel, transform, str(d))
            for k, d in jobs
        ]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            k, keys, node = ray.get(done[0])
            self.nodes[node] = self.nodes.get(node, 0) + 1
            yield k, keys


def _splats(model, cfg, plan, levels, sh_degree: int, lod: str, crop, threads: int):
    """One block's PLY rows (`merger.export.block_rows`), fitted over the training cameras."""
    import numpy as np
    import ray
    import torch

    from merger.export import block_rows, training_cameras

    torch.set_num_threads(threads)
    cams = training_cameras(_scene(cfg), plan, cfg)
    rows = list(block_rows(model, cams, levels, plan.out_from_aligned(), sh_degree, lod, crop))
    return np.concatenate(rows), ray.get_runtime_context().get_node_id()


class RaySplats:
    """A `pool` for `merger.export.write_splats`: each block's SH fit and rows as a task on the
    cluster's CPU slots (the largest first, round robin over the nodes), the rows yielded as each block finishes, so
    the driver holds one block's rows at a time."""

    def __init__(self, merged, cfg, plan):
        self.merged, self.cfg, self.plan = merged, cfg, plan
        self.nodes: dict[str, int] = {}  # node -> blocks exported there

    def __call__(self, sh_degree: int, lod: str, crop=None) -> Iterator:
        import ray

        per = max(1, int(self.cfg.cluster.cpus_per_worker))
        task = ray.remote(**_resources(self.cfg))(_splats)
        place = _placer(per)
        largest_first = sorted((m for _, m in self.merged.blocks), key=lambda m: -m.num_anchors)
        pending = [
            task.options(scheduling_strategy=place(k)).remote(
                ray.put(m.to("cpu")), self.cfg, self.plan, self.merged.levels, sh_degree, lod, crop, per
            )
            for k, m in enumerate(largest_first)
        ]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            rows, node = ray.get(done[0])
            self.nodes[node] = self.nodes.get(node, 0) + 1
            yield rows
            del rows


def _views(merged, cfg, plan, idx: list[int], renders: str, threads: int):
    import ray
    import torch

    from merger.evaluate import test_view_metrics
    from worker.views import plan_views

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    per = test_view_metrics(merged, scene, plan_views(scene, plan, idx, "cpu"), "cpu", Path(renders))
    return per, ray.get_runtime_context().get_node_id()


def _ply(path: str, cfg, plan, idx: list[int], threads: int):
    import ray
    import torch

    from merger.evaluate import ply_metrics

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    return ply_metrics(Path(path), scene, idx, "cpu", plan.tone(), plan.world), ray.get_runtime_context().get_node_id()


def _resources(cfg) -> dict:
    """A task's claim: `cluster.cpus_per_worker` CPUs and `merge.memory_budget_mb` of memory (the
    budget a TSDF tile is sized to, the process included), so a node runs only as many as fit."""
    return {
        "num_cpus": max(1, int(cfg.cluster.cpus_per_worker)),
        "memory": int(cfg.merge.memory_budget_mb) * 2**20,
        "max_retries": cfg.cluster.max_retries,
    }


def _nodes(per: int) -> list[str]:
    """The alive nodes with `per` CPUs, in a fixed order."""
    import ray

    return sorted(n["NodeID"] for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) >= per)


def _affinity(nodes: list[str], k: int, spill: bool = False):
    """Node `k % len(nodes)`, softly (Ray may still move the task); with `spill`, to whichever
    node has a free slot when that one has none (tasks with nothing kept on a node: one long
    task does not hold the others back behind it while another node idles)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    if not nodes:
        return "DEFAULT"
    return NodeAffinitySchedulingStrategy(nodes[k % len(nodes)], soft=True, _spill_on_unavailable=spill)


def _placer(per: int):
    """place(k): the scheduling strategy of the k-th task: round robin over the alive nodes with
    `per` CPUs, spilling to a free one (`_affinity`), so the work spreads over every node."""
    nodes = _nodes(per)
    return lambda k: _affinity(nodes, k, spill=True)


def _chunks(idx: list[int], per: int) -> list[list[int]]:
    import ray

    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // per))
    n = max(1, min(len(idx), 2 * slots))
    return [c for c in (idx[i::n] for i in range(n)) if c]


def _own(merged, cfg, plan, run_dir: str, test: list[int], block: int, threads: int):
    import ray
    import torch

    from merger.evaluate import block_own_psnrs
    from worker.views import plan_views

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    own = block_own_psnrs(Path(run_dir), cfg, plan, scene, plan_views(scene, plan, test, "cpu"), merged, "cpu", {block})
    return own, ray.get_runtime_context().get_node_id()


def _mesh(cfg, plan, gt: str, mesh: str, threads: int):
    import ray
    import torch

    from merger.evaluate import gt_mesh_metrics

    torch.set_num_threads(threads)
    try:
        return gt_mesh_metrics(Path(gt), Path(mesh), plan, _scene(cfg)), ray.get_runtime_context().get_node_id()
    except ValueError as e:  # a bad ground truth: the driver raises it as its own one line
        return str(e), None


def eval_views(
    merged, cfg, plan, indices: list[int], renders: Path, ply: Path, run_dir=None, own=(), mesh=None
) -> dict:
    """The evaluation's work as tasks over the cluster's CPU slots, all submitted at once: the
    held-out views of the model (renders written under `renders`) and of the PLY, the blocks
    `own` (of the run `run_dir`) each rendering its own test views, with `mesh` (merged/mesh_clean.ply, where
    `scene.gt_mesh` is set) the mesh metrics. -> {"model": {name: metrics}, "ply": {name:
    metrics}, "nodes": {node: tasks run there}, "own": [(name, PSNR)], "mesh": metrics or None}."""
    import itertools

    import ray

    per = max(1, int(cfg.cluster.cpus_per_worker))
    ref = ray.put(merged.to("cpu"))
    chunks = _chunks(list(indices), per)
    place, k = _placer(per), itertools.count()

    def submit(fn, *args):  # each task on the next node, round robin
        return ray.remote(**_resources(cfg))(fn).options(scheduling_strategy=place(next(k))).remote(*args, per)

    # the slowest first: the mesh metrics are one task as long as several views
    mesh_task = None if mesh is None else submit(_mesh, cfg, plan, str(cfg.scene.gt_mesh), str(mesh))
    model_tasks = [submit(_views, ref, cfg, plan, c, str(renders)) for c in chunks]
    ply_tasks = [submit(_ply, str(ply), cfg, plan, c) for c in chunks]
    own_tasks = [submit(_own, ref, cfg, plan, str(run_dir), list(indices), blk) for blk in own]
    out: dict = {"model": {}, "ply": {}, "nodes": {}, "own": [], "mesh": None}

    def ran(node):
        if node is not None:
            out["nodes"][node] = out["nodes"].get(node, 0) + 1

    for got, node in ray.get(model_tasks):
        out["model"].update(got)
        ran(node)
    for got, node in ray.get(ply_tasks):
        out["ply"].update(got)
        ran(node)
    for got, node in ray.get(own_tasks):
        out["own"] += got
        ran(node)
    if mesh_task is not None:
        out["mesh"], node = ray.get(mesh_task)
        if node is None:
            raise ValueError(out["mesh"])
        ran(node)
    return out
