"""Closed meshes of a cloud's objects (``lvlgpu mesh``): cleaning, the table, screened Poisson
(Open3D, the ``mesh`` extra, imported only when a mesh is made), cut and capped on the table."""

from lvlgpu.mesh.reconstruct import MeshPiece, MeshResult, MeshSettings, mesh_cloud

__all__ = ["MeshPiece", "MeshResult", "MeshSettings", "mesh_cloud"]
