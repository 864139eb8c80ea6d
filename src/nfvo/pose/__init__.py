"""Pose from normal flow: the differentiable cheirality layer, the epipolar counterpart, PoseNet, the starts.

``cheirality_pose``, ``epipolar_pose``, ``LayerOptions`` and ``PoseResult`` are loaded on first use, so that
importing this package does not import torch. The photometric (direct) window and frame alignment live in
``nfvo.pose.direct``.
"""

_LAZY = {
    "cheirality_pose": "nfvo.pose.cheirality",
    "PoseResult": "nfvo.pose.layer",
    "LayerOptions": "nfvo.pose.layer",
    "epipolar_pose": "nfvo.pose.epipolar",
}
__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'nfvo.pose' has no attribute {name!r}")
