"""Synthetic scans with known ground truth.

`shapes` makes procedural factory equipment, `scene` lays it out in a walled workshop and picks
scanner stations, and `scanner` ray-casts a terrestrial laser scanner (TLS) through the scene with
range noise, grazing dropout, mixed pixels and outliers. Everything is arrays in, arrays out and
deterministic in its seed; nothing here reads or writes files. open3d is imported only when
`scanner.scan` runs.
"""
