"""The served model in memory, and the tensor layout of a checkpoint version.

A checkpoint version holds `scene_net.safetensors`, `object_net.safetensors`,
`objects.safetensors` (per object `<id>.points`, `<id>.colors`, `<id>.normals`, `<id>.features`)
and `objects.json` (catalogue). This module turns those tensors plus the manifest into a
`ModelBundle` and back; it knows nothing about where the files live (that is `model_store`).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from safetensors.torch import save

from fcgf6d.nets import UNetConfig, build_unet

__all__ = [
    "CHECKPOINT_FILES",
    "FORMAT_VERSION",
    "ModelBundle",
    "ObjectEntry",
    "PreprocessConfig",
    "bundle_files",
    "load_bundle",
    "load_bundle_from_store",
    "manifest_preprocess",
]

FORMAT_VERSION = 1
_ID_TEXT = re.compile(r"-?[0-9]{1,18}")  # an object id written as text (fits int64)
CHECKPOINT_FILES = ("scene_net.safetensors", "object_net.safetensors", "objects.safetensors", "objects.json")


class PreprocessConfig(BaseModel):
    """Preprocessing the service must reuse exactly as training did (stored in the manifest)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_mm: float = Field(5.0, gt=0)
    scene_points: int = Field(20_000, ge=100)
    object_points: int = Field(2_048, ge=16)
    hole_filling: bool = True
    use_rgb: bool = True
    max_depth_mm: float = Field(4_000.0, gt=0)
    normalize_features: bool = Field(False, description="L2-normalise network features (as trained)")
    crop_factor: float | None = Field(
        None, gt=0, description="trained on crops of this x diameter: detections are cropped alike at run time"
    )
    crop_resolution: Literal["full"] = Field(
        "full",
        description="full: a detection crop is voxelised from every depth pixel inside it, as training "
        "voxelises its crops (the older 'sampled' crops are retired: docs/estimator_settings.md)",
    )
    measured_depth: Literal["kept", "smoothed"] = Field(
        "kept",
        description="kept: hole filling fills only pixels without a measurement; smoothed: the "
        "completion also rewrote the measured pixels (5-20 mm toward the camera on noisy depth, and "
        "foreground spread over background at edges), as manifests written before this field were "
        "trained and measured",
    )


@dataclass(frozen=True)
class ObjectEntry:
    """One object of the catalogue with its precomputed object-network features.

    points_mm: (V, 3) float32 model points, mm (one per object voxel).
    colors: (V, 3) float32 in [0, 1].
    normals: (V, 3) float32 unit normals.
    features: (V, F) float32 object-network features, on the bundle's device.
    symmetries_discrete: (K, 4, 4) float64 model-frame symmetry transforms (mm), K may be 0.
    """

    id: int
    name: str
    diameter_mm: float
    symmetric: bool
    points_mm: torch.Tensor
    colors: torch.Tensor
    normals: torch.Tensor
    features: torch.Tensor
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))


@dataclass
class ModelBundle:
    """Everything the estimator needs at run time: the scene network and the object caches."""

    name: str
    version: str
    scene_net: torch.nn.Module
    network: UNetConfig
    preprocess: PreprocessConfig
    objects: dict[int, ObjectEntry]
    device: torch.device
    manifest: dict[str, Any]
    # look_alike_turns per object id, made on first use (0.1-0.3 s an object: not at load).
    _look_alikes: dict[int, np.ndarray] = field(default_factory=dict, init=False, repr=False, compare=False)

    def look_alikes(self, object_id: int) -> np.ndarray:
        """(K, 4, 4) `fcgf6d.look_alikes.look_alike_turns` of an object (none for one declared
        symmetric: its metric already takes its symmetries as equal), computed once."""
        turns = self._look_alikes.get(object_id)
        if turns is None:
            from fcgf6d.look_alikes import look_alike_turns

            entry = self.objects[object_id]
            points = entry.points_mm.cpu().numpy()
            turns = np.zeros((0, 4, 4)) if entry.symmetric else look_alike_turns(points, entry.diameter_mm)
            self._look_alikes[object_id] = turns  # two threads racing compute the same array
        return turns

    def object_by_ref(self, ref: int | str) -> ObjectEntry:
        """Look an object up by id or name; KeyError with the known ids otherwise."""
        # ASCII digits only, bounded: "²".isdigit() is True but int("²") fails, and int() of a
        # 5000-digit string raises ValueError; both are unknown names, not server errors.
        if isinstance(ref, str) and not _ID_TEXT.fullmatch(ref):
            for entry in self.objects.values():
                if entry.name == ref:
                    return entry
            raise KeyError(f"unknown object name {ref[:64]!r}; known: {sorted(e.name for e in self.objects.values())}")
        key = int(ref)
        if key not in self.objects:
            raise KeyError(f"unknown object id {key}; known: {sorted(self.objects)}")
        return self.objects[key]

    def with_confidence(self, section: dict[str, Any]) -> ModelBundle:
        """This bundle with another confidence section (`python -m training.calibrate --json`)
        in its manifest: a calibration tried before it is published. The networks are shared."""
        if not isinstance(section, dict) or "model" not in section:
            raise ValueError("a confidence section is a JSON object with a 'model' (and 'threshold')")
        return dataclasses.replace(self, manifest={**self.manifest, "confidence": section})


