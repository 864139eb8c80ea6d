"""Direct (photometric) odometry as DSO does it: a keyframe window solved by photometric bundle adjustment with
the point depths eliminated by the Schur complement, marginalisation of old frames into a Gaussian prior, and
the alignment of a single frame to a keyframe's points.

Entry points: :func:`solve_window`, :func:`marginalize_frame`, :func:`align_frame`; images go in through
:func:`build_pyramid`, points can come from :func:`select_points`, their depths from
:func:`search_inverse_depths`.
"""

from nfvo.pose.direct.depth_search import DepthSearch, SearchOptions, search_inverse_depths
from nfvo.pose.direct.image import PATTERN, Pyramid, build_pyramid, select_points
from nfvo.pose.direct.residuals import PhotometricOptions
from nfvo.pose.direct.tracker import AlignOptions, AlignResult, MotionPrior, align_frame
from nfvo.pose.direct.window import (
    DirectOptions,
    DirectWindow,
    Gauge,
    Points,
    Prior,
    WindowSolution,
    marginalize_frame,
    solve_window,
)

__all__ = [
    "PATTERN",
    "AlignOptions",
    "AlignResult",
    "MotionPrior",
    "DepthSearch",
    "DirectOptions",
    "DirectWindow",
    "Gauge",
    "PhotometricOptions",
    "Points",
    "Prior",
    "Pyramid",
    "SearchOptions",
    "WindowSolution",
    "align_frame",
    "build_pyramid",
    "marginalize_frame",
    "search_inverse_depths",
    "select_points",
    "solve_window",
]
