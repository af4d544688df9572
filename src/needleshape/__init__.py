"""needleshape: needle shape from FBG curvature measurements.

The method is Kim et al., *Shape Determination During Needle Insertion With Curvature
Measurements*: an inextensible elastic rod with an intrinsic curvature, solved on SO(3) and fitted
to the curvatures measured by fibre Bragg gratings. Conventions: ``docs/conventions.md``.
"""

__version__ = "0.1.0"
