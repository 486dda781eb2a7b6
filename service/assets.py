"""What a job's stage may read, and how big it may be: the service's trust boundary for scenes.

Every file a job's stage uses — its layers (sublayers, references, payloads, value clips) and
its other assets (textures, usdz members) — must resolve inside the scene root or the upload
store (DIR/scenes), after symlinks; an asset outside both, or one that does not resolve at all,
gets one message either way (`FORBIDDEN`), so that a job cannot learn which files exist. The
dependency walk is USD's own (`UsdUtils.ComputeAllDependencies`, every asset path anchored to
its layer and resolved through `Ar`); a forbidden layer is dropped from the walk before it is
opened. A usdz member counts as its package file.

The check runs at submit (a 422 naming the layer and the asset path) and again when a worker
opens the stage (the files may have changed since), where it also checks the layers the opened
stage actually composed; while a worker reads a frame, `warpshade.usd.textures` is told to
read only textures inside the roots (`Confinement.allows`). What USD says meanwhile (an
unresolved reference, a composition error) is caught by warpshade's diagnostics capture and
becomes one-line warnings when the stage passes, never Tf's raw text on stderr.

Size: a stage's dependencies (layers + assets) and its composed prims (payloads included,
instances expanded) are bounded (`max_scene_dependencies`, `max_scene_prims`). The prims are
counted by Pcp one prim index at a time before any `Usd.Stage` is opened, stopping at the
limit: a few KB of layers that reference each other can name 10^10 prims.
"""
from __future__ import annotations

import collections
import dataclasses
import os
from pathlib import Path

from pxr import Ar, Pcp, Sdf, Tf, Usd, UsdLux, UsdUtils

from warpshade.errors import SceneError
from warpshade.usd.diagnostics import log as usd_log, usd_diagnostics

FORBIDDEN = "is missing or outside the scene root and the upload store"


@dataclasses.dataclass(frozen=True)
class SceneSize:
    """What the composed stage holds, as far as the limits need it."""

    layers: int           # layers the dependency walk opened
    prims: int            # composed prims, instances expanded
    lights: int           # UsdLux lights among them


