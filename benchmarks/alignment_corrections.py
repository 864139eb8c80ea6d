"""How far the direct window's frame alignment turns the frontend's rotation, and whether it turns it towards the
truth: per suite sequence, for every frame that ``scale=direct`` aligns to its keyframe (``--config direct``).

For each frame the alignment starts from the previous pose chained with the frontend's motion (the start) and ends
at its own pose (the result). The table gives, over the frames whose alignment succeeded, the rotation between
start and result (the correction) and the per-frame rotation error against the ground truth of the start and of
the result, degrees; then the frames whose correction exceeds each of ``--thresholds``, with both errors. It is
what the alignment's bound on the rotation change (``nfvo.pipeline.direct.MAX_ROTATION_CORRECTION``) was chosen on;
failures are counted by reason.

    .venv/bin/python benchmarks/alignment_corrections.py [--only tum-fr1-rpy,...] [--jitter SEED]
        [--set KEY=VALUE] [--unbounded] [--thresholds 1,2,3] [--json benchmarks/out/alignment_corrections.json]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
from pathlib import Path

import numpy as np

from _suite import OUT, jitter_frames, real_sequences, rendered_sequences

FRAMES, SIZE = 100, (640, 480)  # the suite's rendered sequences


def corrections(sq, seq, config) -> list[dict]:
    """One row per alignment of the run: frame index, success, reason, correction and the two errors (degrees)."""
    import nfvo.pipeline.direct as direct
    from nfvo.geometry.lie import inverse, rotation_angle
    from nfvo.pipeline.track import track

    rows, state = [], {}
    align, push = direct.align_frame, direct.DirectBackend.push

    def recording_push(self, pair, evidence):
        state["index"], state["T_prev"] = pair.index1, self.T.copy()
        return push(self, pair, evidence)

    def recording_align(*args, **kwargs):
        result = align(*args, **kwargs)
        rows.append((state["index"], state["T_prev"], np.array(args[6]), result))
        return result

    direct.align_frame, direct.DirectBackend.push = recording_align, recording_push
    try:
        track(seq, OUT / "alignment_corrections" / f"{sq.name}.txt", config)
    finally:
        direct.align_frame, direct.DirectBackend.push = align, push
    gt = seq.ground_truth.poses

    def degrees(T):
        return float(np.degrees(rotation_angle(T[:3, :3])))

    out = []
    for i, T_prev, T_start, result in rows:
        truth = inverse(gt[i - 1]) @ gt[i]
        start, aligned = inverse(T_prev) @ T_start, inverse(T_prev) @ result.T_wc
        out.append({"frame": int(i), "success": bool(result.success), "reason": result.reason,
                    "correction": degrees(inverse(start) @ aligned), "start_error": degrees(inverse(truth) @ start),
                    "aligned_error": degrees(inverse(truth) @ aligned)})
    return out


def main() -> None:
    from nfvo.pipeline.config import load_config

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", default="", help="comma-separated suite sequence names")
    p.add_argument("--jitter", type=int, default=None, help="perturb the frames as vo_suite.py --jitter")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a setting after --config direct")
    p.add_argument("--thresholds", default="1,2,3", help="corrections (degrees) whose frames are listed")
    p.add_argument("--unbounded", action="store_true",
                   help="lift the alignment's bound on the rotation correction (what the bound was chosen on)")
    p.add_argument("--json", type=Path, default=OUT / "alignment_corrections.json")
    args = p.parse_args()
    if args.jitter is not None:
        jitter_frames(args.jitter)
    if args.unbounded:
        import nfvo.pipeline.direct as direct

        direct.ALIGN = dataclasses.replace(direct.ALIGN, max_rotation_correction=None)
    only = [s for s in args.only.split(",") if s]
    config = load_config(["direct"], args.set)
    results = {}
    for sq in real_sequences() + rendered_sequences(FRAMES, SIZE):
        if only and sq.name not in only:
            continue
        seq = sq.open()
        if seq.ground_truth is None or sq.static:
            continue
        rows = results[sq.name] = corrections(sq, seq, config)
        ok = [r for r in rows if r["success"]]
        failed = collections.Counter(r["reason"] for r in rows if not r["success"])
        c, es, ea = (np.array([r[k] for r in ok]) for k in ("correction", "start_error", "aligned_error"))
        print(f"{sq.name}: {len(ok)} of {len(rows)} aligned; correction median {np.median(c):.2f} p95 "
              f"{np.percentile(c, 95):.2f} max {c.max():.2f}; error of the start median {np.median(es):.3f} max "
              f"{es.max():.2f}, of the result median {np.median(ea):.3f} max {ea.max():.2f}; failed {dict(failed)}")
        for th in (float(t) for t in args.thresholds.split(",")):
            big = [r for r in ok if r["correction"] > th]
            if big:
                print(f"    correction > {th:g}: " + ", ".join(
                    f"frame {r['frame']} {r['correction']:.2f} (start {r['start_error']:.2f}, result "
                    f"{r['aligned_error']:.2f})" for r in big))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"only": only, "jitter": args.jitter, "sets": args.set, "results": results}))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
