# Scans to one whole-scene mesh: no segmentation, no completion.
#   dtpipe run pipelines/scan-to-mesh.yaml --input 'site/*.e57' --output site/twin
name: scan-to-mesh
description: Merge the scans, clean them, and mesh the whole scene as one surface.
inputs: [scans/*]          # replace with your scans, or pass --input
units: m
output: out
stages:
  - type: ingest
  - type: register
  - type: downsample
    ratio: 0.5
  - type: denoise
    radius: 0.05
    min_neighbors: 6
  - type: mesh
    depth: 10
  - type: decimate
    target_reduction: 0.9
  - type: export
    inputs: [decimate, denoise]
    formats: [glb, obj, ply]
