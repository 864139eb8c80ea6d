"""The peer a user would write: OpenCV monocular VO (KLT or ORB, findEssentialMat RANSAC + recoverPose).

Protocol of docs/EVALUATION.md: KLT (goodFeaturesToTrack 2000 corners + calcOpticalFlowPyrLK) or ORB
(3000 features, brute-force Hamming with cross-check), findEssentialMat (RANSAC, 1 px) + recoverPose, unit
steps, and a failed pair repeats the previous motion. Used by the benchmarks and the demo; not part of nfvo.

    python benchmarks/opencv_vo.py SEQ --out traj.txt [--features klt|orb] [nfvo sequence options]
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PairResult:
    T_rel: np.ndarray  # (4, 4) camera t+1 in camera t's frame, unit translation
    ok: bool
    inliers: int


def _klt(gray0: np.ndarray, gray1: np.ndarray):
    p0 = cv2.goodFeaturesToTrack(gray0, maxCorners=2000, qualityLevel=0.01, minDistance=7, blockSize=7)
    if p0 is None or len(p0) < 8:
        return None, None
    p1, status, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, None, winSize=(21, 21), maxLevel=3)
    keep = status.ravel() == 1
    return p0[keep].reshape(-1, 2), p1[keep].reshape(-1, 2)


_orb = None
_matcher = None


def _orb_matches(gray0: np.ndarray, gray1: np.ndarray):
    global _orb, _matcher
    if _orb is None:
        _orb = cv2.ORB_create(nfeatures=3000)
        _matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    k0, d0 = _orb.detectAndCompute(gray0, None)
    k1, d1 = _orb.detectAndCompute(gray1, None)
    if d0 is None or d1 is None or len(k0) < 8 or len(k1) < 8:
        return None, None
    matches = _matcher.match(d0, d1)
    p0 = np.float32([k0[m.queryIdx].pt for m in matches])
    p1 = np.float32([k1[m.trainIdx].pt for m in matches])
    return p0, p1


def relative_pose(gray0: np.ndarray, gray1: np.ndarray, K: np.ndarray, features: str = "klt") -> PairResult:
    """Relative pose of a grey uint8 frame pair with intrinsics K (3x3, pixels); unit translation."""
    p0, p1 = (_klt if features == "klt" else _orb_matches)(gray0, gray1)
    if p0 is None or len(p0) < 8:
        return PairResult(np.eye(4), False, 0)
    try:  # static frames (all matches at zero parallax) make OpenCV raise rather than fail
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            return PairResult(np.eye(4), False, 0)
        inliers, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=mask)
    except cv2.error:
        return PairResult(np.eye(4), False, 0)
    if inliers < 8:
        return PairResult(np.eye(4), False, int(inliers))
    # recoverPose gives X1 = R X0 + t; camera 1 in camera 0's frame is (R^T, -R^T t).
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -(R.T @ t).ravel()
    T[:3, 3] /= max(np.linalg.norm(T[:3, 3]), 1e-12)
    return PairResult(T, True, int(inliers))


def run(frames, K: np.ndarray, features: str = "klt") -> tuple[np.ndarray, list[PairResult]]:
    """Chain unit-step relative poses over an iterable of grey uint8 frames: (N, 4, 4) camera-to-world poses."""
    poses, results, prev_gray, last_T = [np.eye(4)], [], None, np.eye(4)
    for gray in frames:
        if prev_gray is not None:
            res = relative_pose(prev_gray, gray, K, features)
            if res.ok:
                last_T = res.T_rel
            results.append(res)
            poses.append(poses[-1] @ last_T)
        prev_gray = gray
    return np.stack(poses), results


def main() -> None:
    import click

    from nfvo.cli._sequence_options import sequence_kwargs, sequence_options
    from nfvo.io.sequences import open_sequence
    from nfvo.io.trajectory import from_poses, write_trajectory

    @click.command()
    @click.argument("seq", type=click.Path(exists=True))
    @click.option("--out", required=True, type=click.Path())
    @click.option("--features", type=click.Choice(["klt", "orb"]), default="klt")
    @sequence_options
    def cli(seq, out, features, **options):
        sequence = open_sequence(seq, **sequence_kwargs(options))
        frames = (np.clip(f.gray, 0, 255).astype(np.uint8) for f in sequence)
        poses, results = run(frames, sequence.camera.K, features)
        write_trajectory(out, from_poses(sequence.timestamps, poses))
        failed = sum(not r.ok for r in results)
        click.echo(f"opencv-vo ({features}): {len(poses)} poses -> {out} ({failed} failed pairs)")

    cli()


if __name__ == "__main__":
    main()
