"""Every named choice of the tool, listed once: the command line offers exactly these, the library validates
against them. Pure Python (no NumPy, no torch), so that ``nfvo --help`` and ``nfvo eval`` stay fast.

Where to add a choice: append its name here, then give it its implementation where the list is consumed —
a flow method in :mod:`nfvo.flow.registry`, a start in :mod:`nfvo.pipeline.frontend`, a
scale policy in :mod:`nfvo.pipeline.backend`, a layout in :mod:`nfvo.io.layouts`, a penalty in
:mod:`nfvo.pose.penalties`.
"""

from __future__ import annotations

# normal flow: the estimators of the flow registry, and what ``nfvo track --flow`` offers on top of them
FLOW_METHODS = ("nflownet", "classical", "derivative", "dis-fast", "dis-medium", "farneback")
TRACK_FLOWS = ("auto", "nflownet", "dis-medium", "dis-fast", "classical", "groundtruth")

# the pair frontend
INITS = ("auto", "posenet", "search", "constant-velocity", "essential")
REFINES = ("patch", "none")
SCORES = ("gradient", "confidence")
WEIGHTINGS = ("uniform", "confidence", "gradient")
PENALTIES = ("smooth_hinge2", "hinge2", "l1_hinge", "cauchy_hinge", "gelu")
DEVICES = ("cpu", "cuda")

# the step lengths of the trajectory
SCALES = ("window", "posenet", "gt", "none", "direct")

# rendered sequences (``nfvo synth``)
SYNTH_LAYOUTS = ("tartanair", "tum", "kitti")
PROFILES = ("driving", "handheld", "drone")
SPEED_PROFILES = ("constant", "stop-and-go")  # stop-and-go: the speed changes 10x and stops within a sequence
SCENE_KINDS = ("room", "corridor", "canyon", "clutter", "desk")

# evaluation
ALIGN_MODES = ("none", "se3", "sim3", "scale")
DELTA_UNITS = ("frames", "meters")

# reading and writing
LAYOUTS = ("kitti", "tum", "tartanair", "euroc", "folder", "video")
TRAJECTORY_FORMATS = ("tum", "kitti", "tartanair", "euroc")
OUTPUT_FORMATS = ("tum", "kitti")  # what a streamed run writes

# seconds: the one tolerance of timestamp association, for `nfvo eval` (--max-diff) and for ground truth meeting a
# sequence's frames (`nfvo track --gt`, --scale gt): one tolerance, so both pair the same poses
MAX_DIFF_S = 0.01
