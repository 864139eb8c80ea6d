"""nfvo: monocular visual odometry from normal flow (DiffPoseNet, CVPR 2022).

Importing the package is cheap: torch and OpenCV are imported only by the modules that need them.
"""

__version__ = "0.1.0"
