"""Semantic labels for the `semantic` AOV (docs/contract.md, "AOVs"): each rendered gprim's
UsdSemantics.LabelsAPI label in one taxonomy, inherited down the hierarchy.

A gprim takes the labels of the nearest prim, itself or an ancestor, that has
`LabelsAPI:<taxonomy>` applied with a non-empty `semantics:labels:<taxonomy>`; of several labels
there the first (warned). Instances: a PointInstancer's prototypes lie under the instancer, so
they inherit its labels and their own; a natively instanced mesh traced on two levels takes the
labels of its first instance's proxy (instances of one prototype that disagree are warned
about). The table's index of a label is its place in the sorted labels of the frame.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Semantics:
    """taxonomy; labels: the sorted labels of the rendered gprims (index → label); prim_label
    (P,) int32: for each entry of `Scene.prim_paths`, its label's index, −1 for none."""

    taxonomy: str
    labels: tuple[str, ...]
    prim_label: np.ndarray

    def of_prims(self, prim_ids: np.ndarray) -> np.ndarray:
        """The label index of each primId (float32, as the id AOVs; −1 on misses)."""
        ids = np.asarray(prim_ids).astype(np.int64)
        table = np.append(self.prim_label, -1).astype(np.float32)  # index −1 → −1
        return table[np.where(ids >= 0, ids, len(self.prim_label))]


class SemanticLabels:
    """Collects the label of each prim index during the walk (`note`), then `build`s the
    `Semantics` table; reads nothing (and builds None) when the settings do not ask for the
    semantic AOV."""

    def __init__(self, settings, time, diag):
        self.enabled = "semantic" in settings.aovs
        self.taxonomy, self._time, self._diag = settings.semantic_taxonomy, time, diag
        self._nearest: dict[str, str | None] = {}  # prim path → its inherited label
        self._labels: dict[int, str | None] = {}   # prim index → label

    def label(self, prim) -> str | None:
        """The first label of the nearest labelled prim, `prim` itself or an ancestor."""
        from pxr import UsdSemantics  # only for a render that asks for the semantic AOV

        path = str(prim.GetPath())
        if path not in self._nearest:
            own = None
            if prim.HasAPI(UsdSemantics.LabelsAPI, self.taxonomy):
                labels = UsdSemantics.LabelsAPI(prim, self.taxonomy).GetLabelsAttr() \
                    .Get(self._time) or []
                if len(labels) > 1:
                    self._diag.warn("prims with several semantic labels give their first",
                                    f"{path} ({', '.join(labels)})")
                own = str(labels[0]) if len(labels) else None
            parent = prim.GetParent()
            if own is None and parent and not parent.IsPseudoRoot():
                own = self.label(parent)
            self._nearest[path] = own
        return self._nearest[path]

    def note(self, index: int, prim) -> None:
        """Prim index `index` (`Scene.prim_paths`) is drawn as `prim` (the gprim, or an instance
        proxy of it)."""
        if not self.enabled:
            return
        label = self.label(prim)
        if index not in self._labels:
            self._labels[index] = label
        elif self._labels[index] != label:
            self._diag.warn("instances of one prototype with different semantic labels take "
                            "the first instance's", str(prim.GetPath()))

    def build(self, count: int) -> Semantics | None:
        if not self.enabled:
            return None
        labels = tuple(sorted({v for v in self._labels.values() if v is not None}))
        index = {label: k for k, label in enumerate(labels)}
        prim_label = np.full(count, -1, np.int32)
        for prim, label in self._labels.items():
            if label is not None:
                prim_label[prim] = index[label]
        return Semantics(self.taxonomy, labels, prim_label)
