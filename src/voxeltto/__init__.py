"""VoxelTTO: voxel-aligned feed-forward 3D Gaussian Splatting on Depth Anything 3, with
pose-supervised test-time optimization.

Packages mirror the pipeline: ``vfm`` (frozen DA3 backbone + LoRA), ``head`` (feature DPT, lift,
voxelize, sparse U-Net, self-splitting decoder), ``render`` (stochastic-solid V and 3DGS R),
``tto``, ``train``, ``data``, ``eval``, ``io``, ``cli``; ``core`` holds the shared types.
"""

__version__ = "0.1.0"
