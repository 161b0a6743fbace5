# Default traversability policy (sfs_jax.traversability): the paper's delivery-robot example.
#
# Each class of the class table goes in at most one list; names are matched ignoring case, spaces,
# hyphens and underscores. A class in no list maps to 255 (unknown), like ignored pixels.
# Map values: 0 not traversable, 1 caution, 2 traversable, 255 unknown.
traversable:
  - Sidewalk
  - Crosswalk
  - Braille block
  - Indoor floor
  - Pedestrian priority road
  - Cement road
  - Traversable curb
caution:
  - Grass
not_traversable:
  - Non-traversable
  - Asphalt road
  - Non-traversable curb
