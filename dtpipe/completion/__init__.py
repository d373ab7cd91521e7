"""Learned point-cloud completion: FMPNet (paper Section 4) in pure PyTorch.

`ops` holds the point-cloud kernels (FPS, kNN, Chamfer, normals) with slow reference twins,
`model` the network and its presets, `losses` the self-supervised (single-partial) and
supervised training losses.
"""
