"""A model folder's runtime defaults (``runtime.json``): recorded by ``uppnet-export MODEL_DIR
--runtime-defaults``, hash-checked by the manifest, the start of every Registrar of the folder,
and below the options a user gives."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from uppnet_runtime.cli import build_parser, runtime_config
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import RUNTIME_NAME, load_model_dir
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.settings import RuntimeConfig, with_model_defaults

MODEL = Path(__file__).resolve().parents[1] / "models" / "uppnet-default"
DEFAULTS = {"search": {"stop_confidence": 0.0, "max_submaps": 3},
            "places": {"pose_hypotheses": 0}}


@pytest.fixture
def model_with_defaults(tmp_path: Path) -> Path:
    from uppnet_export.cli import main as export_main

    folder = tmp_path / "model"
    shutil.copytree(MODEL, folder)
    settings = tmp_path / "defaults.json"
    settings.write_text(json.dumps(DEFAULTS))
    assert export_main([str(folder), "--runtime-defaults", str(settings)]) == 0
    return folder


def test_the_folder_records_its_defaults_and_every_registrar_starts_from_them(model_with_defaults):
    manifest = load_model_dir(model_with_defaults)
    assert manifest.runtime_defaults == DEFAULTS
    assert json.loads((model_with_defaults / RUNTIME_NAME).read_text()) == DEFAULTS
    registrar = Registrar(model_with_defaults, threads=1)
    assert (registrar.search.max_submaps, registrar.search.stop_confidence) == (3, 0.0)
    assert registrar.search.first == SearchPolicy().first          # a field it does not name
    assert registrar.places.pose_hypotheses == 0
    assert registrar.model_settings.search == registrar.search
    # settings given explicitly are used as they are
    assert Registrar(model_with_defaults, RuntimeConfig(), threads=1).search == SearchPolicy()
    # a folder without the file: the plain defaults
    assert Registrar(MODEL, threads=1).search == SearchPolicy()


def test_the_options_a_user_gives_win_over_the_models(model_with_defaults):
    registrar = Registrar(model_with_defaults, threads=1)
    parser = build_parser()
    plain = parser.parse_args(["map.ply", "scan.bin"])
    assert runtime_config(plain, registrar.settings).search.max_submaps == 3
    assert runtime_config(plain, registrar.settings).places.pose_hypotheses == 0
    given = parser.parse_args(["map.ply", "scan.bin", "--max-submaps", "7",
                               "--stop-confidence", "0.9"])
    search = runtime_config(given, registrar.settings).search
    assert (search.max_submaps, search.stop_confidence) == (7, 0.9)
    assert runtime_config(plain).search == SearchPolicy()           # no model: the plain ones
    learned = parser.parse_args(["map.ply", "scan.bin", "--proposal", "learned"])
    assert runtime_config(learned, registrar.settings).places is None
    # a decision default of the model stays unless --min-confidence is given
    decided = with_model_defaults(registrar.settings, {"verification": {"min_confidence": 0.8}})
    assert runtime_config(plain, decided).verification.min_confidence == 0.8
    stricter = parser.parse_args(["map.ply", "scan.bin", "--min-confidence", "0.9"])
    assert runtime_config(stricter, decided).verification.min_confidence == 0.9


@pytest.mark.parametrize("values, fragment", [
    ({"search": {"max_submaps": 0}}, "max_submaps must be >= 1"),
    ({"search": {"max_submaps": 2.5}}, "is not a value of its type (int)"),
    ({"search": {"nonsense": 1}}, "search has no field 'nonsense'"),
    ({"geometry": {"level": False}}, "unknown section 'geometry'"),
    ({"verification": {"free_space": None}}, "verification.free_space"),
    (["search"], "must be an object of sections"),
])
def test_bad_defaults_are_refused_naming_the_file(values, fragment):
    with pytest.raises(UppnetError, match="runtime.json") as error:
        with_model_defaults(RuntimeConfig(), values, "model/runtime.json")
    assert fragment in str(error.value)


def test_the_export_refuses_bad_defaults_and_the_manifest_a_changed_file(model_with_defaults,
                                                                         tmp_path, capsys):
    from uppnet_export.cli import main as export_main

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"search": {"max_submaps": "many"}}))
    before = (model_with_defaults / RUNTIME_NAME).read_bytes()
    assert export_main([str(model_with_defaults), "--runtime-defaults", str(bad)]) == 2
    line = capsys.readouterr().err.strip()
    assert line.count("\n") == 0 and str(bad) in line and "max_submaps" in line
    assert (model_with_defaults / RUNTIME_NAME).read_bytes() == before   # left as it was
    (model_with_defaults / RUNTIME_NAME).write_text(json.dumps({"search": {"max_submaps": 9}}))
    with pytest.raises(UppnetError, match="sha256 of the runtime defaults does not match"):
        load_model_dir(model_with_defaults)
