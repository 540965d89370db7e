"""Rendered depth for meshing (ray peak of the top Gaussian) and TSDF fusion, on scenes with known answers."""

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from dlrecon.export.mesh import TSDFFusion, auto_voxel, write_mesh
from dlrecon.export.views import render_views, surface_depth, whitening
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.gaussians import GaussianArrays

K = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)


def plane_map(normal, point, spacing=0.05, extent=3.0) -> GaussianArrays:
    """Flat Gaussians tiling the plane through `point` with `normal`."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    rot, _ = Rotation.align_vectors([normal], [[0, 0, 1.0]])
    a = np.arange(-extent, extent, spacing)
    aa, bb = np.meshgrid(a, a)
    local = np.stack([aa.ravel(), bb.ravel(), np.zeros(aa.size)], 1)
    means = local @ rot.as_matrix().T + point
    x, y, z, w = rot.as_quat()
    n = len(means)
    return GaussianArrays(means=means, log_scales=np.log(np.tile([0.8 * spacing, 0.8 * spacing, 0.004], (n, 1))),
                          quats=np.tile([w, x, y, z], (n, 1)), opacity_logits=np.full(n, 4.0),
                          colors=np.full((n, 3), 0.6), prob=np.zeros(n), label=np.ones(n), created_kf=np.zeros(n))


def plane_depth(normal, point):
    """True camera z [H, W] of the plane for the identity camera."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    vv, uu = np.mgrid[0:K.height, 0:K.width]
    rays = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu, float)], -1)
    return (normal @ np.asarray(point)) / (rays @ normal)


def test_surface_depth_of_one_flat_gaussian_is_the_plane_intersection():
    g = plane_map([0.3, -0.2, -1.0], [0.1, 0.0, 2.0], spacing=1.0, extent=0.5)  # one Gaussian
    assert len(g) == 1
    top = np.zeros((K.height, K.width), np.int64)
    top[0, 0] = -1
    depth = surface_depth(g, top, np.eye(4), K)
    truth = plane_depth([0.3, -0.2, -1.0], [0.1, 0.0, 2.0])
    assert depth[0, 0] == 0
    inside = (np.abs(truth - 2.0) < 0.5) & (top >= 0)  # rays within the 3-sigma clamp
    np.testing.assert_allclose(depth[inside], truth[inside], rtol=1e-4)
    np.testing.assert_allclose(surface_depth(g, top, np.eye(4), K, whitening(g)), depth)


def test_surface_depth_beats_blended_centre_depth_on_a_slanted_plane():
    normal, point = [0.0, 0.5, -1.0], [0.0, 0.0, 2.5]  # floor-like slant
    g = plane_map(normal, point)
    truth = plane_depth(normal, point)
    surface = next(render_views(g, [np.eye(4)], K, depth_mode="surface")).depth
    blend = next(render_views(g, [np.eye(4)], K, depth_mode="blend")).depth
    valid = (surface > 0) & (blend > 0)
    assert valid.mean() > 0.9
    err_surface = np.abs(surface - truth)[valid]
    err_blend = np.abs(blend - truth)[valid]
    assert np.median(err_surface) < 0.002
    assert np.median(err_blend) > 5 * np.median(err_surface)


def test_tsdf_of_a_wall_is_the_wall():
    normal, point = [0.2, 0.0, -1.0], [0.0, 0.0, 2.0]
    depth = plane_depth(normal, point).astype(np.float32)
    color = np.full((K.height, K.width, 3), 0.5, np.float32)
    fusion = TSDFFusion(K, voxel=0.02, trunc=0.08, depth_max=10.0)
    fusion.integrate(depth, color, np.eye(4))
    mesh = fusion.mesh()
    n = np.asarray(normal) / np.linalg.norm(normal)
    dist = np.abs(mesh.vertices @ n - n @ point)
    assert len(mesh.faces) > 100 and np.percentile(dist, 99) < 0.005
    np.testing.assert_allclose(mesh.visual.vertex_colors[:, :3], 128, atol=1)


