"""Outputs in a projected CRS (`export --crs EPSG:xxxx`, and the orthophoto's frame): from the
georeference's east-north-up metres, positions through PROJ's exact conversion, orientations
and sizes through the local similarity (UTM's grid convergence and scale factor,
`core.geodesy.local_similarity`). Coordinates are written minus a stated offset (whole metres
near the survey), so float32 files keep millimetres where a UTM northing alone would not."""

from __future__ import annotations

from typing import Optional

import numpy as np


def target_crs(plan, crs: Optional[str]) -> str:
    """The CRS asked for, or the UTM zone of the georeference's origin; an error without one."""
    from core.geodesy import GeodesyError, crs_of, is_projected, utm_crs

    from .merge import MergeError

    if plan.georef is None:
        raise MergeError(
            "the run has no georeference (scene.georef, plan/georef.json): its outputs cannot be put in a CRS"
        )
    if crs is None:
        o = plan.georef.origin
        return utm_crs(o.lat, o.lon)
    try:
        crs_of(crs)
        if not is_projected(crs):
            raise MergeError(f"--crs {crs}: not a projected CRS in metres (e.g. a UTM zone, EPSG:326xx)")
    except GeodesyError as e:
        raise MergeError(f"--crs: {e}") from None
    return crs


def enu_to_crs(xyz: np.ndarray, plan, crs: str) -> np.ndarray:
    """[N,3] ENU metres (the outputs' frame) -> [N,3] in `crs` (z: WGS84 height)."""
    from core.geodesy import crs_from_lla, lla_from_enu

    if len(xyz) == 0:
        return np.zeros((0, 3))
    return crs_from_lla(lla_from_enu(xyz, plan.georef.origin_), crs)


def offset_of(xyz: np.ndarray) -> np.ndarray:
    """Whole metres near the points' middle (z 0): what is subtracted before float32."""
    if len(xyz) == 0:
        return np.zeros(3)
    o = np.floor(np.median(xyz, 0))
    o[2] = 0.0
    return o


def splats_to_crs(g: dict, plan, crs: str) -> dict:
    """Splats of the outputs' frame (ENU) in `crs`: exact positions, turned and scaled
    orientations (SH stay: the turn is UTM's convergence, well under a degree)."""
    from core.geodesy import local_similarity
    from core.similarity import matrix

    from .ply import to_world

    out = to_world(g, matrix(local_similarity(plan.georef.origin_, crs)))
    out["means"] = enu_to_crs(np.asarray(g["means"], float), plan, crs)
    return out


def mesh_to_crs(mesh, plan, crs: str, offset: np.ndarray):
    """An Open3D mesh of the outputs' frame in `crs`, minus `offset` (vertex normals again)."""
    import open3d as o3d

    V = np.asarray(mesh.vertices)
    out = o3d.geometry.TriangleMesh(mesh)
    out.vertices = o3d.utility.Vector3dVector(enu_to_crs(V, plan, crs) - offset)
    if len(out.triangles):
        out.compute_vertex_normals()
    return out
