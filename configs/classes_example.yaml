# A complete class table (docs/DATA.md): pass it with --config.data.classes=configs/classes_example.yaml
#
#   name          shown in reports (default: the file name)
#   classes       one entry per class; ids contiguous 0..C-1, they index the network's outputs
#     id          the label value in index masks (after data.id_map, if any)
#     name        unique; used in eval.json, plots, legends and traversability policies
#     color       [R, G, B] 0..255: drawing colour, and the mask colour with data.mask_format=color
#     traversable true/false: may the robot drive on it (traversability maps, summaries)
#   ignore_color  optional [R, G, B]: the colour of ignored pixels in colour masks (index masks
#                 use the value 255 for ignore)
#
# The 8 ground-surface classes of the worked example in docs/DATA.md.
name: ground8
classes:
  - {id: 0, name: Obstacle,       color: [0, 0, 0],       traversable: false}
  - {id: 1, name: Road,           color: [128, 64, 128],  traversable: false}
  - {id: 2, name: Crosswalk,      color: [255, 255, 255], traversable: true}
  - {id: 3, name: Sidewalk,       color: [244, 35, 232],  traversable: true}
  - {id: 4, name: Tactile paving, color: [255, 215, 0],   traversable: true}
  - {id: 5, name: Grass,          color: [107, 142, 35],  traversable: true}
  - {id: 6, name: Cement path,    color: [160, 160, 160], traversable: true}
  - {id: 7, name: Curb,           color: [255, 0, 0],     traversable: false}
ignore_color: [64, 64, 64]
