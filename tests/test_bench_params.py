"""``uppnet-bench --param``: METHOD.FIELD=VALUE reaches the ONNX row's adaptive search and its
decision settings."""

from pathlib import Path

import pytest

from uppnet.bench.cli import _apply_params
from uppnet.bench.method_types import replace_param
from uppnet.bench.methods import OnnxRuntimeMethod
from uppnet_runtime.config import MatchingConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.search import SearchPolicy

MODEL = Path(__file__).resolve().parents[1] / "models" / "uppnet-default"


def test_search_fields_of_the_onnx_row_are_parameters():
    method = OnnxRuntimeMethod(MODEL)
    _apply_params(method, ["uppnet_onnx.first=1", "uppnet_onnx.step=2",
                           "uppnet_onnx.max_submaps=7", "bev.yaw_step_deg=2"])
    search = method.registrar.search
    assert (search.first, search.step, search.max_submaps) == (1, 2, 7)
    assert isinstance(search.first, int) and search.round_ends(16, MatchingConfig(submap_topk=3)) == [1, 3, 5, 7]
    assert method.params["search"]["first"] == 1 and method.params["max_submaps"] == 7
    with pytest.raises(UppnetError, match="no parameter 'nonsense'"):
        _apply_params(method, ["uppnet_onnx.nonsense=1"])
    with pytest.raises(UppnetError, match="step must be >= 1"):
        _apply_params(method, ["uppnet_onnx.step=0"])


def test_an_optional_number_is_an_int_when_written_as_one():
    assert replace_param(SearchPolicy(), "first", "2").first == 2
    assert replace_param(SearchPolicy(), "stop_confidence", "0.9").stop_confidence == 0.9


def test_decision_fields_of_the_onnx_row_are_parameters():
    method = OnnxRuntimeMethod(MODEL)
    assert method.registrar.settings.verification.twin_stride == 4
    _apply_params(method, ["uppnet_onnx.twin_stride=1", "uppnet_onnx.twin_margin=0.1"])
    verification = method.registrar.settings.verification
    assert (verification.twin_stride, verification.twin_margin) == (1, 0.1)
    assert method.params["verification"]["twin_stride"] == 1
    assert method.registrar.search == SearchPolicy()      # the other section is untouched
    with pytest.raises(UppnetError, match="twin_stride must be an integer >= 1"):
        _apply_params(method, ["uppnet_onnx.twin_stride=0"])
