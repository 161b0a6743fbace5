"""Procedural street-floor scenes seen from a low robot camera, deterministic in (seed, index).

Why: the library must train and be tested without downloading anything, and the paper's hard
case has to be present in the data: the two curb classes look the same and differ only by their
surroundings. Each scene is ray-cast from a pinhole camera 0.45-0.9 m above a flat street:
the ground plane carries the floor classes (asphalt, crosswalk, block sidewalk, braille blocks,
grass, cement road, indoor tiles, pedestrian-priority road), axis-aligned boxes make buildings,
parked cars, trees, poles and curbs (all non-traversable apart from the curbs). Textures are
functions of world coordinates, so perspective converges them to the horizon at any resolution.

Curbs: every curb surface of a scene uses one texture generator with one set of parameters, so
both curb classes have the same local appearance. Tactile (braille) paving is laid beside lowered
curbs at crossings and nowhere else; the label follows the rule a robot could apply: a curb pixel
within ``context_radius(width)`` pixels of a braille-block pixel is a traversable curb, every other
curb pixel a non-traversable curb. So a traversable curb always has braille blocks near it and a
non-traversable curb never does: only context separates them.

Training on an unbounded stream (``data.source='synthetic_stream'``): ``SyntheticStream`` renders
train scene ``stream_index(train seed, position)``, so no scene repeats and the stream is a pure
function of (seed, step, row); val and test stay fixed sets of ``data.synthetic_count`` scenes.

Three layouts: 'street' (looking along a street with crosswalk and curb ramps), 'crossing'
(standing on a sidewalk facing a crossing) and 'doorway' (leaving a lobby towards a crossing).
"""

from sfs_jax.data.synthetic.layouts import LAYOUTS, make_scene
from sfs_jax.data.synthetic.render import context_radius, curb_context_rule, render
from sfs_jax.data.synthetic.scene import (
    ASPHALT,
    BRAILLE,
    CEMENT,
    CROSSWALK,
    CURB,
    GRASS,
    INDOOR,
    NONTRAV,
    NONTRAV_CURB,
    PEDROAD,
    SIDEWALK,
    TRAV_CURB,
)
from sfs_jax.data.synthetic.source import (
    SPLIT_OFFSETS,
    SyntheticSource,
    SyntheticStream,
    render_scene,
    stream_index,
)

__all__ = [
    "ASPHALT", "BRAILLE", "CEMENT", "CROSSWALK", "CURB", "GRASS", "INDOOR", "LAYOUTS", "NONTRAV",
    "NONTRAV_CURB", "PEDROAD", "SIDEWALK", "SPLIT_OFFSETS", "TRAV_CURB", "SyntheticSource",
    "SyntheticStream", "context_radius", "curb_context_rule", "make_scene", "render",
    "render_scene", "stream_index",
]