@dataclasses.dataclass(frozen=True)
class Confinement:
    """The folders a job's stage may read from, and the size limits of a stage."""

    roots: tuple[Path, ...]
    max_dependencies: int
    max_prims: int
    # Inside a root but never read: the service's own folder (outputs, database) when the
    # scene root holds it; roots[0], the upload store inside it, stays readable.
    excluded: tuple[Path, ...] = ()

    @classmethod
    def of(cls, settings) -> "Confinement":
        """The confinement of a `ServiceSettings`: its upload store, its scene root and its
        further roots (a worker's)."""
        roots = [Path(os.path.realpath(settings.scenes_dir))]
        for root in (settings.scene_root, *settings.more_scene_roots):
            if root is not None:
                roots.append(Path(os.path.realpath(root)))
        return cls(tuple(roots), settings.max_scene_dependencies, settings.max_scene_prims,
                   (Path(os.path.realpath(settings.data_dir)),))

    @classmethod
    def of_job(cls, render: dict, settings) -> "Confinement":
        """The confinement a job was submitted under (its `render["limits"]`, written by the
        API: a worker on another machine need not know the server's folders), else (a job
        queued before the roots travelled with jobs) the worker's own: its upload store and
        `--scene-root`s, never none."""
        limits = render.get("limits", {})
        if "asset_roots" not in limits:
            return cls.of(settings)
        return cls(tuple(Path(p) for p in limits["asset_roots"]),
                   limits["scene_dependencies"], limits["scene_prims"],
                   tuple(Path(p) for p in limits.get("asset_excluded", ())))

    def job_limits(self) -> dict:
        """What `of_job` reads back, as JSON."""
        return {"asset_roots": [str(root) for root in self.roots],
                "asset_excluded": [str(path) for path in self.excluded],
                "scene_dependencies": self.max_dependencies, "scene_prims": self.max_prims}

    def allows(self, resolved: str) -> bool:
        """Whether a resolved asset path (a file, or a package-relative ``pkg.usdz[member]``)
        lies inside one of the roots once symlinks are followed."""
        if not resolved or "\x00" in resolved:
            return False
        outer = resolved
        while Ar.IsPackageRelativePath(outer):
            outer = Ar.SplitPackageRelativePathOuter(outer)[0]
        real = Path(os.path.realpath(outer))
        inside = lambda folder: real == folder or folder in real.parents  # noqa: E731
        if any(map(inside, self.excluded)) and not inside(self.roots[0]):
            return False
        return any(map(inside, self.roots))

    def shown(self, path: str) -> str:
        """A layer's path as a message shows it: relative to the root it lies in."""
        outer = path
        while Ar.IsPackageRelativePath(outer):
            outer = Ar.SplitPackageRelativePathOuter(outer)[0]
        real = Path(os.path.realpath(outer))
        for root in self.roots:
            if root in real.parents:
                return path.replace(outer, str(real.relative_to(root)), 1)
        return path

    def check_dependencies(self, path: str) -> list:
        """Walk the dependencies of the stage whose root layer is `path` (a file inside the
        roots). Returns the layers it opened (a stage opened while they are held reuses them);
        raises SceneError naming the first layer and asset path that resolves outside the
        roots or not at all, or when there are too many layers and assets. USD's messages
        meanwhile are one-line warnings (`_warn`)."""
        with usd_diagnostics() as usd_lines:
            layers = self._walk(path)
        self._warn(path, usd_lines)
        return layers

    def _warn(self, path: str, usd_lines: list[str]) -> None:
        """USD's diagnostics of a check that passed ("Failed to resolve ...", composition
        errors), one line each on warpshade's log (serve's stderr; a worker's attempt log)
        naming the stage, instead of Tf's raw text on stderr. A check that refuses the stage
        raises before this, and its USD messages are dropped: USD warns of a missing file and
        not of a forbidden one, and the refusal says the same of both (`FORBIDDEN`)."""
        for line in usd_lines:
            usd_log.warning("%s: %s", self.shown(path), line)

    def _walk(self, path: str) -> list:
        refused: list[tuple[str, str]] = []

        def visit(layer, info):
            # A pattern (UDIM tiles, clip templates) is checked as the files it expands to.
            paths = (list(info.dependencies) or [info.assetPath]) if info.assetPath else []
            for authored in paths:
                resolved = Ar.GetResolver().Resolve(layer.ComputeAbsolutePath(authored))
                if not self.allows(str(resolved)):
                    refused.append((layer.identifier, authored))
                    return UsdUtils.DependencyInfo()  # never opened, never listed
            return info

        try:
            layers, assets, _unresolved = UsdUtils.ComputeAllDependencies(path, visit)
        except Tf.ErrorException:
            layers, assets = [], []  # a layer cannot be read: opening the stage says why
        if refused:
            layer, authored = refused[0]
            raise SceneError(f"asset @{authored}@ {FORBIDDEN}", layer=self.shown(layer))
        count = len(layers) + len(assets)
        if count > self.max_dependencies:
            raise SceneError(f"uses {count} layers and assets, more than this service's "
                             f"limit of {self.max_dependencies} (max_scene_dependencies)",
                             layer=self.shown(path))
        if layers:
            self._count_prims(layers[0])
        return layers

    def _count_prims(self, root_layer) -> int:
        """The composed prims under `root_layer` (payloads included, every instance expanded),
        counted by composing one prim index at a time with Pcp, breadth first, so that a stage
        whose references multiply (a few KB naming 10^10 prims) is refused at the limit, before
        a `Usd.Stage` composes it all. Raises SceneError past `max_prims`."""
        cache = Pcp.Cache(Pcp.LayerStackIdentifier(root_layer), usd=True)
        queue, count = collections.deque([Sdf.Path.absoluteRootPath]), 0
        while queue:
            path = queue.popleft()
            if path != Sdf.Path.absoluteRootPath:
                cache.RequestPayloads([path], [])
            index, _errors = cache.ComputePrimIndex(path)
            for name in index.ComputePrimChildNames()[0]:
                count += 1
                if count > self.max_prims:
                    raise SceneError(f"composes more than this service's limit of "
                                     f"{self.max_prims} prims (max_scene_prims)",
                                     layer=self.shown(root_layer.identifier))
                queue.append(path.AppendChild(name))
        return count

    def check_stage(self, stage: Usd.Stage) -> tuple[int, int]:
        """The layers an opened stage composed must lie inside the roots, and its prims be
        within the limit. Returns (prims, lights); raises SceneError."""
        for layer in stage.GetUsedLayers():
            if layer.anonymous or layer == stage.GetSessionLayer():
                continue
            if not self.allows(layer.realPath or layer.identifier):
                raise SceneError(f"layer @{layer.identifier}@ {FORBIDDEN}",
                                 layer=self.shown(stage.GetRootLayer().identifier))
        prims = lights = 0
        for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(
                Usd.PrimAllPrimsPredicate)):
            prims += 1
            if prims > self.max_prims:
                raise SceneError(f"composes more than this service's limit of "
                                 f"{self.max_prims} prims (max_scene_prims)",
                                 layer=self.shown(stage.GetRootLayer().identifier))
            if prim.HasAPI(UsdLux.LightAPI):
                lights += 1
        return prims, lights

    def check_scene(self, path: str) -> tuple[SceneSize, Usd.Stage | None]:
        """Both checks of the stage at `path`, as a job's submission runs them: its
        dependencies, then the stage opened and its prims counted. The stage is None when it
        cannot be opened (the worker's frame then fails saying why). Raises SceneError."""
        layers = self.check_dependencies(path)
        with usd_diagnostics() as usd_lines:  # composition errors
            try:
                stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
            except Tf.ErrorException:
                stage = None
        if stage is None:
            self._warn(path, usd_lines)
            return SceneSize(len(layers), 0, 0), None
        prims, lights = self.check_stage(stage)
        self._warn(path, usd_lines)
        return SceneSize(len(layers), prims, lights), stage