def test_tsdf_mask_and_empty_volume():
    depth = np.full((K.height, K.width), 2.0, np.float32)
    mask = np.zeros_like(depth, bool)
    mask[:, : K.width // 2] = True
    fusion = TSDFFusion(K, voxel=0.02, trunc=0.08, depth_max=10.0)
    fusion.integrate(depth, np.zeros((K.height, K.width, 3), np.uint8), np.eye(4), mask)
    x = fusion.mesh().vertices[:, 0]
    assert x.max() < 0.05  # only the left half (x < 0 in the camera) was fused
    empty = TSDFFusion(K, voxel=0.02, trunc=0.08, depth_max=10.0)
    empty.integrate(depth, np.zeros((K.height, K.width, 3), np.uint8), np.eye(4), np.zeros_like(mask))
    assert empty.frames == 0 and len(empty.mesh().faces) == 0


def test_auto_voxel():
    d = np.zeros((4, 4), np.float32)
    d[0, :3] = [1.0, 2.0, 3.0]
    assert auto_voxel([d], fx=1000.0, fraction=0.01) == 0.02
    assert auto_voxel([d], fx=50.0, fraction=0.01) == 2.0 * 2.0 / 50.0  # two pixel footprints at the median


def test_write_mesh_formats_round_trip(tmp_path):
    box = trimesh.creation.box(extents=[1.0, 2.0, 3.0])
    box.visual.vertex_colors = np.tile([200, 10, 30, 255], (len(box.vertices), 1)).astype(np.uint8)
    paths = write_mesh(box, tmp_path, "box")
    assert [p.name for p in paths] == ["box.ply", "box.obj", "box.glb"]
    for p in paths:
        back = trimesh.load(p, force="mesh")
        assert abs(back.volume - 6.0) < 1e-6, p
        np.testing.assert_array_equal(back.visual.vertex_colors[0, :3], [200, 10, 30])
    assert not list(tmp_path.glob("*.mtl"))


def test_clean_mesh_splits_a_bowtie_drops_degenerate_faces_and_floaters(tmp_path):
    import open3d as o3d

    from dlrecon.export.mesh import clean_mesh

    # two triangles that touch only at vertex 0 (not vertex-manifold), a duplicate of vertex 1 (5),
    # a zero-area face (0, 1, 6 on one line), and a small triangle far away (a floater)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0.2], [0, -1, 0.2], [1, 0, 0], [2, 0, 0],
                  [50, 50, 50], [50.1, 50, 50], [50, 50.1, 50]], float)
    f = np.array([[0, 1, 2], [0, 3, 4], [0, 5, 2], [0, 1, 6], [7, 8, 9]])
    mesh = trimesh.Trimesh(v, f, vertex_colors=np.tile([10, 20, 30, 255], (len(v), 1)), process=False)
    info = clean_mesh(mesh)
    assert len(mesh.faces) == 2 and info["far_fragment_faces"] == 1 and info["split_vertices"] == 1
    assert len(mesh.vertices) == 6  # 0 twice, 1, 2, 3, 4 (5 merged into 1, 6 and the floater gone)
    o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
    assert o3.is_vertex_manifold() and o3.is_edge_manifold()
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], np.tile([10, 20, 30], (6, 1)))
    up = np.diag([1.0, -1.0, -1.0, 1.0])
    paths = write_mesh(mesh, tmp_path, "m", transforms={"glb": up}, comments={"ply": ["dlrecon up opencv"],
                                                                              "obj": ["dlrecon up opencv"]})
    assert b"comment dlrecon up opencv" in paths[0].read_bytes()[:500]
    assert paths[1].read_text().startswith("# dlrecon up opencv")
    glb = trimesh.load(paths[2], force="mesh", process=False)
    np.testing.assert_allclose(np.sort(glb.vertices[:, 1]), np.sort(-mesh.vertices[:, 1]), atol=1e-6)
    assert "vn " in paths[1].read_text() and b"property float nx" in paths[0].read_bytes()[:500]