def bundle_files(
    scene_net: torch.nn.Module,
    object_net: torch.nn.Module,
    objects: list[ObjectEntry],
) -> dict[str, bytes]:
    """Serialise the networks and the object-feature cache into the checkpoint's files."""
    tensors: dict[str, torch.Tensor] = {}
    catalogue = []
    for entry in objects:
        for key in ("points_mm", "colors", "normals", "features"):
            value = getattr(entry, key).detach().to("cpu", torch.float32).contiguous()
            tensors[f"{entry.id}.{key.removesuffix('_mm')}"] = value
        catalogue.append(
            {
                "id": entry.id,
                "name": entry.name,
                "diameter_mm": float(entry.diameter_mm),
                "symmetric": bool(entry.symmetric),
                "symmetries_discrete": np.asarray(entry.symmetries_discrete, dtype=float).tolist(),
            }
        )

    def state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
        return {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items()}

    return {
        "scene_net.safetensors": save(state(scene_net)),
        "object_net.safetensors": save(state(object_net)),
        "objects.safetensors": save(tensors),
        "objects.json": json.dumps(catalogue, indent=1).encode(),
    }


def manifest_preprocess(manifest: dict[str, Any]) -> PreprocessConfig:
    """The preprocessing a version's metrics were measured with (its manifest's `preprocess`).

    Raises:
        ValueError: a field is invalid (pydantic.ValidationError), or the checkpoint asks for
            retired 'sampled' crops.
    """
    pre_fields = dict(manifest["preprocess"])
    # Manifests older than `crop_resolution` were measured (and their confidence calibrated) on
    # crops of the frame's sample, which this version no longer cuts: refuse them by name rather
    # than serve them unlike their recorded metrics.
    if pre_fields.get("crop_factor") is not None and pre_fields.get("crop_resolution", "sampled") == "sampled":
        raise ValueError(
            "this checkpoint was measured on 'sampled' detection crops, retired in this version "
            "(docs/estimator_settings.md, 'Retired'): serve it with an older release or retrain it"
        )
    # ... and, older than `measured_depth`, on depth whose measured pixels the hole filling moved.
    pre_fields.setdefault("measured_depth", "smoothed")
    return PreprocessConfig.model_validate(pre_fields)


def load_bundle(
    manifest: dict[str, Any],
    scene_state: dict[str, torch.Tensor],
    object_tensors: dict[str, torch.Tensor],
    catalogue: list[dict[str, Any]],
    device: torch.device | str,
) -> ModelBundle:
    """Build the served model from a verified version's manifest and tensors.

    Raises:
        ValueError: the manifest's format version is unknown, or tensors do not match the
            network the manifest describes (reported with the offending keys).
    """
    device = torch.device(device)
    if not isinstance(catalogue, list):
        raise ValueError(f"objects.json must be a list of objects, got {type(catalogue).__name__}")
    fmt = manifest.get("checkpoint_format", FORMAT_VERSION)
    if fmt != FORMAT_VERSION:
        raise ValueError(f"checkpoint format {fmt} is not supported by this code (supports {FORMAT_VERSION})")
    network = UNetConfig.model_validate(manifest["network"])
    preprocess = manifest_preprocess(manifest)
    scene_net = build_unet(network)
    missing, unexpected = scene_net.load_state_dict(scene_state, strict=False)
    if missing or unexpected:
        raise ValueError(f"scene network weights do not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    scene_net.to(device).eval()
    objects: dict[int, ObjectEntry] = {}
    for item in catalogue:
        oid = int(item["id"])
        try:
            parts = {k: object_tensors[f"{oid}.{k}"].to(device, torch.float32) for k in ("points", "colors", "normals", "features")}
        except KeyError as exc:
            raise ValueError(f"objects.safetensors lacks {exc.args[0]!r} for object {oid}") from None
        objects[oid] = ObjectEntry(
            id=oid,
            name=str(item["name"]),
            diameter_mm=float(item["diameter_mm"]),
            symmetric=bool(item["symmetric"]),
            points_mm=parts["points"],
            colors=parts["colors"],
            normals=parts["normals"],
            features=parts["features"],
            symmetries_discrete=np.asarray(item.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4),
        )
    return ModelBundle(
        name=str(manifest["name"]),
        version=str(manifest["version"]),
        scene_net=scene_net,
        network=network,
        preprocess=preprocess,
        objects=objects,
        device=device,
        manifest=manifest,
    )


class VersionStore(Protocol):
    """What `load_bundle_from_store` needs of a model store (`model_store.ModelStore` is one).

    A Protocol, not an import: this core package does not depend on the store. What `resolve`
    returns (a `model_store.ResolvedVersion`) is handed back to the other three as the ref.
    """

    def resolve(self, ref: Any) -> Any: ...

    def verify(self, ref: Any) -> dict[str, Any]: ...

    def load_tensors(self, ref: Any, filename: str, device: torch.device | str = ..., *, verify: bool = ...) -> dict[str, torch.Tensor]: ...

    def read_json(self, ref: Any, filename: str, *, verify: bool = ...) -> Any: ...


def load_bundle_from_store(store: VersionStore, ref: Any, device: torch.device | str = "cpu") -> ModelBundle:
    """Verify a model-store version, then build its bundle on `device`.

    `store` is a `VersionStore` (a `model_store.ModelStore`, or any object with its four
    methods); `ref` a reference string or an already resolved version. Resolving once means an
    alias moving meanwhile cannot mix two versions' files; the files are hashed once, by verify.
    """
    resolved = store.resolve(ref)
    manifest = store.verify(resolved)
    return load_bundle(
        manifest,
        store.load_tensors(resolved, "scene_net.safetensors", "cpu", verify=False),
        store.load_tensors(resolved, "objects.safetensors", "cpu", verify=False),
        store.read_json(resolved, "objects.json", verify=False),
        device,
    )
