# The shipped example: a small procedural workshop (5 machines in a 10 x 7 m room) scanned from four
# stations by dtpipe's virtual scanner. `make demo` generates the scans into examples/scans/ (with
# `dtpipe synth scene`, see EXAMPLE_SCENE in the Makefile), runs this file, and scores the twin in
# examples/out/ against the scene's truth (`dtpipe eval run`, examples/out/eval.json).
name: example-workshop
description: Four TLS stations of a procedural workshop, registered from their recorded poses.
inputs: [scans/station_*.pcd]
units: m
output: out
stages:
  - type: ingest
  - type: register          # the PCD files record each station's pose (VIEWPOINT); ICP refines them
  - type: downsample        # random sampling, as in the paper
    ratio: 0.7
    seed: 0
  - type: denoise           # radius outlier removal, as in the paper; the radius grows with range
    radius: 0.12
    radius_per_m: 0.03      # about 3x the point spacing of the 0.6 degree scans thinned to 70 %
    grazing_reach: 3        # and sparse returns of surfaces met at a grazing angle stay
    min_neighbors: 4
  - type: segment           # floor and walls (RANSAC), machines (DBSCAN)
    cluster_eps: 0.25
    min_object_points: 100
  - type: complete          # FMPNet (the shipped model) or a shape prior fills each machine's unseen sides
    inputs: [segment, denoise]   # each object, and the whole cloud: what occludes it
  - type: mesh              # once per machine and per floor or wall
    depth: 8
    max_depth: 10           # deeper for a long machine whose cells would span > 2 spacings (none here)
    normal_radius: 0.15
  - type: decimate
    target_reduction: 0.7
  - type: export
    inputs: [decimate, denoise]
    formats: [usdc, glb, fbx, obj]
