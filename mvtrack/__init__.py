"""mvtrack: model-based markerless motion capture from multiple synchronized views.

Implements the method of "model based tracking of a human body from multiple
views": an articulated 12-part model is fitted once, then per frame the pose
increments of all parts are solved from one stacked least-squares system built
from the brightness-constancy constraint of every camera.
"""

__version__ = "0.1.0"
