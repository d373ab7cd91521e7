"""Synthetic scans with known ground truth.

`shapes` makes procedural factory equipment and `library` loads mesh files; `scene` lays them out
in a walled workshop and picks scanner stations; `scanner` ray-casts a terrestrial laser scanner
(TLS) and `lidar` a moving multi-beam LiDAR through the scene, with range noise, grazing dropout,
mixed pixels and outliers. Those are arrays in, arrays out and deterministic in their seed.
`dataset` writes a scanned workshop and its truth to disk (`dtpipe synth scene`), `objects` writes
partial/complete pairs for learning completion (`dtpipe synth objects`). open3d is imported only
when a scan is cast.
"""
