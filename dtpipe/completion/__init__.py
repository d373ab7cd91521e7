"""Learned point-cloud completion: FMPNet (paper Section 4) in pure PyTorch.

`ops` holds the point-cloud kernels (FPS, kNN, Chamfer, normals) with slow reference twins,
`model` the network and its presets, `losses` the self-supervised (single-partial) and
supervised training losses, `train` and `evaluate` training and scoring, `checkpoint` the
safetensors + JSON format. This module itself stays free of torch, for the CLI's help.
"""

# The paper's Table 7 ablations: what `train.TrainConfig.without` may name, and what each switches off.
ABLATIONS = {
    "geometric-attention": "encoder levels pool plain neighbour features, no [f_i, f_j - f_i] edges",
    "pyramid": "no top-down pathway: the decoder reads each level's lateral alone",
    "cross-attention": "decoder queries never attend to the encoder's memory",
    "normal-term": "no normal-consistency (manifold) loss",
}
