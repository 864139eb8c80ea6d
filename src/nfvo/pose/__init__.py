"""Pose from normal flow: the differentiable cheirality layer, the epipolar counterpart, PoseNet, inits."""
