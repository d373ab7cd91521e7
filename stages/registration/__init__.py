"""The algorithms behind the register stage (stages/register.py), one module per concern:

- `geometry`: rigid transforms from numbers, yaws and twists; Kabsch fits; information matrices.
- `icp`: exact nearest neighbours, voxel grids with normals, and point-to-plane ICP with robust weights.
- `candidates`: alignments with no guess: seeded RANSAC over matched features, the top-view yaw search.
- `free_space`: what a scanner saw through, and the share of another scan's points that land there.
- `pose_graph`: loop checks over three scans, the spanning tree of the best pairs, the pose graph.
- `scans`: a scan being registered and what is derived from it on demand (grids, features, free space).
- `shared`: the state every method shares (settings, scans, report) and the ICP of a scan onto others.
- `methods`: `tls`, `icp` and `kiss` (kiss-icp), each `register(Registration) -> poses`.

Written for repeatability: RANSAC draws from a seeded numpy generator in fixed-size batches, and
ICP uses open3d's exact nearest-neighbour search with sums in a fixed order, so the same inputs give
the same poses bit for bit (open3d 0.20's own RANSAC and ICP differ from run to run here).
"""
