"""uppnet_runtime: the torch-free half of UPPNet.

The folder is ``runtime/`` and imports as ``uppnet_runtime`` (``pyproject.toml`` maps it): a bare
``runtime`` would clash with other packages in site-packages. Modules follow the pipeline's
stages (docs/design.md, "Pipeline stages and their modules").

Everything here runs with NumPy, SciPy, onnxruntime and small file readers only (no torch, no
open3d): point cloud IO, voxel subsampling, radius neighbours, the KPConv pyramid, point-to-node
grouping, Sinkhorn, structured matching, RANSAC, the final ICP, SE(3) helpers and the
registration metrics. Training builds its network inputs
with this same code, so training and inference see identical neighbour indices.
"""

from uppnet_runtime.errors import UppnetError

__version__ = "0.1.0"

__all__ = ["UppnetError", "__version__"]
