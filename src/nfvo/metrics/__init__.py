"""Trajectory metrics: alignment (Umeyama), ATE/RPE, the KITTI odometry protocol, plots. No file I/O."""
