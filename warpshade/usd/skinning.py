"""UsdSkel: skinned meshes posed at the render time as UsdSkel itself poses them, so that a
skinned mesh renders as its `UsdSkel.BakeSkinning` bake does (docs/contract.md, "Skinned
meshes").

Per SkelRoot, `UsdSkel.Cache` finds the skeleton bindings; per skinned mesh, its
`SkinningQuery`: blend shapes first (`BlendShapeQuery`, with the animation's weights), then
linear blend skinning of the points (`ComputeSkinnedPoints`, in skeleton space) and of the
authored normals (`SkinNormalsLBS`; primvars:normals too, which the bake leaves as authored),
both then taken into the mesh's own space by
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
# Normal interpolations skinned (the others stay as authored).
SKINNED_NORMALS = (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying, UsdGeom.Tokens.faceVarying)


@dataclasses.dataclass
class Posed:
    """A skinned mesh at the render time: its local-to-world matrix (column convention) and,
    unless it is rigidly deformed, its points and vertex normals in its own space."""

    world_from_object: np.ndarray
    points: np.ndarray | None = None   # (P, 3) float32, as the bake stores them
    normals: np.ndarray | None = None  # (N, 3) float32: the skinned authored normals


class Skinning:
    """The skinned meshes under the SkelRoots the walk met, at one time."""

    def __init__(self, time, xforms: UsdGeom.XformCache, diag):
        self.time, self.xforms, self.diag = time, xforms, diag
        self.cache = UsdSkel.Cache()
        self._targets: dict[str, tuple] = {}  # mesh path → (skeleton query, skinning query)
        self._roots: set[str] = set()

    def add_root(self, prim) -> None:
        """Find the skinned meshes under a UsdSkel.Root prim (once per root)."""
        if str(prim.GetPath()) in self._roots:
            return
        self._roots.add(str(prim.GetPath()))
        root = UsdSkel.Root(prim)
        self.cache.Populate(root, PREDICATE)
        for binding in self.cache.ComputeSkelBindings(root, PREDICATE):
            skeleton = self.cache.GetSkelQuery(binding.GetSkeleton())
            for target in binding.GetSkinningTargets():
                self._targets[str(target.GetPrim().GetPath())] = (skeleton, target)

    def pose(self, prim, world_from_mesh: np.ndarray) -> Posed | None:
        """The mesh posed by its skeleton, or None when it is not skinned (or UsdSkel cannot
        pose it: warned, it renders as authored). Its SkelRoot is found above it when the walk
        did not meet it (a PointInstancer's prototype drawn by two levels)."""
        if not prim.IsA(UsdGeom.Mesh):
            return None
        path = str(prim.GetPath())
        if path not in self._targets and prim.HasAPI(UsdSkel.BindingAPI):
            root = UsdSkel.Root.Find(prim)
            if root:
                self.add_root(root.GetPrim())
        found = self._targets.get(path)
        if found is None:
            return None
        skeleton, target = found
        xforms = skeleton.ComputeSkinningTransforms(self.time)
        skel_to_world = self.xforms.GetLocalToWorldTransform(
            _placed_skeleton(skeleton.GetPrim(), prim))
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
        """The mesh's authored normals (primvars:normals, else the `normals` attribute: the
        ones the mesh reader uses) skinned by linear blend skinning (`SkinNormalsLBS`), as the
        bake skins the attribute: per vertex or varying with each point's influences, per
        face-vertex with the influences of the corner's point. Flattened (primvar indices
        applied), in the mesh's own space; None without authored normals. Constant and
        uniform normals stay as authored (warned)."""
        primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
        if primvar and primvar.HasAuthoredValue():
            normals, interpolation = primvar.ComputeFlattened(self.time), \
                primvar.GetInterpolation()
        elif mesh.GetNormalsAttr().HasAuthoredValue():
            normals, interpolation = mesh.GetNormalsAttr().Get(self.time), \
                mesh.GetNormalsInterpolation()
        else:
            return None
        if normals is None or interpolation not in SKINNED_NORMALS:
            self.diag.warn("normals of skinned meshes that are constant or uniform stay as "
                           "authored", path)
            return None
        indices, weights = target.ComputeJointInfluences(self.time)
        per_point = target.GetNumInfluencesPerComponent()
        if target.IsRigidlyDeformed():  # one set of influences for every point
            count = len(mesh.GetPointsAttr().Get(self.time) or [])
            indices, weights = (np.tile(np.asarray(a), count) for a in (indices, weights))
        if interpolation == UsdGeom.Tokens.faceVarying:
            corner_points = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(self.time), np.int64)
            indices, weights = (np.asarray(a).reshape(-1, per_point)[corner_points].ravel()
                                for a in (indices, weights))
        indices, weights = Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)), \
            Vt.FloatArray.FromNumpy(np.asarray(weights, np.float32))
        mapper = target.GetJointMapper()
        if mapper is not None and not mapper.IsNull():
            xforms = mapper.RemapTransforms(xforms)
        inverse_transposes = Vt.Matrix3dArray(
            [x.ExtractRotationMatrix().GetInverse().GetTranspose() for x in xforms])
        bind = target.GetGeomBindTransform(self.time).ExtractRotationMatrix()
        normals = Vt.Vec3fArray(normals)
        if len(indices) != len(normals) * per_point or not UsdSkel.SkinNormalsLBS(
                bind.GetInverse().GetTranspose(), inverse_transposes, indices, weights,
                per_point, normals):
            self.diag.warn("normals of skinned meshes UsdSkel cannot skin stay as authored",
                           path)
            return None
        normal_from_skel = np.linalg.inv(mesh_from_skel[:3, :3]).T
        return (np.asarray(normals, np.float64) @ normal_from_skel).astype(np.float32)


def _placed_skeleton(skeleton, mesh):
    """The skeleton prim where it is placed in the world. Inside a native instance UsdSkel
    answers its prototype's skeleton (placed in the prototype, not the world); the mesh's
    instance proxy names the instance whose proxy of that skeleton is placed."""
    if not skeleton.IsInPrototype() or not mesh.IsInstanceProxy():
        return skeleton
    prim = mesh.GetParent()
    while prim and not (prim.IsInstance()
                        and skeleton.GetPath().HasPrefix(prim.GetPrototype().GetPath())):
        prim = prim.GetParent()
    if not prim:
        return skeleton
    return prim.GetStage().GetPrimAtPath(prim.GetPath().AppendPath(
        skeleton.GetPath().MakeRelativePath(prim.GetPrototype().GetPath())))
