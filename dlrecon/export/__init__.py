"""Files other tools open: 3DGS PLY, meshes, EXR maps, a COLMAP model, TUM trajectories, the HTML report.

Import the submodules (`dlrecon.export.ply`, `.mesh`, `.colmap`, `.exr`, `.frame`, `.report`, `.viewer`): `mesh`
pulls in Open3D, which takes seconds to import, so nothing is imported here.
"""
