"""`uppnet-export CKPT [--out DIR] [--force] [--precision int8|fp16]`: a training checkpoint ->
a model folder; `uppnet-export MODEL_DIR --precision int8|fp16`: another precision's graphs
added to an existing model folder (``uppnet_export.precision``: calibrated on a simulated pair
and any ``--calibration-pair MAP SCAN``, checked on another simulated pair; a block keeps its
float32 graph unless the converted one is close and faster); `uppnet-export MODEL_DIR
--runtime-defaults FILE.json`: the search, place and decision settings the model was measured
with ({section: {field: value}}, ``uppnet_runtime.settings.with_model_defaults``) recorded in
the folder as ``runtime.json``, which every Registrar of the folder starts from.

The model folder (default ``models/<checkpoint file stem>`` under the current directory) holds
``manifest.json`` and one ONNX graph per learned block. Every block and the whole pipeline are
checked against torch before anything is written (uppnet_export.model_export); a failed check,
an existing folder without ``--force`` or a bad checkpoint print one ``error:`` line and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uppnet_runtime.errors import UppnetError, run_command
from uppnet_runtime.manifest import sha256_file

EXIT_OK = 0


def default_out_dir(checkpoint: Path) -> Path:
    """``models/<checkpoint stem>`` relative to the current directory."""
    return Path("models") / checkpoint.stem


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uppnet-export",
        description="Export a trained UPPNet checkpoint to a model folder of ONNX graphs and a "
                    "manifest, after checking onnxruntime against torch.")
    parser.add_argument("checkpoint", type=Path,
                        help="training checkpoint (.pt), or a model folder to add --precision to")
    parser.add_argument("--out", type=Path, default=None,
                        help="model folder to write (default: models/<checkpoint stem>)")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing model folder")
    parser.add_argument("--max-abs", type=float, default=None,
                        help="largest accepted per-block absolute difference (default 1e-4)")
    parser.add_argument("--max-rel", type=float, default=None,
                        help="largest accepted per-block relative difference (default 1e-4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the check inputs")
    parser.add_argument("--precision", choices=("int8", "fp16"), default=None,
                        help="also make the graphs of this precision (kept per block where "
                             "measured close and faster than float32)")
    parser.add_argument("--calibration-pair", nargs=2, action="append", default=[],
                        metavar=("MAP", "SCAN"), type=Path,
                        help="a map and a scan (model units) to calibrate --precision on, besides "
                             "the simulated pair (repeatable)")
    parser.add_argument("--threads", type=int, default=2,
                        help="threads of the --precision timings (default 2)")
    parser.add_argument("--runtime-defaults", type=Path, default=None, metavar="FILE.json",
                        help="with a model folder: record these runtime settings ({section: "
                             "{field: value}} of search, places, verification) as the model's "
                             "defaults (runtime.json)")
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(_run, build_parser().parse_args(argv))


def _run(args: argparse.Namespace) -> int:
    if args.checkpoint.is_dir():
        if args.precision is None and args.runtime_defaults is None:
            raise UppnetError("a model folder is given: pass --precision to add graphs to it or "
                              "--runtime-defaults (or give a checkpoint file to export)",
                              args.checkpoint)
        if args.runtime_defaults is not None:
            _set_runtime_defaults(args.checkpoint, args.runtime_defaults)
        return 0 if args.precision is None else _add_precision(args.checkpoint, args)
    if args.runtime_defaults is not None:
        raise UppnetError("--runtime-defaults takes a model folder, not a checkpoint",
                          args.checkpoint)
    code = _export(args)
    if args.precision is not None:
        out_dir = args.out if args.out is not None else default_out_dir(args.checkpoint)
        return _add_precision(out_dir, args)
    return code


def _set_runtime_defaults(model_dir: Path, path: Path) -> None:
    """Check ``path``'s settings against the runtime's sections and record them in the folder."""
    import json

    from uppnet_runtime.manifest import load_model_dir
    from uppnet_runtime.settings import RuntimeConfig, with_model_defaults

    if not path.is_file():
        raise UppnetError("runtime defaults file not found", path)
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UppnetError("runtime defaults are not valid JSON", path) from None
    settings = with_model_defaults(RuntimeConfig(), values, path)
    manifest = load_model_dir(model_dir).with_runtime_defaults(values)
    manifest.save(model_dir)
    print(f"runtime defaults of {model_dir}: {json.dumps(values)} (search {settings.search})")


def _precision_pairs(args: argparse.Namespace, voxel: float):
    """(calibration pairs, check pairs) of --precision: the simulated pairs of seeds seed + 1
    (calibration) and seed + 2 (check), scaled to the model's ``voxel``, and every
    --calibration-pair."""
    from uppnet_export.blocks import scaled_synthetic_pair
    from uppnet_export.precision import CloudPair
    from uppnet_runtime.io import read_point_cloud

    def simulated(seed: int) -> CloudPair:
        map_points, scan_points = scaled_synthetic_pair(voxel, seed)
        return CloudPair(f"synthetic_pair(seed={seed})", map_points, scan_points)

    given = [CloudPair(f"{map_path.name} + {scan_path.name}", read_point_cloud(map_path),
                       read_point_cloud(scan_path)) for map_path, scan_path in args.calibration_pair]
    return [simulated(args.seed + 1), *given], [simulated(args.seed + 2)]


def _add_precision(model_dir: Path, args: argparse.Namespace) -> int:
    from uppnet_export.precision import PrecisionCriteria, add_precision, check_can_add

    from uppnet_runtime.manifest import load_model_dir

    check_can_add(model_dir, args.precision, args.force)
    voxel = load_model_dir(model_dir, verify_hashes=False).config.geometry.voxel
    calibration, check = _precision_pairs(args, voxel)
    record = add_precision(model_dir, args.precision, calibration, check,
                           PrecisionCriteria(threads=args.threads), force=args.force,
                           progress=print)
    kept = [name for name, block in record["blocks"].items() if block["kept"]]
    print(f"{args.precision}: {len(kept)} of {len(record['blocks'])} blocks replaced "
          f"({', '.join(kept) or 'none'}); written into {model_dir / 'manifest.json'}")
    for row in record["pipeline"]:
        print(f"pipeline on {row['pair']}: float32 registered {row['float32_registered']}, "
              f"{args.precision} registered {row[f'{args.precision}_registered']}, "
              f"translation {row['translation_m']:.3g} m, rotation {row['rotation_deg']:.3g} deg")
    return EXIT_OK


def _export(args: argparse.Namespace) -> int:
    # torch and the model are imported here so that `--help` and argument errors stay fast.
    import dataclasses

    import torch

    from uppnet.checkpoint import load_model_from_checkpoint
    from uppnet_export.model_export import ParityCriteria, export_model

    checkpoint_path: Path = args.checkpoint
    out_dir = args.out if args.out is not None else default_out_dir(checkpoint_path)
    if out_dir.exists() and not args.force:
        raise UppnetError("model folder already exists (pass --force to replace it)", out_dir)
    if out_dir.exists() and checkpoint_path.resolve().is_relative_to(out_dir.resolve()):
        raise UppnetError("the checkpoint lies inside the model folder that would be replaced",
                          checkpoint_path)
    model, _config, _payload = load_model_from_checkpoint(checkpoint_path)
    criteria = ParityCriteria()
    if args.max_abs is not None:
        criteria = dataclasses.replace(criteria, block_max_abs=args.max_abs)
    if args.max_rel is not None:
        criteria = dataclasses.replace(criteria, block_max_rel=args.max_rel)
    checkpoint = {"file": checkpoint_path.name, "sha256": sha256_file(checkpoint_path)}
    torch.manual_seed(args.seed)
    manifest = export_model(model, out_dir, checkpoint, criteria=criteria, force=args.force,
                            seed=args.seed)
    worst_abs = max(p["max_abs"] for p in manifest.parity["blocks"].values())
    worst_rel = max(p["max_rel"] for p in manifest.parity["blocks"].values())
    print(f"wrote {out_dir} ({len(manifest.graphs)} graphs, opset {manifest.opset})")
    print(f"block parity: max abs {worst_abs:.2e}, max rel {worst_rel:.2e}")
    for case in manifest.parity["pipeline"]:
        print(f"pipeline parity on {case['pair']}: translation {case['translation_m']:.2e} m, "
              f"rotation {case['rotation_deg']:.2e} deg, same submaps {case['same_submaps']}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
