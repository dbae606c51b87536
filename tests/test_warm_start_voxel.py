"""A warm start at another voxel (the indoor model from the outdoor weights): every learned weight
is copied, the KPConv kernel point buffers (lengths) stay the new model's, so the network gives the
same features on a cloud scaled by the voxel ratio; a different network or pyramid is refused."""

import numpy as np
import pytest
import torch

from uppnet.checkpoint import load_initial_weights, save_checkpoint, warm_start_compatible
from uppnet.model import UPPNet
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.prepared_cloud import prepare_cloud

TINY = dict(voxel=2.0, encoder_dims=[16, 32, 64], point_dim=16, super_dim=64, descriptor_dim=64,
            num_heads=2, sinkhorn_iters=10, neighbor_limits=[16, 16, 16], pool_limits=[16, 16],
            patch_size=16, norm_groups=4)
SCALE = 1.0 / 16.0          # a power of two: the scaled cloud falls into the same voxels exactly


def _features(model: UPPNet, points: np.ndarray, config: ModelConfig):
    pyramid = prepare_cloud(points, config).pyramid
    tensors = [tuple(torch.from_numpy(np.ascontiguousarray(level)) for level in part)
               for part in (pyramid.points, pyramid.neighbors, pyramid.pools, pyramid.upsamples)]
    with torch.no_grad():
        return model.extract(*tensors)


def test_warm_start_at_another_voxel_keeps_the_features_in_voxel_units(tmp_path):
    source_config = ModelConfig().replace(**TINY)
    torch.manual_seed(0)
    source = UPPNet(source_config).eval()
    weights = save_checkpoint(tmp_path / "outdoor.pt", {"step": 7, "model": source.state_dict(),
                                                        "model_config": source_config.to_dict()})
    target_config = source_config.replace(voxel=2.0 * SCALE, ransac_threshold=0.6 * SCALE,
                                          super_compatibility=3.0 * SCALE, point_compatibility=SCALE)
    assert warm_start_compatible(source_config, target_config)
    torch.manual_seed(1)
    target = UPPNet(target_config).eval()
    load_initial_weights(target, weights, target_config)

    source_state, target_state = source.state_dict(), target.state_dict()
    kernels = [name for name in source_state if name.endswith("kernel_points")]
    assert kernels
    for name, tensor in source_state.items():
        if name.endswith("kernel_points"):
            assert torch.allclose(target_state[name], tensor * SCALE, atol=1e-6), name
        elif name.endswith("kernel_sq_norms"):
            assert torch.allclose(target_state[name], tensor * SCALE ** 2, atol=1e-6), name
        else:
            assert torch.equal(target_state[name], tensor), name

    rng = np.random.default_rng(0)
    cloud = np.round(rng.uniform([-30, -30, 0], [30, 30, 6], size=(3000, 3)) * 8) / 8   # exact in binary
    point_a, super_a = _features(source, cloud, source_config)
    point_b, super_b = _features(target, cloud * SCALE, target_config)
    assert point_a.shape == point_b.shape and super_a.shape == super_b.shape
    assert torch.allclose(point_a, point_b, atol=1e-4) and torch.allclose(super_a, super_b, atol=1e-4)


def test_warm_start_refuses_another_network_or_pyramid(tmp_path):
    source_config = ModelConfig().replace(**TINY)
    weights = save_checkpoint(tmp_path / "w.pt", {"step": 0, "model": UPPNet(source_config).state_dict(),
                                                  "model_config": source_config.to_dict()})
    for change in (dict(voxel=0.1, radius_factor=2.0), dict(voxel=0.1, super_dim=32, descriptor_dim=32)):
        other = source_config.replace(**change)
        assert not warm_start_compatible(source_config, other)
        with pytest.raises(UppnetError, match="model config differs"):
            load_initial_weights(UPPNet(other), weights, other)
