$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  One row per sequence of config/scenes.tsv (tab-separated). gasmap's own parser
  (gasmap.scenes.read_scenes) checks the same rules again and names the line of a bad row.
type: object
properties:
  scene:
    type: string
    pattern: "^[A-Za-z0-9._-]+$"
    description: scene id, used as results/{scene}
  path:
    type: string
    minLength: 1
    description: dataset folder or video file (relative to the working directory, or absolute)
  layout:
    type: string
    enum: ["", auto, tum, replica, nice_slam, scannet, sun3d, 7scenes, 3dmatch, images, image_folder, video]
    description: dataset layout; empty or auto = detect from the files
  modality:
    type: string
    enum: ["", rgbd, mono]
    description: rgbd uses sensor depth; mono uses colour only (empty = rgbd)
  intrinsics:
    type: string
    pattern: "^$|^[0-9eE+.-]+([ ,;]+[0-9eE+.-]+){5}$"
    description: optional override "fx,fy,cx,cy,width,height"
required:
  - scene
  - path
additionalProperties: false
