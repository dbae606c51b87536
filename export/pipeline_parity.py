"""End-to-end parity: the ONNX runtime pipeline against the torch reference on whole pairs.

Both pipelines run the runtime's steps (``uppnet_runtime.pipeline.Registrar``; the reference with
torch's blocks, ``uppnet.pipeline.register_reference``) on the same pair with the same seed and
options, the final ICP and the place rounds included, and the results are compared: the chosen
submap, the registered flag, and the transforms (translation difference in metres, rotation
difference in degrees).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uppnet_runtime.metrics import rotation_error_deg
from uppnet_runtime.result import RegistrationResult


@dataclass(frozen=True, eq=False)
class PipelineParityCase:
    """One pair to register with both pipelines.

    name: label in the manifest's parity record. map_points (N, 3), query_points (Q, 3) float32.
    use_submaps / use_structured: pipeline options of both runs.
    """

    name: str
    map_points: np.ndarray
    query_points: np.ndarray
    use_submaps: bool = True
    use_structured: bool = True


def default_cases(seed: int = 0, voxel: float = 1.0) -> tuple[PipelineParityCase, ...]:
    """The simulated pair of ``uppnet.data.synthetic_pair(seed)``, query cropped to 30 m, both
    scaled to a model at ``voxel`` (``blocks.scaled_synthetic_pair``)."""
    from uppnet_export.blocks import ExampleSettings, crop_ground_radius, scaled_synthetic_pair, voxel_scale

    map_points, query_points = scaled_synthetic_pair(voxel, seed)
    query = crop_ground_radius(query_points, ExampleSettings().check_radius * voxel_scale(voxel))
    return (PipelineParityCase(name=f"synthetic_pair(seed={seed})", map_points=map_points,
                               query_points=query),)


def compare_results(onnx_result: RegistrationResult, torch_result: RegistrationResult) -> dict:
    """{"same_submaps", "same_registered", "translation_m", "rotation_deg", "onnx_submaps",
    "torch_submaps", "onnx_registered", "torch_registered", "inlier_counts"} of two results."""
    first = np.asarray(onnx_result.transformation, dtype=np.float64)
    second = np.asarray(torch_result.transformation, dtype=np.float64)
    return {
        "same_submaps": int(onnx_result.submap_index) == int(torch_result.submap_index),
        "same_registered": bool(onnx_result.registered) == bool(torch_result.registered),
        "translation_m": float(np.linalg.norm(first[:3, 3] - second[:3, 3])),
        "rotation_deg": float(rotation_error_deg(first[:3, :3], second[:3, :3])),
        "onnx_submaps": int(onnx_result.submap_index),
        "torch_submaps": int(torch_result.submap_index),
        "onnx_registered": bool(onnx_result.registered),
        "torch_registered": bool(torch_result.registered),
        "inlier_counts": [int(onnx_result.inlier_count), int(torch_result.inlier_count)],
    }


def pipeline_parity(model: torch.nn.Module, model_dir: str | Path,
                    cases: tuple[PipelineParityCase, ...] | None = None, seed: int = 0,
                    threads: int | None = 1) -> list[dict]:
    """Register every case with ``Registrar(model_dir)`` and ``register_reference(model)``.

    Returns one ``compare_results`` dict per case, with "pair" = the case name.
    """
    from uppnet.pipeline import register_reference
    from uppnet_runtime.pipeline import Registrar

    cases = default_cases(seed, model.config.geometry.voxel) if cases is None else cases
    registrar = Registrar(model_dir, threads=threads)
    records = []
    for case in cases:
        onnx_result = registrar.register(case.map_points, case.query_points, seed=seed,
                                         use_submaps=case.use_submaps,
                                         use_structured=case.use_structured)
        with torch.no_grad():
            torch_result = register_reference(model, case.map_points, case.query_points,
                                              model.config, seed=seed,
                                              use_submaps=case.use_submaps,
                                              use_structured=case.use_structured)
        records.append({"pair": case.name, **compare_results(onnx_result, torch_result)})
    return records
