# The scan-to-twin framework of the FMPNet paper (Figure 1): register the stations, thin and clean
# the cloud, split it into equipment and structure, complete each machine's unseen sides with the
# shipped FMPNet model, mesh each piece, simplify, and export a USD stage (Omniverse, Unreal) and a
# GLB (Unity, web).
#   dtpipe run pipelines/workshop.yaml --input 'site/*.e57' --output site/twin
name: workshop
description: Registered, cleaned, segmented, completed and meshed workshop, one USD component per machine.
inputs: [scans/*]            # replace with your scans, or pass --input
units: m
output: out
stages:
  - type: ingest
    voxel: auto              # files of more than 2M points (dense TLS stations) thinned to 2 cm as they stream
  - type: register           # file poses when every scan has one, else FPFH + RANSAC + ICP + pose graph
  - type: downsample         # random sampling, as in the paper
    ratio: 0.5
    sparse_voxel: 0.05       # but every 5 cm cube keeps a point: far and grazing surfaces' few returns stay
  - type: denoise            # radius outlier removal, as in the paper; the radius grows with range
    see_through: 0.05        # first, what another station saw through: mid-air strays, mixed pixels
    radius: 0.05
    radius_per_m: 0.015      # about 3x the point spacing of a 0.3 degree scan thinned by half
    grazing_reach: 3         # and sparse returns of surfaces met at a grazing angle stay
    min_neighbors: 6
  - type: segment            # floor and walls by RANSAC (to their full extent), machines by DBSCAN
  - type: complete           # each machine's unseen sides: FMPNet or a shape prior, as its own scan vouches;
                             # flat faces filled, slabs closed
    inputs: [segment, denoise]   # each object, and the whole cloud: what occludes it
  - type: mesh               # once per machine (Poisson) and per floor or wall (flat)
    depth: 8
    max_depth: 10            # deeper for a long machine (a conveyor) whose cells would span > 2 spacings
  - type: decimate
    target_reduction: 0.8
  - type: export
    inputs: [decimate, denoise]
    formats: [usdc, glb]
