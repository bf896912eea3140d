"""mwomr-hil: Zenoh hardware-in-the-loop bridge and experiment manager for Mecanum robots.

The pure core (:mod:`model`, :mod:`control`, :mod:`trajectory`, :mod:`estimation`,
:mod:`plant`) implements Chen et al. 2025 as restated in ``docs/spec/model-and-control.md``;
it imports no zenoh, can, serial or mcap.
"""

__version__ = "0.1.0"
