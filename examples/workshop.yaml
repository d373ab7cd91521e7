# The shipped example: a small procedural workshop (5 machines in a 10 x 7 m room) scanned from
# three stations by dtpipe's virtual scanner (python -m dtpipe.synth.example examples/scans).
# Run it with `dtpipe run examples/workshop.yaml` (or `make demo`); the twin lands in examples/out/.
name: example-workshop
description: Three TLS stations of a procedural workshop, registered by their recorded poses.
inputs: [scans/station_*.pcd]
units: m
output: out
stages:
  - type: ingest
  - type: register          # the PCD files record each station's pose (VIEWPOINT)
    method: none
  - type: downsample        # random sampling, as in the paper
    ratio: 0.7
    seed: 0
  - type: denoise           # radius outlier removal, as in the paper
    radius: 0.12
    min_neighbors: 4
  - type: mesh
    depth: 9
    normal_radius: 0.15
  - type: decimate
    target_reduction: 0.8
  - type: export
    inputs: [decimate, denoise]
    formats: [glb, obj]
