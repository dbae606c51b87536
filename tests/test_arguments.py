"""uppnet-infer's options: vector values that begin with a minus sign, and the one-to-one map of
the options onto the RuntimeConfig."""

from __future__ import annotations

import numpy as np
import pytest

from uppnet_runtime.cli import build_parser, runtime_config
from uppnet_runtime.search import SearchPolicy


def test_vector_options_take_values_that_begin_with_a_minus_sign():
    args = build_parser().parse_args(["map.ply", "scan.bin", "--sensor-origin", "-3.2,18.6,0",
                                      "--gravity", "-0.1,0.2,-9.8", "--seed", "-4"])
    assert args.sensor_origin == (-3.2, 18.6, 0.0)
    np.testing.assert_array_equal(args.gravity, [-0.1, 0.2, -9.8])
    assert args.seed == -4 and args.scans[0].name == "scan.bin"
    written_with_equals = build_parser().parse_args(["m", "s", "--gravity=-1,0,0"])
    np.testing.assert_array_equal(written_with_equals.gravity, [-1.0, 0.0, 0.0])


def test_a_bad_vector_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as stopped:
        build_parser().parse_args(["m", "s", "--gravity", "-1,0"])
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "gx,gy,gz" in err and "\n" not in err


def test_the_options_map_onto_the_runtime_config():
    args = build_parser().parse_args(["m", "s", "--topk", "2", "--first-submaps", "3",
                                      "--max-submaps", "5", "--stop-confidence", "0.8",
                                      "--no-structured", "--no-refine", "--seed", "7",
                                      "--min-confidence", "0.6", "--assume-upright",
                                      "--proposal", "learned"])
    settings = runtime_config(args)
    assert settings.search == SearchPolicy(first=3, max_submaps=5, stop_confidence=0.8, topk=2,
                                           use_structured=False, seed=7)
    assert settings.places is None and not settings.refinement.enabled
    assert settings.verification.min_confidence == 0.6 and not settings.geometry.level
    defaults = runtime_config(build_parser().parse_args(["m", "s"]))
    assert defaults.search == SearchPolicy() and defaults.places is not None
    assert defaults.refinement.enabled and defaults.geometry.level


def test_max_tilt_is_a_levelling_prior_recorded_by_the_map_side(tmp_path):
    from uppnet_runtime.errors import UppnetError
    from uppnet_runtime.local_frame import LevellingCriteria, levelling_key
    from uppnet_runtime.map_cache import load_map_cache

    settings = runtime_config(build_parser().parse_args(["m", "s", "--max-tilt", "40"]))
    assert settings.geometry.level == LevellingCriteria(max_tilt_deg=40.0)
    with pytest.raises(UppnetError, match="--assume-upright"):
        runtime_config(build_parser().parse_args(["m", "s", "--max-tilt", "40", "--assume-upright"]))
    assert [levelling_key(v) for v in (True, False, settings.geometry.level, LevellingCriteria())] == \
        ["plane", "off", "plane, max tilt 40 deg", "plane"]
    # a map cache keeps the key through save / load; one written as a bool (before the prior) reads
    # as "plane"
    from uppnet_runtime.model_location import default_model_dir
    from uppnet_runtime.pipeline import Registrar

    registrar = Registrar(default_model_dir(), threads=1)
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-30, 30, (4000, 2)), rng.normal(0, 0.05, 4000)])
    poles = np.column_stack([rng.uniform(-30, 30, (40, 2)).repeat(50, 0), np.tile(np.linspace(0, 5, 50), 40)])
    cache = registrar.index_map(np.vstack([ground, poles]), level=settings.geometry.level)
    assert cache.levelled == "plane, max tilt 40 deg"
    path = cache.save(tmp_path / "map.npz")
    assert load_map_cache(path).levelled == "plane, max tilt 40 deg"
    assert levelling_key(np.array(True).item()) == "plane"
