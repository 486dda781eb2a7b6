"""UsdSkel: skinned meshes posed at the render time as UsdSkel itself poses them, so that a
skinned mesh renders as its `UsdSkel.BakeSkinning` bake does (docs/contract.md, "Skinned
meshes").

Per SkelRoot, `UsdSkel.Cache` finds the skeleton bindings; per skinned mesh, its
`SkinningQuery`: blend shapes first (`BlendShapeQuery`, with the animation's weights), then
linear blend skinning of the points (`ComputeSkinnedPoints`, in skeleton space) and of a vertex
`normals` attribute (`SkinNormalsLBS`), both then taken into the mesh's own space by
skel-to-world · inverse(mesh-to-world), as the bake writes them. A rigidly deformed mesh
(constant influences, no blend shapes) moves by its skinned transform instead, as the bake
does.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

# Skinning looks through instance proxies, as the walk does.
PREDICATE = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)


@dataclasses.dataclass
class Posed:
    """A skinned mesh at the render time: its local-to-world matrix (column convention) and,
    unless it is rigidly deformed, its points and vertex normals in its own space."""

    world_from_object: np.ndarray
    points: np.ndarray | None = None   # (P, 3) float32, as the bake stores them
    normals: np.ndarray | None = None  # (P, 3) float32: the skinned `normals` attribute


class Skinning:
    """The skinned meshes under the SkelRoots the walk met, at one time."""

    def __init__(self, time, xforms: UsdGeom.XformCache, diag):
        self.time, self.xforms, self.diag = time, xforms, diag
        self.cache = UsdSkel.Cache()
        self._targets: dict[str, tuple] = {}  # mesh path → (skeleton query, skinning query)

    def add_root(self, prim) -> None:
        """Find the skinned meshes under a UsdSkel.Root prim."""
        root = UsdSkel.Root(prim)
        self.cache.Populate(root, PREDICATE)
        for binding in self.cache.ComputeSkelBindings(root, PREDICATE):
            skeleton = self.cache.GetSkelQuery(binding.GetSkeleton())
            for target in binding.GetSkinningTargets():
                self._targets[str(target.GetPrim().GetPath())] = (skeleton, target)

    def pose(self, prim, world_from_mesh: np.ndarray) -> Posed | None:
        """The mesh posed by its skeleton, or None when it is not skinned (or UsdSkel cannot
        pose it: warned, it renders as authored)."""
        found = self._targets.get(str(prim.GetPath()))
        if found is None or not prim.IsA(UsdGeom.Mesh):
            return None
        skeleton, target = found
        path = str(prim.GetPath())
        xforms = skeleton.ComputeSkinningTransforms(self.time)
        skel_to_world = self.xforms.GetLocalToWorldTransform(skeleton.GetPrim())
        if xforms is None:
            self.diag.warn("skinned meshes whose skeleton cannot be posed render as authored",
                           path)
            return None
        if target.IsRigidlyDeformed() and not target.HasBlendShapes():
            moved = target.ComputeSkinnedTransform(xforms, self.time)
            if moved is None:
                self.diag.warn("skinned meshes UsdSkel cannot pose render as authored", path)
                return None
            return Posed(world_from_object=np.array(moved * skel_to_world, np.float64).T)
        mesh = UsdGeom.Mesh(prim)
        points = mesh.GetPointsAttr().Get(self.time)
        if points is None:
            return None
        points = Vt.Vec3fArray(points)
        if target.HasBlendShapes():
            self._blend(skeleton, target, points)
        if not target.ComputeSkinnedPoints(xforms, points, self.time):
            self.diag.warn("skinned meshes UsdSkel cannot pose render as authored", path)
            return None
        # Skinned points are in skeleton space; the mesh's own space is what the bake writes.
        mesh_from_skel = np.array(skel_to_world * Gf.Matrix4d(world_from_mesh.T).GetInverse(),
                                  np.float64)  # row convention
        posed = np.asarray(points, np.float64) @ mesh_from_skel[:3, :3] + mesh_from_skel[3, :3]
        return Posed(world_from_object=world_from_mesh, points=posed.astype(np.float32),
                     normals=self._normals(mesh, target, xforms, mesh_from_skel, path))

    def _blend(self, skeleton, target, points) -> None:
        """Blend shapes, in place, with the animation's weights at the render time."""
        anim = skeleton.GetAnimQuery()
        weights = anim.ComputeBlendShapeWeights(self.time) if anim else None
        if weights is None:
            return
        mapper = target.GetBlendShapeMapper()
        if mapper is not None and not mapper.IsNull():
            weights = mapper.Remap(weights)
        shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(target.GetPrim()))
        sub_weights, shape_indices, sub_indices = shapes.ComputeSubShapeWeights(weights)
        shapes.ComputeDeformedPoints(sub_weights, shape_indices, sub_indices,
                                     shapes.ComputeBlendShapePointIndices(),
                                     shapes.ComputeSubShapePointOffsets(), points)

    def _normals(self, mesh, target, xforms, mesh_from_skel, path):
        """The `normals` attribute skinned as the bake skins it (vertex or varying), or None.
        primvars:normals, which the bake leaves as authored, stay as authored (warned)."""
        if mesh.GetPrim().HasAttribute("primvars:normals") and \
                UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals").HasAuthoredValue():
            self.diag.warn("primvars:normals of skinned meshes stay as authored (in the bind "
                           "pose), as UsdSkel.BakeSkinning leaves them", path)
            return None
        attr = mesh.GetNormalsAttr()
        if not attr.HasAuthoredValue():
            return None
        if mesh.GetNormalsInterpolation() not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
            self.diag.warn("normals of skinned meshes that are not per vertex stay as authored",
                           path)
            return None
        normals = attr.Get(self.time)
        indices, weights = target.ComputeJointInfluences(self.time)
        mapper = target.GetJointMapper()
        if mapper is not None and not mapper.IsNull():
            xforms = mapper.RemapTransforms(xforms)
        inverse_transposes = Vt.Matrix3dArray(
            [x.ExtractRotationMatrix().GetInverse().GetTranspose() for x in xforms])
        bind = target.GetGeomBindTransform(self.time).ExtractRotationMatrix()
        normals = Vt.Vec3fArray(normals)
        if not UsdSkel.SkinNormalsLBS(bind.GetInverse().GetTranspose(), inverse_transposes,
                                      indices, weights, target.GetNumInfluencesPerComponent(),
                                      normals):
            return None
        normal_from_skel = np.linalg.inv(mesh_from_skel[:3, :3]).T
        return (np.asarray(normals, np.float64) @ normal_from_skel).astype(np.float32)
